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
  payload_adaptation: 0.0        # off: the base-parameter estimate below learns the payload with the rest
  payload_max_kg: 2.5            # heaviest tool assumed: 2 kg with margin; bounds the mass at P below
  model_adaptation_per_s: 20.0   # adaptive base parameters (control/adapt.py), capped at 0.1/dt: SMC's best of 10, 15, 20 with the metric (docs/model.md)
  model_floor_nm: 0.3
  model_learn_error_rad: 0.03
  model_residual_hz: 10.0        # learns on the torque the model misses, from M·ṡ = switch − Δ (docs/model.md)
  model_metric_window_s: 1.0     # steps along a least-squares covariance of the last second (docs/model.md)
  approach_fit: true             # least squares on each approach's torque and motion: 1.2 kg+ tools within 1 mm sooner (docs/model.md)
  start_wait: true               # and a run's start counts as an approach's end: a start at rest took the mass at P to 3 kg (docs/model.md)
  approach_refit_s: 0.2          # and the fit so far is taken where the approach stalls this long: a 2 kg tool held the robot off its path (docs/model.md)
  approach_fit_carry: true       # and each approach's fit goes on over the run's later ones (docs/model.md)
  mass_scaled_switching: true    # the switching term × how much heavier M̂ is than the model (docs/model.md)
  friction_adaptation: 10.0      # adaptive Coulomb friction per motor
  approach_speed_radps: 2.8      # far from the path, approach at this joint speed (gain_search.py, docs/extended-benchmark.md)
  approach_decel_radps2: 12.0    # and no faster than the speed this deceleration stops from: a heavy tool brakes in time (gain_search.py: SMC's best 11.9; docs/model.md)
  delay_compensation: true       # control the state one period on: holds 100 Hz (docs/control-rates.md)
  hold_feedforward: true         # the reference's mean acceleration over the period the torque acts
  hold_model: true               # and M̂, ĥ at that period's middle, near the path: 10 ms lemniscate 0.85 → 0.28 mm (docs/model.md)
  hold_friction: true            # and the Coulomb friction's mean over it: a reversal inside a 10 ms period (docs/model.md)
  reference_preview: true        # the two above read the planned reference ahead: 5 mm corner at 10 ms 0.58 → 0.33 mm (docs/model.md)
  planned_model: true            # and M̂, ĥ held are the model's at the plan's pose over that period: 10 ms lemniscate 0.30 → 0.22 mm (docs/model.md)
  observer_hold_mean: true       # the speed observer carries the mean reference acceleration of the period just past: worst RMS 0.371 → 0.327 mm (docs/model.md)
  stable_rate_hz: [100.0, 4000.0]   # loop rates these gains track at (benchmarks/bench_rates.py, docs/control-rates.md)

fsmc:                    # fuzzy sliding mode: T = T̂ + k_f·T_f(s/S, ṡ/Ṡ)
  lambda_per_s: 30.0
  kf_nm: 3.8             # full-scale fuzzy output (the torque limit: fastest reaching)
  s_range_radps: 2.5     # S: slope 1.5·k_f/S = 2.3 N·m per rad/s at s = 0 (SMC's k/Φ: 2.0); 2 limit-cycles at 10 ms
  sdot_range_radps2: 3000.0  # Ṡ fixed (the paper's normalisation): unused while sdot_rate_scale > 0
  sdot_rate_scale: 4.0   # Ṡ per axis = 4·k_f/M_ii(q), 4× the rate the full output gives s (docs/fuzzy.md); 0: Ṡ above
  sdot_filter_hz: 3.0    # low-pass on the difference of s (10–25 Hz limit-cycles at 10 ms)
  # Beyond the paper (docs/model.md); each 0 gives the fuzzy SMC of docs/model.md exactly.
  disturbance_observer_hz: 0.0   # off: adds torque noise, and the estimates below do its job
  payload_adaptation: 0.0        # off: the base-parameter estimate below learns the payload with the rest
  payload_norm_nm_per_kg: 1.0    # (the payload estimate's, when on: docs/model.md)
  payload_on_path: true
  payload_max_kg: 2.5            # heaviest tool assumed: 2 kg with margin; bounds the mass at P below
  model_adaptation_per_s: 15.0   # adaptive base parameters (control/adapt.py): every mass property, capped at 0.1/dt (20: the paper matrix's worst approach 0.405 s)
  model_floor_nm: 0.3            # torque floor of the normalised step (0.1: the 2 kg tool overshot to the bound)
  model_learn_error_rad: 0.03    # learns within this joint error (0.1 and 0.01: worse, docs/model.md)
  model_residual_hz: 10.0        # learns on the torque the model misses, from M·ṡ = switch − Δ: no overshoot (docs/model.md)
  model_metric_window_s: 1.0     # steps along a least-squares covariance of the last second: worst RMS 0.462 → 0.358 mm (docs/model.md)
  approach_fit: true             # least squares on each approach's torque and motion (docs/model.md)
  start_wait: true               # and a run's start counts as an approach's end: a start at rest took the mass at P to 3 kg (docs/model.md)
  approach_refit_s: 0.2          # and the fit so far is taken where the approach stalls this long: 19 mm RMS → 0.02 mm with a 2 kg tool (docs/model.md)
  approach_fit_carry: true       # and each approach's fit goes on over the run's later ones: a 2 kg tool at 10 ms from rest 1.36 → 0.77 s (docs/model.md)
  mass_scaled_switching: true    # the switching term × how much heavier M̂ is than the model: with both, 40 → 3 cases miss a target (docs/model.md)
  friction_adaptation: 10.0      # adaptive Coulomb friction per motor
  approach_speed_radps: 3.0      # far from the path, approach at this joint speed
  approach_decel_radps2: 20.0    # and no faster than the speed this deceleration stops from: 1.8 kg line 1.18 → 0.99 s, paper matrix's slowest 13 cm start 0.401 → 0.375 s (docs/model.md)
  delay_compensation: true       # control the state one period on: holds 100 Hz (docs/control-rates.md)
  hold_feedforward: true         # the reference's mean acceleration over the period the torque acts
  hold_model: true               # and M̂, ĥ at that period's middle, near the path: 10 ms lemniscate 0.85 → 0.28 mm (docs/model.md)
  hold_friction: true            # and the Coulomb friction's mean over it: a reversal inside a 10 ms period (docs/model.md)
  reference_preview: true        # the two above read the planned reference ahead: 5 mm corner at 10 ms 0.58 → 0.33 mm (docs/model.md)
  planned_model: true            # and M̂, ĥ held are the model's at the plan's pose over that period: 10 ms lemniscate 0.30 → 0.22 mm (docs/model.md)
  observer_hold_mean: true       # the speed observer carries the mean reference acceleration of the period just past: worst RMS 0.371 → 0.327 mm (docs/model.md)
  stable_rate_hz: [100.0, 4000.0]   # loop rates these gains track at (benchmarks/bench_rates.py, docs/control-rates.md)
