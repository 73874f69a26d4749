# The seed method (docs/procedure.md): full-temperature tripartite positive/negative rate, one position.
# Three rate poses (+X, +Y, +Z up) with ± rates make the gyros fully observable; the one extra
# position (-Z) makes all 12 accelerometer parameters observable. Every value is the default.
name: full_temperature_tripartite
description: >-
  Five temperature points; per point three rate poses with ABBA ± rates and static holds at four
  azimuths, plus one static position (-Z) for the accelerometers.
imu_warmup_min: 30
temperatures_c: [-10, 5, 20, 30, 40]
ramp_c_per_min: 1.0
ramp_step_s: 60
soak:
  air_tolerance_c: 0.5
  slope_c_per_min: 0.02
  window_min: 10
  min_after_setpoint_min: 60
  timeout_h: 4
restabilise:
  slope_c_per_min: 0.02
  window_min: 10
  min_min: 15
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
