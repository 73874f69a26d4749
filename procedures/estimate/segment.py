"""The fitter's input (docs/mcap-format.md): a segment's record with its IMU and table arrays.

The same objects come from the engine in memory and from ``data/*.mcap`` on disk, so that a campaign
refitted from its files gives exactly the numbers the engine computed during the run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

SegmentKind = Literal["rate", "static", "soak", "settle"]
SEGMENT_KINDS: tuple[str, ...] = ("rate", "static", "soak", "settle")
# Kinds recorded as one-second means only (docs/mcap-format.md, /imu/trace).
TRACE_KINDS: tuple[str, ...] = ("soak", "settle")
NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class StationInfo:
    """What the fitter needs of the station: where on Earth it is and its local gravity."""

    latitude_deg: float
    height_m: float
    gravity_mps2: float


@dataclass(frozen=True)
class SegmentRecord:
    """The ``/campaign/segment`` message: one segment of one point (docs/mcap-format.md, contract)."""

    segment_id: str
    point: int
    setpoint_c: float
    pose: str
    kind: str
    commanded_rate_dps: float
    azimuth_deg: float | None
    start_ns: int
    end_ns: int
    frames: int = 0
    rejected: int = 0
    lost: int = 0
    retries: int = 0
    # Added after the other fields, optional for readers (docs/mcap-format.md): the report's data integrity.
    reconnects: int = 0

    def to_json(self) -> dict[str, Any]:
        return {
            "segment_id": self.segment_id,
            "point": self.point,
            "setpoint_c": self.setpoint_c,
            "pose": self.pose,
            "kind": self.kind,
            "commanded_rate_dps": self.commanded_rate_dps,
            "azimuth_deg": self.azimuth_deg,
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "frames": self.frames,
            "rejected": self.rejected,
            "lost": self.lost,
            "retries": self.retries,
            "reconnects": self.reconnects,
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> SegmentRecord:
        azimuth = obj.get("azimuth_deg")
        setpoint = obj["setpoint_c"]
        return cls(
            segment_id=str(obj["segment_id"]),
            point=int(obj["point"]),
            # JSON null is a segment outside any point (the warm-up); math.nan is one object, so equal
            # records still compare equal.
            setpoint_c=math.nan if setpoint is None else float(setpoint),
            pose=str(obj["pose"]),
            kind=str(obj["kind"]),
            commanded_rate_dps=float(obj["commanded_rate_dps"]),
            azimuth_deg=None if azimuth is None else float(azimuth),
            start_ns=int(obj["start_ns"]),
            end_ns=int(obj["end_ns"]),
            frames=int(obj.get("frames", 0)),
            rejected=int(obj.get("rejected", 0)),
            lost=int(obj.get("lost", 0)),
            retries=int(obj.get("retries", 0)),
            reconnects=int(obj.get("reconnects", 0)),
        )


def _empty(shape: tuple[int, ...], dtype: type) -> NDArray[Any]:
    return np.zeros(shape, dtype=dtype)


@dataclass
class ImuArrays:
    """IMU samples in time order: ``t_ns`` and ``seq`` int64, ``gyro_dps``/``accel_g`` N×3 float64."""

    t_ns: NDArray[np.int64] = field(default_factory=lambda: _empty((0,), np.int64))
    seq: NDArray[np.int64] = field(default_factory=lambda: _empty((0,), np.int64))
    gyro_dps: NDArray[np.float64] = field(default_factory=lambda: _empty((0, 3), np.float64))
    accel_g: NDArray[np.float64] = field(default_factory=lambda: _empty((0, 3), np.float64))
    temperature_c: NDArray[np.float64] = field(default_factory=lambda: _empty((0,), np.float64))

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def window(self, start_ns: int, end_ns: int) -> ImuArrays:
        """The samples with ``start_ns < t <= end_ns``.

        Consecutive segments share their boundary (one ends when the next one's first command is sent),
        and what was read at that instant belongs to the segment that ends there.
        """
        lo, hi = np.searchsorted(self.t_ns, [start_ns, end_ns], side="right")
        return ImuArrays(
            self.t_ns[lo:hi],
            self.seq[lo:hi],
            self.gyro_dps[lo:hi],
            self.accel_g[lo:hi],
            self.temperature_c[lo:hi],
        )

    @staticmethod
    def concatenate(parts: list[ImuArrays]) -> ImuArrays:
        if not parts:
            return ImuArrays()
        return ImuArrays(
            np.concatenate([p.t_ns for p in parts]),
            np.concatenate([p.seq for p in parts]),
            np.concatenate([p.gyro_dps for p in parts]),
            np.concatenate([p.accel_g for p in parts]),
            np.concatenate([p.temperature_c for p in parts]),
        )


@dataclass
class TableArrays:
    """Table states in time order: ``t_ns`` int64, ``angle_deg`` total unwrapped, ``rate_dps``.

    ``t_uncertainty_ns`` (int64) bounds each ``t_ns``: half the round trip of a reading timed by the host
    at its request midpoint, 0 for a time the table latched (left out: all 0).
    """

    t_ns: NDArray[np.int64] = field(default_factory=lambda: _empty((0,), np.int64))
    angle_deg: NDArray[np.float64] = field(default_factory=lambda: _empty((0,), np.float64))
    rate_dps: NDArray[np.float64] = field(default_factory=lambda: _empty((0,), np.float64))
    t_uncertainty_ns: NDArray[np.int64] = field(default_factory=lambda: _empty((0,), np.int64))

    def __post_init__(self) -> None:
        if len(self.t_uncertainty_ns) == 0 and len(self.t_ns) > 0:
            self.t_uncertainty_ns = np.zeros(len(self.t_ns), dtype=np.int64)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass
class TraceArrays:
    """One-second means of the IMU stream (``/imu/trace``, soaks and waits) in time order: ``t_ns`` the
    start of each second (int64), ``gyro_dps``/``accel_g`` N×3, ``temperature_c``, ``n`` samples per mean."""

    t_ns: NDArray[np.int64] = field(default_factory=lambda: _empty((0,), np.int64))
    gyro_dps: NDArray[np.float64] = field(default_factory=lambda: _empty((0, 3), np.float64))
    accel_g: NDArray[np.float64] = field(default_factory=lambda: _empty((0, 3), np.float64))
    temperature_c: NDArray[np.float64] = field(default_factory=lambda: _empty((0,), np.float64))
    n: NDArray[np.int64] = field(default_factory=lambda: _empty((0,), np.int64))

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def window(self, start_ns: int, end_ns: int) -> TraceArrays:
        """The seconds wholly inside ``[start_ns, end_ns]``.

        A recording's first and last seconds are partial and belong to no segment: the engine bins the
        stream per recording, and a second cut by a segment boundary would otherwise be claimed by both.
        """
        inside = (self.t_ns >= start_ns) & (self.t_ns + NS_PER_S <= end_ns)
        return TraceArrays(
            self.t_ns[inside],
            self.gyro_dps[inside],
            self.accel_g[inside],
            self.temperature_c[inside],
            self.n[inside],
        )


@dataclass
class Segment:
    """One segment as the fitter sees it; a soak or settle segment has its one-second ``trace`` only."""

    record: SegmentRecord
    imu: ImuArrays
    table: TableArrays
    trace: TraceArrays = field(default_factory=TraceArrays)
