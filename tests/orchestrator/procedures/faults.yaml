# The fault suite's campaign (tests/orchestrator/test_faults_*.py): one point at ambient, so there is no
# ramp, and just enough segments for an observable point fit (three rate poses, two rate magnitudes without
# ABBA, statics at two azimuths, and -Z): about 35 min of lab time, some 30 s of wall time.
name: faults
description: One point (22 °C), rates ±30 and ±60 °/s, 5 s static holds at 0 and 180°; for fault tests.
imu_warmup_min: 0.5
temperatures_c: [22]
ramp_c_per_min: 1.0
ramp_step_s: 30
soak:
  air_tolerance_c: 0.5
  slope_c_per_min: 0.1
  window_min: 2
  min_after_setpoint_min: 2
  timeout_h: 2
restabilise:
  slope_c_per_min: 0.1
  window_min: 1
  min_min: 1
  timeout_h: 1
rate_poses: [+X, +Y, +Z]
position_poses: [-Z]
static_in_rate_poses: true
rates_dps: [30, 60]
accel_dps2: 20
abba: false
settle:
  revolutions: 0.5
  min_s: 2
revolutions: 2
static_hold:
  azimuths_deg: [0, 180]
  duration_s: 5
  settle_s: 2
# Above the 0.4 % of 40-byte frames that bit errors at 1e-4 per byte spoil; a 2 s drop-out is above it.
max_loss_fraction: 0.02
max_attempts: 3
