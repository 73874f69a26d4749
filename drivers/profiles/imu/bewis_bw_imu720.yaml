# Bewis BW-IMU720 3-axis FOG IMU, 42-byte frame (hardware-protocols.md §3.2).
# RS-422 460800 8N1, 200 Hz (or one frame per falling edge of the 3.3 V sync input).
# AA AA | count u8, 1..200 | self-check u8 (255: healthy) | gyro X Y Z int32 LE | accel X Y Z float32
# LE | 6 x temperature int16 LE, LSB 1/16 degC (gyro X Y Z, accel X Y Z) | XOR of bytes 4..39 | BB.
#
# The count and the self-check byte lie outside the XOR: a count outside 1..200 rejects the frame.
# A self-check other than 255 marks the sample invalid (counted among the rejected, not recorded).
# The gyro LSB is not in the public description: 1e-6 deg/s is nominal (what the simulated IMU uses);
# set it from your unit's data sheet. Accelerations are taken to be in g.
# The model's temperature is the X gyro's: the gyros' thermal errors are what a FOG calibration
# models, and the three gyro sensors sit together; the other five channels stay in /imu/raw.
transport: serial
name: bewis_bw_imu720
description: Bewis BW-IMU720, 42 bytes, count 1..200, six temperatures, XOR, BB end byte
length: 42
endian: little
header: "AA AA"
end_bytes: "BB"
gyro_units: dps
status_ok: 0xFF
valid: {mask: 0xFF, value: 0xFF}
sequence_modulus: 200
sequence_first: 1
temperature_channel: gyro_x
fields:
  - {meaning: sequence, offset: 2, type: u8}
  - {meaning: status, offset: 3, type: u8}
  - {meaning: gyro_x, offset: 4, type: i32, scale: 1.0e-6}
  - {meaning: gyro_y, offset: 8, type: i32, scale: 1.0e-6}
  - {meaning: gyro_z, offset: 12, type: i32, scale: 1.0e-6}
  - {meaning: accel_x, offset: 16, type: f32}
  - {meaning: accel_y, offset: 20, type: f32}
  - {meaning: accel_z, offset: 24, type: f32}
  - {meaning: temperature, channel: gyro_x, offset: 28, type: i16, scale: 0.0625}
  - {meaning: temperature, channel: gyro_y, offset: 30, type: i16, scale: 0.0625}
  - {meaning: temperature, channel: gyro_z, offset: 32, type: i16, scale: 0.0625}
  - {meaning: temperature, channel: accel_x, offset: 34, type: i16, scale: 0.0625}
  - {meaning: temperature, channel: accel_y, offset: 36, type: i16, scale: 0.0625}
  - {meaning: temperature, channel: accel_z, offset: 38, type: i16, scale: 0.0625}
checksum: {kind: xor, start: 4, end: 40, offset: 40}
