# A campaign as short as the engine allows while every step kind still runs: for the many end-to-end
# tests that kill, interrupt or fail a dry-run and resume it (quick.yaml stays the demo). Three points
# close together so soaks are short; two fast rates, one
# recorded revolution, static holds at two opposite azimuths (tilt still cancels).
name: short_campaign
description: Three points (18, 22, 26 °C), rates ±60 and ±120 °/s, one revolution, 5 s static holds.
imu_warmup_min: 0.5
temperatures_c: [18, 22, 26]
ramp_c_per_min: 2.0
ramp_step_s: 30
soak:
  air_tolerance_c: 0.5
  slope_c_per_min: 0.05
  window_min: 2
  min_after_setpoint_min: 3
  timeout_h: 3
restabilise:
  slope_c_per_min: 0.05
  window_min: 1
  min_min: 1
  timeout_h: 1
rate_poses: [+X, +Y, +Z]
position_poses: [-Z]
static_in_rate_poses: true
rates_dps: [60, 120]
accel_dps2: 120
abba: true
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
