"""IMU ingest: decode + record in ``/imu`` blocks, frames per second on one core.

The driver's pipeline without the transport: :class:`drivers.frames.BlockDecoder` on 64 kB reads (the
size ``SerialImu`` reads from its port), :class:`drivers.imu.SequenceUnwrapper` and
:class:`drivers.imu.SampleTimebase` (exact anchor, as in a dry-run), then
:meth:`orchestrator.recorder.SegmentWriter.write_imu_arrays` into a real MCAP file (zstd chunks), finished
and fsynced. The frames are encoded beforehand and not timed. Single-threaded, so one core.

Reference: a KVH 1750 sends 36-byte frames at 921600 baud 8N1 (10 bits a byte): 921600 / 360 = 2,560
frames/s. Target (issue 6): > 100× that line rate.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import Result, exit_code, print_results
from drivers.frames import BlockDecoder, encode_frames, load_layout
from drivers.imu import SampleTimebase, SequenceUnwrapper
from orchestrator.recorder import PROCEDURE_METADATA_KEYS, STATION_METADATA_KEYS, SegmentWriter

KVH_LINE_RATE_FPS = 921600 / (36 * 10)
READ_BYTES = 1 << 16
RATE_HZ = 200.0
T0_NS = 1_767_225_600_000_000_000


def encoded_stream(layout_name: str, frames: int, seed: int = 7) -> bytes:
    """``frames`` consecutive frames of plausible IMU output in ``layout_name``."""
    layout = load_layout(layout_name)
    rng = np.random.default_rng(seed)
    gyro_dps = rng.normal(0.0, 0.01, (frames, 3)) + np.array([0.0, 0.0, 60.0])
    accel_g = rng.normal(0.0, 1e-4, (frames, 3)) + np.array([0.0, 0.0, 1.0])
    temperature_c = 20.0 + np.linspace(0.0, 1.0, frames)
    status = np.full(frames, layout.status_ok)
    return encode_frames(layout, np.arange(frames), gyro_dps, accel_g, temperature_c, status)


def ingest(layout_name: str, data: bytes, directory: Path) -> tuple[int, float]:
    """Decode and record ``data``; (good frames, CPU seconds of this process: one core, whatever else the
    machine is running)."""
    layout = load_layout(layout_name)
    meta = {key: "1" for key in STATION_METADATA_KEYS} | {"frame_layout": layout_name}
    procedure = {key: "bench" for key in PROCEDURE_METADATA_KEYS}
    start = time.process_time()
    decoder = BlockDecoder(layout)
    unwrapper = SequenceUnwrapper(layout.counter_modulus, RATE_HZ)
    timebase = SampleTimebase(RATE_HZ)
    timebase.set_anchor(T0_NS, 0)
    writer = SegmentWriter(directory / f"{layout_name}.mcap", station_meta=meta, procedure_meta=procedure)
    frames = 0
    for offset in range(0, len(data), READ_BYTES):
        block = decoder.feed(data[offset : offset + READ_BYTES])
        unwrapped, keep, _ = unwrapper.unwrap(block.sequence, None)
        if not unwrapped.size:
            continue
        writer.write_imu_arrays(
            timebase.times(unwrapped, 0),
            unwrapped,
            block.gyro_dps[keep],
            block.accel_g[keep],
            block.temperature_c[keep],
            block.status[keep],
        )
        frames += int(unwrapped.size)
    writer.finish()
    return frames, time.process_time() - start


def measure(frames: int) -> list[Result]:
    results: list[Result] = []
    with tempfile.TemporaryDirectory(prefix="fogcal-bench-") as tmp:
        for layout_name in ("fogcal_sim", "kvh1750"):
            data = encoded_stream(layout_name, frames)
            ingest(layout_name, data[: len(data) // 20], Path(tmp))  # warm caches (CRC tables, imports)
            good, seconds = ingest(layout_name, data, Path(tmp))
            if good != frames:
                raise RuntimeError(f"{layout_name}: decoded {good} of {frames} frames")
            rate = good / seconds
            results.append(Result(f"IMU ingest {layout_name}: frames/s (1 core)", rate, "frames/s"))
            results.append(
                Result.against(
                    f"IMU ingest {layout_name}: × KVH 1750 line rate", rate / KVH_LINE_RATE_FPS, "x", "> 100"
                )
            )
    return results


def run(quick: bool) -> list[Result]:
    return measure(200_000 if quick else 1_000_000)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=1_000_000, help="frames per layout (default 1e6)")
    args = parser.parse_args(argv)
    results = measure(args.frames)
    print_results("IMU ingest benchmark", results)
    return exit_code(results)


if __name__ == "__main__":
    sys.exit(main())
