# Five-bar robot of the seed paper (Table 1) and its motors.
# Ranges (units, bounds) and the rules tying these keys to the others: docs/config.md.
# Absolute link angles th2..th5 as in docs/model.md (Kinematics); O2 = (0, 0), O5 = (l1, 0).
robot:
  l1_m: 0.310            # base: distance between the two motor axes
  l2_m: 0.250            # proximal link driven by motor 2
  l3_m: 0.250            # distal link A -> P
  l4_m: 0.250            # distal link B -> P
  l5_m: 0.250            # proximal link driven by motor 5
  m3_kg: 0.495
  m4_kg: 0.449
  jo2_kgm2: 11.7e-3      # link 2 (with motor rotor) about the motor axis
  jo5_kgm2: 12.0e-3      # link 5 (with motor rotor) about the motor axis
  j3_kgm2: 4.49e-3       # link 3 about its centre of mass
  j4_kgm2: 5.51e-3       # link 4 about its centre of mass
  lg3_m: 0.134           # centre of mass of link 3, from joint A along A -> P
  lg4_m: 0.126           # centre of mass of link 4, from joint B along B -> P
  # Table 1 gives no masses for links 2 and 5 (their inertia about the motor axes is
  # lumped in jo2/jo5); they only matter for gravity, which is zero in the horizontal plane.
  m2_kg: 0.0
  lg2_m: 0.0
  m5_kg: 0.0
  lg5_m: 0.0
  payload_kg: 0.0        # point mass at the end-effector P
  gravity_mps2: [0.0, 0.0]   # in the robot plane; the robot moves horizontally
  assembly_mode: left    # P to the left of the directed line A -> B
  working_mode: elbows-out   # A left of O2 -> P, B right of O5 -> P (see docs/model.md)

motors:
  model: Delta ECMA-C20604RS   # 400 W
  rated_torque_nm: 1.27
  peak_torque_nm: 3.82         # nameplate: 3.82 N·m instantaneous
  torque_limit_nm: 3.8         # the controller never commands more (≤ the drive profile's max_nm ≤ peak)
  encoder_counts_per_rev: 131072   # 17-bit
