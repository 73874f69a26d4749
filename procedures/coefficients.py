"""The coefficient families of calibration.json (``"sensor.key"``), named once for the procedure file
(what it may limit or model) and for the model that results (what the assembler and compensation
produce)."""

from __future__ import annotations

from typing import Literal, get_args

# Every coefficient a point reports, in the order calibration.json writes them.
PointFamily = Literal[
    "gyro.bias_dph",
    "gyro.scale_factor_ppm",
    "gyro.misalignment_urad",
    "gyro.asymmetry_ppm",
    "gyro.nonlinearity_ppm",
    "accel.bias_ug",
    "accel.scale_factor_ppm",
    "accel.misalignment_urad",
]
POINT_FAMILIES: tuple[str, ...] = get_args(PointFamily)
SENSOR_KEYS: dict[str, tuple[str, ...]] = {
    sensor: tuple(f.split(".")[1] for f in POINT_FAMILIES if f.split(".")[0] == sensor)
    for sensor in ("gyro", "accel")
}
# Every family has a temperature model and is compensated, the gyro's asymmetry and nonlinearity too.
MODELLED_FAMILIES: tuple[str, ...] = POINT_FAMILIES
