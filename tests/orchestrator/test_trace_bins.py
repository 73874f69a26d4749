"""One-second averages of the IMU stream (``/imu/trace`` and the soak's IMU temperature)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from drivers.imu import ImuBlock
from orchestrator.engine import _TraceBins

NS_PER_S = 1_000_000_000
PERIOD_NS = 5_000_000  # 200 Hz


def stream(n: int, first_ns: int, seed: int) -> ImuBlock:
    rng = np.random.default_rng(seed)
    seq = np.arange(n, dtype=np.int64)
    return ImuBlock(
        t_ns=first_ns + seq * PERIOD_NS,
        seq=seq,
        gyro_dps=rng.normal(0.0, 1e-3, (n, 3)),
        accel_g=rng.normal(0.0, 1.0, (n, 3)),
        temperature_c=np.round(rng.normal(20.0, 0.5, n), 2),
        status=np.full(n, 0x77),
    )


def cut(block: ImuBlock, lo: int, hi: int) -> ImuBlock:
    return ImuBlock(
        block.t_ns[lo:hi],
        block.seq[lo:hi],
        block.gyro_dps[lo:hi],
        block.accel_g[lo:hi],
        block.temperature_c[lo:hi],
        block.status[lo:hi],
    )


def one_second_at_a_time(
    block: ImuBlock, bins: _TraceBins
) -> list[tuple[int, list[float], list[float], float, int]]:
    """The same block fed to ``bins`` in pieces that never span a second (no two seconds in one add)."""
    seconds = block.t_ns // NS_PER_S
    edges = [0, *(np.flatnonzero(np.diff(seconds)) + 1).tolist(), len(block)]
    done = []
    for lo, hi in itertools.pairwise(edges):
        done += bins.add(cut(block, lo, hi))
    return [plain(item) for item in done]


def plain(
    item: tuple[int, np.ndarray, np.ndarray, float, int],
) -> tuple[int, list[float], list[float], float, int]:
    t_ns, gyro, accel, temp_c, n = item
    return t_ns, gyro.tolist(), accel.tolist(), temp_c, n


@pytest.mark.parametrize("first_ns", [0, 1_234_567_890, NS_PER_S - PERIOD_NS])
def test_a_minute_in_one_block_averages_each_second_bit_for_bit_as_one_second_at_a_time(
    first_ns: int,
) -> None:
    head = stream(130, first_ns, seed=1)
    minute = stream(12_000, first_ns + 130 * PERIOD_NS, seed=2)
    whole, pieces = _TraceBins(), _TraceBins()
    got = [plain(item) for item in whole.add(head) + whole.add(minute)]
    expected = one_second_at_a_time(head, pieces) + one_second_at_a_time(minute, pieces)
    assert got == expected
    assert all(n == 200 for *_, n in got[1:])


def test_a_block_with_a_gap_averages_the_seconds_it_has() -> None:
    block = stream(1_000, 0, seed=3)
    keep = np.ones(1_000, bool)
    keep[450:480] = False  # 30 samples lost in the third second
    gappy = ImuBlock(
        *(
            np.asarray(a)[keep]
            for a in (block.t_ns, block.seq, block.gyro_dps, block.accel_g, block.temperature_c, block.status)
        )
    )
    got = [plain(item) for item in _TraceBins().add(gappy)]
    expected = one_second_at_a_time(gappy, _TraceBins())
    assert got == expected
    assert [n for *_, n in got] == [200, 200, 170, 200]
