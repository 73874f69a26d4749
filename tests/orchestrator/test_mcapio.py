"""Reading segment files however they are split, and recovering files torn by SIGKILL or truncation."""

from __future__ import annotations

import itertools
import math
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from orchestrator.mcapio import McapReadError, read_campaign_segments, read_channel, recover_mcap
from orchestrator.mcapwriter import McapWriter
from orchestrator.recorder import SegmentWriter
from procedures.estimate.segment import NS_PER_S, SegmentRecord
from tests.orchestrator.test_recorder import EPOCH_NS, PERIOD_NS, PROCEDURE, STATION, imu_arrays, record


def split_write(data_dir: Path, cuts: list[int], n: int = 600) -> None:
    """Two segments (samples [0, 300) and [300, 600)) written as files cut at sample indices ``cuts``."""
    arrays = imu_arrays(n)
    bounds = [0, *cuts, n]
    for file_index, (lo, hi) in enumerate(itertools.pairwise(bounds)):
        writer = SegmentWriter(
            data_dir / f"f{file_index}.mcap", station_meta=STATION, procedure_meta=PROCEDURE
        )
        writer.write_imu_arrays(*(values[lo:hi] for values in arrays.values()))
        for k in range(lo + (-lo) % 10, hi, 10):
            writer.write_table_state(EPOCH_NS + k * PERIOD_NS, 0.05 * k, 10.0, 1, 0)
        if file_index == len(bounds) - 2:
            # As the engine writes them: consecutive segments share their boundary instant.
            writer.write_segment(record("a", EPOCH_NS - PERIOD_NS, EPOCH_NS + 299 * PERIOD_NS))
            writer.write_segment(record("b", EPOCH_NS + 299 * PERIOD_NS, EPOCH_NS + 599 * PERIOD_NS))
        writer.finish()


def assert_same_segments(left: Path, right: Path) -> None:
    _, _, first = read_campaign_segments(left)
    _, _, second = read_campaign_segments(right)
    assert [s.record for s in first] == [s.record for s in second]
    for one, other in zip(first, second, strict=True):
        for name in ("t_ns", "seq", "gyro_dps", "accel_g", "temperature_c"):
            assert np.array_equal(getattr(one.imu, name), getattr(other.imu, name))
        for name in ("t_ns", "angle_deg", "rate_dps"):
            assert np.array_equal(getattr(one.table, name), getattr(other.table, name))


def test_segments_are_the_same_however_the_files_are_split(tmp_path: Path) -> None:
    layouts = {"one": [], "aligned": [300], "across": [150, 420, 421]}
    for name, cuts in layouts.items():
        (tmp_path / name).mkdir()
        split_write(tmp_path / name, cuts)
    _, _, segments = read_campaign_segments(tmp_path / "one")
    assert [len(s.imu) for s in segments] == [300, 300]
    assert segments[1].imu.seq[0] == 300 and len(segments[1].table) == 30
    assert_same_segments(tmp_path / "one", tmp_path / "aligned")
    assert_same_segments(tmp_path / "one", tmp_path / "across")
    for path in (tmp_path / "across").glob("*.mcap"):
        with open(path, "rb") as stream:
            assert make_reader(stream).get_summary() is not None


def test_incomplete_and_superseded_files_are_not_read(tmp_path: Path) -> None:
    split_write(tmp_path, [])
    for sub in ("incomplete", "superseded"):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "x.mcap").write_bytes((tmp_path / "f0.mcap").read_bytes())
    _, _, segments = read_campaign_segments(tmp_path)
    assert [len(s.imu) for s in segments] == [300, 300]


def test_a_torn_file_is_refused_with_one_line(tmp_path: Path) -> None:
    split_write(tmp_path, [])
    path = tmp_path / "f0.mcap"
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(McapReadError) as caught:
        read_campaign_segments(tmp_path)
    assert str(caught.value).startswith(f"{path}: not a complete MCAP file") and "\n" not in str(caught.value)


