# A short campaign for tests and demos: every coefficient stays observable (three rate poses and -Z,
# two rate magnitudes so nonlinearity separates from scale factor, ABBA), but with three points and
# short floors.
# Its soak criteria are the default slope on shorter windows: the IMU's own thermal lag (tens of
# minutes), not these floors, sets their length, so the temperature inside a point stays steady.
name: quick
description: Three points (10, 20, 30 °C), rates ±30 and ±60 °/s, 10 s static holds.
imu_warmup_min: 1
temperatures_c: [10, 20, 30]
ramp_c_per_min: 1.0
ramp_step_s: 30
soak:
  air_tolerance_c: 0.5
  slope_c_per_min: 0.02
  window_min: 5
  min_after_setpoint_min: 10
  timeout_h: 3
restabilise:
  slope_c_per_min: 0.02
  window_min: 2
  min_min: 2
  timeout_h: 1
rate_poses: [+X, +Y, +Z]
position_poses: [-Z]
static_in_rate_poses: true
rates_dps: [30, 60]
accel_dps2: 20
abba: true
settle:
  revolutions: 0.5
  min_s: 2
revolutions: 2
static_hold:
  azimuths_deg: [0, 90, 180, 270]
  duration_s: 10
  settle_s: 2
max_loss_fraction: 0.001
max_attempts: 3
