# The simulated IMU on CAN (classic 8-byte frames): one sample is four frames, sent in the order of
# frame_ids. Byte 0 of each frame is the sample's sequence counter (mod 256), which ties the four
# frames of a sample together; bytes 1-7 of the four frames, concatenated in id order, form the
# 28-byte record below (so a float may straddle two frames). A sample missing a frame is rejected.
transport: can
name: fogcal_sim_can
description: fogcal simulated FOG IMU over CAN, 4 frames per sample, little-endian
frame_ids: [0x180, 0x181, 0x182, 0x183]
extended_id: false
tag_offset: 0
tag_bits: 8
payload_bytes: 7
record:
  name: fogcal_sim_can_record
  length: 28
  endian: little
  gyro_units: dps
  status_ok: 0x77
  fields:
    - {meaning: gyro_x, offset: 0, type: f32}
    - {meaning: gyro_y, offset: 4, type: f32}
    - {meaning: gyro_z, offset: 8, type: f32}
    - {meaning: accel_x, offset: 12, type: f32}
    - {meaning: accel_y, offset: 16, type: f32}
    - {meaning: accel_z, offset: 20, type: f32}
    - {meaning: temperature, offset: 24, type: i16, scale: 0.01}
    - {meaning: status, offset: 26, type: u8}
