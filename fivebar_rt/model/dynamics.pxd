# C types of dynamics.py for its C extension (fivebar_rt/native.py): M and h of every cycle.
cimport cython

@cython.locals(l2=double, l3=double, l4=double, l5=double, c2=double, s2=double, c3=double, s3=double, c4=double,
               s4=double, c5=double, s5=double, det=double, d32=double, d35=double, d42=double, d45=double,
               jm2=double, jm5=double, i3=double, i4=double, k3=double, k4=double, q2=double, q3=double, q4=double,
               q5=double, gx=double, gy=double)
cpdef (double, double, double, double, double) mass_and_bias(g, k, ls, double w2, double w5)

cpdef (double, double) accelerations(double m11, double m12, double m22, double h2, double h5, double t2, double t5)
