# The simulated IMU's own frame (simulators/imu_server.py writes it to a pty; SerialImu reads it).
# float32 gyro: at 100 deg/s one ulp is 7.6e-6 deg/s (0.08 ppm of the rate; 0.027 deg/h), some 600
# times below the per-sample noise of the default truth (ARW 0.02 deg/rt-h at 200 Hz is ~5e-3 deg/s),
# so rounding acts as a tiny extra white noise that averages out like the sensor noise: float64 would
# only make every frame 24 bytes longer. Temperature in 0.01 C, fine enough for the soak slope.
# The 32-bit counter does not wrap within a campaign (2^32 samples at 200 Hz is 248 days).
transport: serial
name: fogcal_sim
description: fogcal simulated FOG IMU, little-endian, 32-bit sequence, CRC-32/MPEG-2
length: 40
endian: little
header: "FC A1 1B 5E"
gyro_units: dps
status_ok: 0x77
sequence_bits: 32
fields:
  - {meaning: sequence, offset: 4, type: u32}
  - {meaning: gyro_x, offset: 8, type: f32}
  - {meaning: gyro_y, offset: 12, type: f32}
  - {meaning: gyro_z, offset: 16, type: f32}
  - {meaning: accel_x, offset: 20, type: f32}
  - {meaning: accel_y, offset: 24, type: f32}
  - {meaning: accel_z, offset: 28, type: f32}
  - {meaning: temperature, offset: 32, type: i16, scale: 0.01}
  - {meaning: status, offset: 34, type: u16}
checksum: {kind: crc32_mpeg2, start: 0, end: 36, offset: 36}
