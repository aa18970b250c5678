# fivebar-rt daemon configuration (`fivebar-rt run --config config/fivebar.yaml`).
# Relative paths are relative to this file. Every key's range and the rules between keys:
# docs/config.md (`fivebar-rt check-config FILE` applies them, as `run` does).
robot: robot.yaml
controllers: controllers.yaml
fuzzy: fuzzy.yaml               # the fuzzy SMC's sets and rules
controller: fsmc                 # ctc | smc | fsmc
drive_profile: ../drivers/delta_asda/profile.yaml

bus:                             # passed to python-can: any keyword it takes
  interface: socketcan           # socketcan | pcan | kvaser | virtual | remote ...
  channel: can0
  bitrate: 1000000               # 1 Mbit/s (ASDA-A2: P3-01 = 0x0403)

axes:
  motor2: {node_id: 1, direction: 1, zero_offset_rad: 1.7453292519943295}   # position 0 = th2 100°
  motor5: {node_id: 2, direction: 1, zero_offset_rad: 1.3962634015954636}   # position 0 = th5 80°

loop:
  rate_hz: 1000.0                # 100..4000 Hz, and one cycle's frames must fit the TPDO wait (≤ 1165 Hz here)
  tpdo_wait_fraction: 0.6        # wait for both TPDOs until this fraction of the period after SYNC
  rt_priority: 80                # SCHED_FIFO priority 1..99 or null (needs CAP_SYS_NICE)
  cpus: [1]                      # CPU affinity of the real-time process
  lock_memory: true              # mlockall (needs CAP_IPC_LOCK)
  boot_timeout_s: 3.0
  enable_timeout_s: 1.0

trajectory:
  path: {kind: circle, center_m: [0.155, 0.37], radius_m: 0.05, period_s: 2.0, ramp_s: 0.5}
  approach_speed_mps: 0.05       # mean speed of the minimum-jerk move to the path's start
  singularity_margin: 0.3        # the path is refused if it comes closer

safety:
  th2_limits_deg: [40.0, 200.0]  # within one revolution, around operator.reference_posture_deg
  th5_limits_deg: [-20.0, 140.0]
  following_error_m: 0.005       # while tracking (at most 0.05 m)
  approach_following_error_m: 0.02
  singularity_margin: 0.15       # stop if the linkage comes this close while moving
  tpdo_missing_cycles: 3         # ≤ 20 ms at the loop rate
  encoder_jump_rad: 0.05         # per cycle: 50 rad/s at 1 kHz is not a real motion
  overrun_streak: 5              # consecutive slow cycles that used ≥ half a period of CPU are a fault;
                                 # late wakes and preemption (host pauses) are counted only: heartbeats
                                 # and the TPDO checks catch a stalled loop
  stop_timeout_cycles: 100       # ≤ 2 s at the loop rate
  torque_saturation_s: 0.5       # a torque held at the limit this long while tracking: TORQUE_SATURATION stop

log:
  path: null                     # MCAP file; null: no log. strftime fields: /var/log/fivebar_rt/run-%Y%m%d-%H%M%S.mcap
  flush_interval_s: 1.0          # a crash loses at most this much
  rotate_mb: null                # start a new part (run.001.mcap, ...) past this size (MB); null: never
  rotate_s: null                 # ... or past this much logged time (s); null: never
  keep_mb: null                  # at each rotation, delete the run's oldest finished parts past this (MB); null: keep all
  scene_hz: 20.0                 # /fivebar/scene (the linkage for Foxglove's 3D panel) rate; 0: none
  live_port: null                # the live view for Foxglove (ws://live_host:live_port; 0: any free port;
                                 # `run --live PORT`), served by the logger process; null: none
  live_host: 127.0.0.1           # loopback: the view has no authentication (docs/operator.md)
  live_hz: 50.0                  # /fivebar/cycle messages per second in the live view (events and scene: all)
  on_failure: stop               # logger dead or disk full: stop (LOG_FAILED, exit 15); continue: track unlogged

sim:                             # only for `run --sim` and `simdrive`: the simulated robot
  plant: {}                      # e.g. {mass_scale: 1.2, inertia_scale: 1.2, coulomb_nm: 0.05}

operator:                        # `fivebar-rt status|stop|estop|calibrate` (docs/operator.md)
  socket: /run/fivebar_rt/control.sock     # UNIX socket, mode 0660 (null: none); `run --sim` falls back to
                                           # $XDG_RUNTIME_DIR/fivebar_rt/ or /tmp/fivebar_rt-UID/ if it cannot
  calibration_file: /var/lib/fivebar_rt/calibration.yaml   # written by `calibrate`; `run` on a real bus needs it
  reference_posture_deg: [100.0, 80.0]     # th2, th5 (°) where the robot is held during `calibrate`