WRITER_SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    from orchestrator.recorder import SegmentWriter
    from tests.orchestrator.test_recorder import PROCEDURE, STATION, imu_arrays

    writer = SegmentWriter(sys.argv[1], station_meta=STATION, procedure_meta=PROCEDURE)
    block = 0
    while True:
        writer.write_imu_arrays(*imu_arrays(200, t0_ns=block * 10**9, seq0=block * 200, seed=block).values())
        writer.write_table_state(block * 10**9, float(block), 10.0, 1, 0)
        block += 1
        if block == 60:
            print("written", flush=True)
    """
)


def messages_readable_linearly(path: Path) -> int:
    count = 0
    with open(path, "rb") as stream:
        try:
            for _ in NonSeekingReader(stream).iter_messages(log_time_order=False):
                count += 1
        except McapError:
            pass
    return count


def test_sigkilled_writer_leaves_a_part_file_that_recovery_repairs(tmp_path: Path) -> None:
    path = tmp_path / "data" / "p0_seg.mcap"
    root = Path(__file__).resolve().parents[2]
    child = subprocess.Popen(
        [sys.executable, "-c", WRITER_SCRIPT, str(path)], cwd=root, stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "written"
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    part = path.with_name(path.name + ".part")
    assert sorted(p.name for p in path.parent.iterdir()) == [part.name]
    report = recover_mcap(part, tmp_path / "recovered.mcap")
    assert report.error is not None and report.bytes_lost >= 0  # the open chunk was only in memory
    assert report.messages_kept == messages_readable_linearly(part) > 60 * 10
    with open(tmp_path / "recovered.mcap", "rb") as stream:
        reader = make_reader(stream)
        assert reader.get_summary() is not None
        assert {m.name for m in reader.iter_metadata()} == {"station", "procedure"}
    seqs = [s for _t, block in read_channel(tmp_path / "recovered.mcap", "/imu") for s in block["seq"]]
    assert seqs == list(range(len(seqs)))


@pytest.fixture(scope="module")
def finished_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, list[tuple[int, int]]]:
    """A complete segment file of several chunks, and (end offset, message count) of each chunk."""
    path = tmp_path_factory.mktemp("src") / "s.mcap"
    writer = SegmentWriter(path, station_meta=STATION, procedure_meta=PROCEDURE)
    for block in range(30):
        writer.write_imu_arrays(*imu_arrays(200, t0_ns=block * 10**9, seq0=block * 200, seed=block).values())
        writer.write_raw(block * 10**9, bytes(range(256)) * 4)
    writer.finish()
    chunks = []
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
        assert summary is not None
        for index in summary.chunk_indexes:
            stream.seek(index.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(stream))
            count = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
            chunks.append((index.chunk_start_offset + index.chunk_length, count))
    assert len(chunks) >= 3
    return path.read_bytes(), chunks


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fraction=st.floats(min_value=0.0, max_value=1.0))
def test_recovery_of_a_file_truncated_anywhere(
    finished_file: tuple[bytes, list[tuple[int, int]]], tmp_path: Path, fraction: float
) -> None:
    data, chunks = finished_file
    cut = int(fraction * len(data))
    src = tmp_path / "torn.mcap"
    dst = tmp_path / "out.mcap"
    src.write_bytes(data[:cut])
    report = recover_mcap(src, dst)
    assert report.messages_kept == sum(count for end, count in chunks if end <= cut)
    assert 0 <= report.bytes_lost <= cut
    assert (report.error is None) == (cut == len(data))
    if report.error is None:
        assert report.bytes_lost == 0
    with open(dst, "rb") as stream:
        reader = make_reader(stream)
        assert reader.get_summary() is not None
        assert sum(1 for _ in reader.iter_messages()) == report.messages_kept


def test_recovery_of_garbage_never_raises(tmp_path: Path) -> None:
    src = tmp_path / "garbage.mcap"
    src.write_bytes(b"\x89MCAP0\r\n" + b"\x05" + (2**62).to_bytes(8, "little") + b"\x00" * 50)
    report = recover_mcap(src, tmp_path / "out.mcap")
    assert report.messages_kept == 0 and report.error is not None and report.bytes_lost == 8 + 9 + 50


def test_recovery_stops_at_a_message_on_an_undefined_channel(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    with open(src, "wb") as stream:
        writer = McapWriter(stream)
        writer.start(profile="fogcal", library="test")
        channel = writer.register_channel("/a", "json", 0)
        writer.add_message(channel, 1, b"{}", 1)
        writer.add_message(channel + 1, 2, b"{}", 2)
        writer.finish()
    report = recover_mcap(src, tmp_path / "out.mcap")
    assert report.messages_kept == 1
    assert report.error is not None and report.error.endswith(f"{src}: message on unknown channel 2")


finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    seconds=st.lists(
        st.tuples(st.lists(finite, min_size=6, max_size=6), st.none() | finite, st.integers(1, 400)),
        min_size=1,
        max_size=6,
    )
)
def test_soak_traces_read_back_bit_identical_with_null_as_nan(
    tmp_path: Path, seconds: list[tuple[list[float], float | None, int]]
) -> None:
    path = tmp_path / "soak.mcap"
    path.unlink(missing_ok=True)
    writer = SegmentWriter(path, station_meta=STATION, procedure_meta=PROCEDURE)
    for k, (values, temperature_c, n) in enumerate(seconds):
        temperature = math.nan if temperature_c is None else temperature_c
        writer.write_trace(EPOCH_NS + k * NS_PER_S, values[:3], values[3:], temperature, n)
    soak = SegmentRecord(
        "p0/soak", 0, 20.0, "+Z", "soak", 0.0, None, EPOCH_NS, EPOCH_NS + len(seconds) * NS_PER_S
    )
    writer.write_segment(soak)
    writer.finish()
    _, _, (segment,) = read_campaign_segments(tmp_path)
    trace = segment.trace
    assert trace.t_ns.tolist() == [EPOCH_NS + k * NS_PER_S for k in range(len(seconds))]
    assert trace.gyro_dps.tolist() == [v[:3] for v, _, _ in seconds]
    assert trace.accel_g.tolist() == [v[3:] for v, _, _ in seconds]
    assert trace.n.tolist() == [n for _, _, n in seconds]
    expected = [math.nan if t is None else t for _, t, _ in seconds]
    np.testing.assert_array_equal(trace.temperature_c, expected)
