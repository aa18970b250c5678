# Excitation for `fivebar-rt identify` (docs/identification.md): a band-limited Fourier series in
# joint space, 5 harmonics of 0.2 Hz, designed by benchmarks/design_excite.py for the condition of
# the identification regressor, inside the workspace (every singularity |sin| ≥ 0.38 on the design
# geometry), 0.45 N·m peak on the heaviest plant identify is built for (2.6 allowed). Run it on the robot with
# `fivebar-rt run --scenario excite --duration 30`, in simulation with `simulate --scenario excite`.
name: excite
description: "identification excitation, joint-space Fourier series"
path:
  kind: excite
  period_s: 5.0
  ramp_s: 1.0
  joint_center_deg: [100.0, 80.0]
  joint_sin_deg: [[-35.44, 9.93, 1.74, 1.37, 1.41], [-36.03, 10.47, 0.9, 1.09, 1.44]]
  joint_cos_deg: [[2.05, 2.42, -0.17, 0.2, 0.32], [-0.67, 2.68, 1.19, -0.51, -0.1]]
start: {offset_m: [0.0, 0.0], at_rest: true}
dt_s: 0.001
duration_s: 30.0
singularity_margin: 0.3
