# One gain set per controller, used for every scenario (the paper's claim is that
# Ranges (units, bounds) and the rules tying these keys to the others: docs/config.md.
# the fuzzy SMC needs no retuning across path, speed, start and sampling time).
default: fsmc

estimator:
  velocity_bandwidth_hz: 40.0   # alpha-beta observer on the encoder angles

ctc:                     # computed torque, eq. 3–4
  lambda_per_s: 30.0     # double pole of the error dynamics
  delay_compensation: false      # true: control the state one period on (docs/model.md, docs/control-rates.md)
  stable_rate_hz: [125.0, 4000.0]   # loop rates these gains track at (benchmarks/bench_rates.py, docs/control-rates.md)

smc:                     # sliding mode, eq. 5–6: T = T̂ − k·tanh(s/Φ)
  lambda_per_s: 30.0     # sliding-surface slope s = ė + λe
  k_nm: 3.8              # switching gain (the torque limit: fastest reaching)
  phi_radps: 1.9         # boundary layer: k/Φ = 2 N·m per rad/s (0.5 limit-cycled at 5 ms with k = 2)
  sdot_filter_hz: 50.0   # only reported for SMC
  # Beyond the paper (docs/model.md); each 0 gives eq. 5–6 exactly.
  disturbance_observer_hz: 0.0   # off: adds torque noise, and the estimates below do its job
  payload_adaptation: 50.0       # adaptive tool-payload mass (Slotine–Li)
  payload_max_kg: 1.0            # heaviest tool assumed (2× the scenarios' 0.5 kg): bounds the estimate's
                                 # overshoot at the end of an approach
  friction_adaptation: 10.0      # adaptive Coulomb friction per motor
  approach_speed_radps: 2.0      # far from the path, approach at this joint speed
  delay_compensation: false      # true holds 100 Hz, but costs the 5 ms payload approach (docs/control-rates.md)
  stable_rate_hz: [175.0, 4000.0]   # loop rates these gains track at (benchmarks/bench_rates.py, docs/control-rates.md)

fsmc:                    # fuzzy sliding mode: T = T̂ + k_f·T_f(s/S, ṡ/Ṡ)
  lambda_per_s: 30.0
  kf_nm: 3.8             # full-scale fuzzy output (the torque limit: fastest reaching)
  s_range_radps: 3.0     # S: slope 1.5·k_f/S = 1.9 N·m per rad/s at s = 0 (SMC's k/Φ: 2.0)
  sdot_range_radps2: 3000.0  # Ṡ: smaller values amplify the noise of ṡ into torque (≤ 200 limit-cycles at 5 ms)
  sdot_filter_hz: 3.0    # low-pass on the difference of s
  # Beyond the paper (docs/model.md); each 0 gives the fuzzy SMC of docs/model.md exactly.
  disturbance_observer_hz: 0.0   # off: adds torque noise, and the estimates below do its job
  payload_adaptation: 50.0       # adaptive tool-payload mass (Slotine–Li)
  payload_max_kg: 1.0            # heaviest tool assumed (2× the scenarios' 0.5 kg): bounds the estimate's
                                 # overshoot at the end of an approach
  friction_adaptation: 10.0      # adaptive Coulomb friction per motor
  approach_speed_radps: 3.0      # far from the path, approach at this joint speed
  delay_compensation: false      # true holds 100 Hz, but costs the 5 ms payload approach (docs/control-rates.md)
  stable_rate_hz: [150.0, 4000.0]   # loop rates these gains track at (benchmarks/bench_rates.py, docs/control-rates.md)
