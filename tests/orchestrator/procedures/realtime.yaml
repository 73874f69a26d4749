# The campaign of the real-time tests against a separate `fogcal simulate` (test_watchdog_sigstop.py):
# one point at 16 °C, where the simulated IMU (powered up at the 22 °C ambient, 6 °C of self-heating)
# starts in equilibrium, so the soak is the chamber's ramp plus the floors; just enough segments for an
# observable point fit. About 15 min of lab time.
name: realtime
description: One point (16 °C), rates ±30 and ±60 °/s, 5 s static holds at 0 and 180°; for real-time tests.
imu_warmup_min: 0.5
temperatures_c: [16]
ramp_c_per_min: 3.0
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
accel_dps2: 60
abba: false
settle:
  revolutions: 0.5
  min_s: 2
revolutions: 1
static_hold:
  azimuths_deg: [0, 180]
  duration_s: 5
  settle_s: 1
max_loss_fraction: 0.001
max_attempts: 3
