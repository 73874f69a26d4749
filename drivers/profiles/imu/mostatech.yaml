# MostaTech FOG IMU, 23-byte frame (1-page protocol note, Jan 2025; hardware-protocols.md §3.2).
# RS-422 921600 8N1, 4000 Hz. 0xDD | accel X Y Z, gyro X Y Z: 24-bit two's complement, little-endian |
# counter u8 | temperature u16 LE | CRC-8 (poly 0x07, no reflection, xorout 0) over bytes 1..21.
#
# CRC init: the note says init 0 and gives the check value 0x99, which contradict each other: poly 0x07
# with init 0 gives 0xF4 (CRC-8/SMBUS); 0x99 needs init 0x52, a value no catalogued CRC-8 uses, while
# 0x99 is the catalogued check of CRC-8/MIFARE-MAD (poly 0x1D, init 0xC7), so it was most likely copied
# from the wrong row. The note states poly and init explicitly: this layout uses init 0x00. If a real
# unit's frames are all rejected, set checksum.init to 0x52 and confirm with the vendor.
#
# Scales: the LSB is a raw ADC unit of 0.3 uV, so each scale is 0.3e-6 V / (the unit's scale factor in
# V per deg/s, or V per g) from YOUR UNIT'S DATA SHEET. The values below are nominal (5 mV per deg/s:
# +-503 deg/s; 0.25 V per g: +-10 g) and are what the simulated IMU uses: the calibration measures
# the unit's scale factor against them, so they need to be near, not exact. The temperature's
# unit is not in the note either: nominal 0.01 K (value = raw * 0.01 - 273.15 degC); check yours.
transport: serial
name: mostatech
description: MostaTech FOG IMU, 23 bytes, 24-bit little-endian ADC counts, 8-bit counter, CRC-8
length: 23
endian: little
header: "DD"
gyro_units: dps
sequence_bits: 8
fields:
  - {meaning: accel_x, offset: 1, type: i24, scale: 1.2e-6}
  - {meaning: accel_y, offset: 4, type: i24, scale: 1.2e-6}
  - {meaning: accel_z, offset: 7, type: i24, scale: 1.2e-6}
  - {meaning: gyro_x, offset: 10, type: i24, scale: 6.0e-5}
  - {meaning: gyro_y, offset: 13, type: i24, scale: 6.0e-5}
  - {meaning: gyro_z, offset: 16, type: i24, scale: 6.0e-5}
  - {meaning: sequence, offset: 19, type: u8}
  - {meaning: temperature, offset: 20, type: u16, scale: 0.01, bias: -273.15}
checksum: {kind: crc8, poly: 0x07, init: 0x00, start: 1, end: 22, offset: 22}
