# Excitation for `fivebar-rt identify` (docs/identification.md): a band-limited Fourier series in
# joint space, 5 harmonics of 0.2 Hz, designed by benchmarks/design_excite.py for the condition of
# the identification regressor, inside the workspace (every singularity |sin| ≥ 0.38 on the design
# geometry), ≤ 2.6 N·m on the heaviest plant identify is built for. Run it on the robot with
# `fivebar-rt run --scenario excite --duration 30`, in simulation with `simulate --scenario excite`.
name: excite
description: "identification excitation, joint-space Fourier series"
path:
  kind: excite
  period_s: 5.0
  ramp_s: 1.0
  joint_center_deg: [100.0, 80.0]
  joint_sin_deg: [[11.41, 2.12, 13.68, 0.16, -0.49], [16.5, -3.59, 5.54, -6.88, 0.02]]
  joint_cos_deg: [[2.97, 0.44, -0.59, 0.26, 0.16], [-3.55, 2.77, -0.2, -2.26, -0.35]]
start: {offset_m: [0.0, 0.0], at_rest: true}
dt_s: 0.001
duration_s: 30.0
singularity_margin: 0.3
