# KVH 1750 IMU, 36-byte "basic" message (kvh_1750 driver types.h / message.cpp; KVH manual).
# RS-422, 921600 baud 8N1, 1000 Hz by default. Gyro here in deg/s: the unit is configurable on the
# device (rad/s, deg/s or delta-angle); set gyro_units to match the unit it is configured for.
# Temperature is whole degrees C: too coarse for the soak slope (one count is more than the 0.2 degC the
# default criterion allows over its window), so soak relies on the chamber and the time floor with this
# IMU (orchestrator/soak.py, slope_is_resolvable).
transport: serial
name: kvh1750
description: KVH 1750 basic message, big-endian, CRC-32/MPEG-2
length: 36
endian: big
header: "FE 81 FF 55"
gyro_units: dps
status_ok: 0x77
# A sample with any gyro or accelerometer marked not valid is rejected (and counted as invalid).
valid: {mask: 0x77, value: 0x77}
sequence_bits: 7
fields:
  - {meaning: gyro_x, offset: 4, type: f32}
  - {meaning: gyro_y, offset: 8, type: f32}
  - {meaning: gyro_z, offset: 12, type: f32}
  - {meaning: accel_x, offset: 16, type: f32}
  - {meaning: accel_y, offset: 20, type: f32}
  - {meaning: accel_z, offset: 24, type: f32}
  # bit 0-2 gyro X/Y/Z valid, bit 4-6 accel X/Y/Z valid
  - {meaning: status, offset: 28, type: u8}
  - {meaning: sequence, offset: 29, type: u8}
  - {meaning: temperature, offset: 30, type: i16, scale: 1.0}
checksum: {kind: crc32_mpeg2, start: 0, end: 32, offset: 32}
