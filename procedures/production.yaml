# The seed method (full_temperature_tripartite) with adaptive soaks and re-stabilisations: each wait
# ends when the IMU temperature's fitted approach predicts less bias error than the point's accuracy
# needs (docs/procedure.md, "Adaptive soak"), not after the fixed floors. No separate IMU warm-up: the
# first point's ramp and soak (over 1.5 h) keep the IMU powered longer than the seed's 30 min warm-up
# before anything is measured. Every other value is the seed's.
name: production
description: >-
  The seed method (five temperature points, three rate poses with ABBA ± rates and static holds,
  one static position) with adaptive soaks and re-stabilisations.
imu_warmup_min: 0
temperatures_c: [-10, 5, 20, 30, 40]
ramp_c_per_min: 1.0
ramp_step_s: 60
soak:
  mode: adaptive
  air_tolerance_c: 0.5
  slope_c_per_min: 0.02
  window_min: 10
  adaptive_min_min: 5
  timeout_h: 4
restabilise:
  mode: adaptive
  slope_c_per_min: 0.02
  window_min: 10
  adaptive_min_min: 2
  timeout_h: 2
rate_poses: [+X, +Y, +Z]
position_poses: [-Z]
static_in_rate_poses: true
rates_dps: [10, 50, 100]
accel_dps2: 20
abba: true
settle:
  revolutions: 1
  min_s: 5
revolutions: 2
static_hold:
  azimuths_deg: [0, 90, 180, 270]
  duration_s: 60
  settle_s: 5
max_loss_fraction: 0.001
max_attempts: 3
temperature_model:
  method: pli
  extrapolation: clamp
  misalignment: model
fit:
  segment_mean: harmonic
