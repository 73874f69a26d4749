# A lab station (docs/station.md): Watlow F4T chamber and the rate table on the lab network (Modbus
# TCP), a KVH 1750 on an RS-422 serial adapter, a person at the terminal flipping the fixture.
name: thermal-lab-bay-2
latitude_deg: 30.5          # geodetic latitude: sets the vertical Earth rate and normal gravity
height_m: 50.0              # above the ellipsoid; free-air correction of normal gravity
# gravity_mps2: 9.79345     # a measured value overrides WGS-84 normal gravity

imu:
  model: KVH 1750
  serial_number: "175012345"
  rate_hz: 1000
  transport:
    kind: serial
    port: /dev/ttyUSB0
    baudrate: 921600
  frame_layout: kvh1750     # built in; or a path to a layout YAML, relative to this file
  cabled: true              # no slip ring: the table angle is bounded below

chamber:
  model: Watlow F4T (Envirotronics SH8)
  serial_number: CH-0042
  transport:
    kind: tcp
    host: 192.168.10.21
    port: 502
    unit_id: 1
  profile: watlow_f4t
  timeout_s: 1.0
  retries: 3
  poll_period_s: 1.0
  limits:
    min_c: -40
    max_c: 85
    max_ramp_c_per_min: 2.0
  safe_state:
    setpoint_c: 20.0        # on any abort the chamber goes back to room temperature
    mode: auto

table:
  model: single-axis rate table RT-1
  serial_number: RT-0007
  transport:
    kind: tcp
    host: 192.168.10.22
    port: 502
    unit_id: 1
  profile: fogcal_table_v1
  timeout_s: 0.5
  retries: 3
  poll_period_s: 0.05       # 20 Hz: /table/state must be polled at >= 10 Hz while recording
  watchdog_timeout_s: 1.0
  heartbeat_period_s: 0.2   # < watchdog_timeout_s / 2
  limits:
    max_rate_dps: 300
    max_accel_dps2: 50
    max_total_angle_deg: 3600   # ten turns of cable slack; null with a slip ring

fixture:
  model: hexahedron HX-60
  serial_number: HX-0003

operator:
  kind: terminal
  name: A. Operator
  notify: [notify-send, fogcal, "{message}"]

uncertainty:                # 1σ systematic budget, added to the fit's σ on the certificate
  misalignment_urad: 48     # fixture face orthogonality, 10″
  gyro_scale_factor_ppm: 5  # table rate accuracy
  accel_scale_factor_ppm: 20
  gyro_bias_dph: 0.0
  accel_bias_ug: 0.0
  time_base_ppm: 1
