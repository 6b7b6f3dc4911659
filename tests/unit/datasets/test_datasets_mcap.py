"""Run writer, fast reader, recovery and DataFrames (DESIGN.md section 8: a killed logger loses
at most one flush window, and its truncated file stays readable and repairable)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory

from positioner.datasets import channels
from positioner.datasets.codec import codec, encode_json
from positioner.datasets.frames import to_dataframe, to_parquet
from positioner.datasets.mcap_io import RunWriter
from positioner.datasets.mcap_records import (
    MESSAGE_FIXED,
    MESSAGE_PREFIX,
    ChannelRecord,
    Chunk,
    ChunkError,
    Opcode,
    chunk_data,
    chunk_records,
    message_at,
    parse_record,
)
from positioner.datasets.mcap_stream import McapFile
from positioner.datasets.proto import file_descriptor_set
from positioner.datasets.reader import Recording
from positioner.datasets.recover import recover

HALL = channels.key("sim0", channels.HALL)
EST = channels.key("sim0", channels.ESTIMATE)
EVENTS = channels.key("sim0", channels.EVENTS)
DATA = Path(__file__).parents[2] / "data"


def _hall(i: int) -> bytes:
    return codec("HallSample").pack(1_000_000 * i, i, [i + k / 10 for k in range(6)])


def _est(i: int) -> bytes:
    return codec("EstimatePose").pack(1_000_000 * i, i, 1e-6 * i, 2e-6, 3e-6, 0.0, 0.1, -0.1,
                                      i % 8, 7 - i % 8, i // 8, -1, 0.25)


def _write_run(path: Path, n: int = 500, **kw: Any) -> dict[str, Any]:
    with RunWriter(path, fsync=False, **kw) as w:
        h, e, ev = (w.channel(HALL, "HallSample"), w.channel(EST, "EstimatePose"),
                    w.channel(EVENTS, "json:event"))
        w.metadata("run", {"rig": "sim0", "experiment": "unit"})
        w.write(ev, encode_json({"stamp_ns": 0, "node": "launcher", "type": "experiment_start",
                                 "detail": {}}), 0)
        for i in range(n):
            w.write(h, _hall(i), 1_000_000 * i + 10, sequence=i)
            w.write(e, _est(i), 1_000_000 * i + 20, sequence=i)
            if i == n // 2:
                w.flush()  # two chunks
        return w.stats()


def test_round_trip_keeps_every_value_and_finalises_atomically(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    stats = _write_run(path)
    assert path.exists() and not Path(f"{path}.part").exists()
    assert stats[HALL] == {"count": 500, "gaps": 0, "missing": 0, "first_seq": 0,
                           "last_seq": 499, "out_of_order": 0}
    with Recording(path) as rec:
        assert not rec.truncated
        assert rec.topics() == {HALL: "HallSample", EST: "EstimatePose", EVENTS: "json:event"}
        assert rec.counts() == {HALL: 500, EST: 500, EVENTS: 1}
        assert rec.metadata() == {"run": {"rig": "sim0", "experiment": "unit"}}
        hall = rec.read(HALL)
        np.testing.assert_array_equal(hall["seq"], np.arange(500))
        np.testing.assert_array_equal(hall["log_time_ns"], 1_000_000 * np.arange(500) + 10)
        assert hall["volts"][7].tolist() == [7 + k / 10 for k in range(6)]
        est = rec.read(EST)
        assert est["section_y"].dtype == np.int32 and est["section_y"][3] == 4
        assert rec.json(EVENTS)[0]["type"] == "experiment_start"
        assert [t for t, _, _ in rec.messages([EST])] == [EST] * 500


def test_stock_mcap_reader_decodes_our_files_to_the_same_values(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_run(path, n=50)
    with Recording(path) as rec:
        ours = rec.read(EST)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 101
        assert {c.topic for c in summary.channels.values()} == {HALL, EST, EVENTS}
        decoded = list(reader.iter_decoded_messages(topics=[EST]))
    assert len(decoded) == 50
    for i, (schema, _channel, message, proto) in enumerate(decoded):
        assert schema is not None and schema.name == "positioner.v1.EstimatePose"
        assert message.log_time == ours["log_time_ns"][i]
        for name in ("stamp_ns", "seq", "x", "psi", "section_x", "pitch_y", "residual"):
            assert getattr(proto, name) == ours[name][i]


def test_payloads_that_do_not_decode_are_skipped_and_counted(tmp_path: Path) -> None:
    """DESIGN.md section 8: a bad payload (here one a client put on a sample channel) is a
    counted, skipped record, never a traceback in every analysis of the file."""
    path = tmp_path / "run.mcap"
    with RunWriter(path, fsync=False) as w:
        h = w.channel(HALL, "HallSample")
        for i in range(10):
            w.write(h, _hall(i), i, sequence=i)
            if i in (3, 7):
                w.write(h, b"OPERATOR-SETPOINT" if i == 3 else b"\xff" * len(_hall(0)), i)
    with Recording(path) as rec:
        got = rec.read(HALL)
        assert rec.undecodable == 2
        np.testing.assert_array_equal(got["seq"], np.arange(10))


def test_truncated_part_file_reads_up_to_the_last_flushed_chunk(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    w = RunWriter(path, fsync=False, flush_interval_s=3600)
    h = w.channel(HALL, "HallSample")
    for i in range(300):
        w.write(h, _hall(i), i, sequence=i)
    w.flush()
    for i in range(300, 400):  # buffered, not yet on disk
        w.write(h, _hall(i), i, sequence=i)
    snapshot = tmp_path / "snapshot.mcap.part"
    shutil.copy(w.part_path, snapshot)
    w.close()
    with Recording(snapshot) as rec:
        assert rec.truncated
        assert rec.counts() == {HALL: 300}
        np.testing.assert_array_equal(rec.read(HALL)["seq"], np.arange(300))


def test_every_prefix_of_a_file_reads_without_raising(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_run(path, n=200)
    blob = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    seen = []
    for n in sorted({*range(8, 400, 7), *range(8, len(blob), max(1, len(blob) // 150)),
                     len(blob) - 1}):
        cut.write_bytes(blob[:n])
        with Recording(cut) as rec:
            assert rec.truncated
            counts = rec.counts()
            if HALL in counts:
                assert len(rec.read(HALL)["seq"]) == counts[HALL]
            seen.append(sum(counts.values()))
    assert seen == sorted(seen) and seen[-1] == 401  # never loses what a shorter prefix had


def test_writes_flush_on_the_time_bound(tmp_path: Path) -> None:
    w = RunWriter(tmp_path / "run.mcap", fsync=False, flush_interval_s=0.05)
    h = w.channel(HALL, "HallSample")
    w.write(h, _hall(0), 0, sequence=0)
    time.sleep(0.06)
    w.tick()  # no more writes: the timer flushes
    with Recording(w.part_path) as rec:
        assert rec.counts() == {HALL: 1}
    w.write(h, _hall(1), 1, sequence=1)
    time.sleep(0.06)
    w.write(h, _hall(2), 2, sequence=2)  # a write past the bound flushes too
    with Recording(w.part_path) as rec:
        assert rec.counts() == {HALL: 3}
    w.abort()
    assert w.part_path.exists() and not w.path.exists()


def test_a_killed_writer_loses_at_most_the_flush_window(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    window_s = 0.1
    # log times are CLOCK_MONOTONIC, shared by both processes on Linux
    script = textwrap.dedent(f"""
        import time
        from positioner.datasets.codec import codec
        from positioner.datasets.mcap_io import RunWriter
        w = RunWriter({str(path)!r}, flush_interval_s={window_s}, fsync=False)
        h = w.channel({HALL!r}, "HallSample")
        c = codec("HallSample")
        i = 0
        while True:
            w.write(h, c.pack(i, i, [0.0] * 6), time.monotonic_ns(), sequence=i)
            if i == 100:
                print("ready", flush=True)
            i += 1
            time.sleep(0.0005)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        time.sleep(0.5)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        killed_ns = time.monotonic_ns()
        proc.wait(timeout=10)
    with Recording(f"{path}.part") as rec:
        data = rec.read(HALL)
    assert rec.truncated and len(data["seq"]) > 100
    np.testing.assert_array_equal(data["seq"], np.arange(len(data["seq"])))  # a clean prefix
    lost_s = (killed_ns - int(data["log_time_ns"][-1])) * 1e-9
    assert lost_s < window_s + 0.05  # the window, plus scheduling slack of this 2-core box


def test_sequence_gaps_are_counted_per_channel(tmp_path: Path) -> None:
    with RunWriter(tmp_path / "run.mcap", fsync=False) as w:
        h, e = w.channel(HALL, "HallSample"), w.channel(EST, "EstimatePose")
        for s in (5, 6, 9, 10, 20, 21):
            w.write(h, _hall(s), s, sequence=s)
        for s in (0, 1, 2):
            w.write(e, _est(s), s, sequence=s)
        ev = w.channel(EVENTS, "json:event")
        w.write(ev, b"{}", 0)
        w.write(ev, b"{}", 1)
        stats = w.stats()
    assert stats[HALL] == {"count": 6, "gaps": 2, "missing": 11, "first_seq": 5,
                           "last_seq": 21, "out_of_order": 0}
    assert stats[EST]["gaps"] == 0 and stats[EST]["count"] == 3
    assert stats[EVENTS]["count"] == 2 and stats[EVENTS]["gaps"] == 0


@pytest.mark.parametrize("content", [b"", b"hello", b"PK\x03\x04" + bytes(100),
                                     b"\x89MCAP0\r\n" + b"\x05" + bytes(20)])
def test_garbage_files_get_a_one_line_error_naming_the_file(tmp_path: Path,
                                                            content: bytes) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    with pytest.raises(ValueError, match=rf"^{bad}: not an MCAP file") as e:
        Recording(bad)
    assert "\n" not in str(e.value)


def test_a_corrupt_chunk_is_left_out_and_reported_not_misread(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_run(path, n=100, compression="")
    blob = bytearray(path.read_bytes())
    i = blob.index(_hall(50))
    blob[i + 30] ^= 0xFF  # uncompressed: nothing says where in the chunk the flip is
    path.write_bytes(bytes(blob))
    with Recording(path) as rec:
        assert rec.read(HALL)["seq"].tolist() == list(range(51, 100))
        (d,) = rec.damage()
        assert d["reason"] == "CRC mismatch" and d["kept"] == 0 and d["lost"] == 2 * 51 + 1
        assert d["topics"][HALL] == {"kept": 0, "lost": 51, "from_ns": 10,
                                     "to_ns": 50_000_010}


def test_unknown_topic_and_wrong_reader_are_one_line_errors(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_run(path, n=3)
    with Recording(path) as rec:
        with pytest.raises(ValueError, match="no topic 'nope'; topics: "):
            rec.read("nope")
        with pytest.raises(ValueError, match="use json"):
            rec.read(EVENTS)
        with pytest.raises(ValueError, match="use read"):
            rec.json(HALL)
    with RunWriter(tmp_path / "x.mcap", fsync=False) as w, pytest.raises(ValueError,
                                                                       match="unknown message"):
        w.channel(HALL, "Hall")


def test_recover_rewrites_a_truncated_file_into_a_finalised_one(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    w = RunWriter(path, fsync=False, flush_interval_s=3600)
    h, ev = w.channel(HALL, "HallSample"), w.channel(EVENTS, "json:event")
    w.metadata("run", {"rig": "sim0"})
    w.write(ev, encode_json({"stamp_ns": 0, "node": "n", "type": "t", "detail": 1}), 0)
    for i in (*range(100), *range(105, 150)):
        w.write(h, _hall(i), i, sequence=i)
    part = w.abort()
    out = recover(part, path)
    assert out["truncated"] and out["messages"] == 146
    assert out["counts"] == {HALL: 145, EVENTS: 1}
    assert out["stats"][HALL]["missing"] == 5
    with Recording(path) as rec:
        # the metadata copied, and the copy marked as one (the catalog lists it as recovered)
        assert not rec.truncated and rec.metadata() == {
            "run": {"rig": "sim0"}, "recovered": {"messages": "146", "chunks_skipped": "0"}}
        assert rec.read(HALL)["seq"].tolist() == [*range(100), *range(105, 150)]
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 146
    recover(path, path)  # in place is safe
    with Recording(path) as rec:
        assert rec.counts() == {HALL: 145, EVENTS: 1}


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4,
                                         CompressionType.NONE])
def test_reads_files_of_the_stock_writer(tmp_path: Path, compression: CompressionType) -> None:
    path = tmp_path / "stock.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=compression, chunk_size=2000)
        w.start()
        sid = w.register_schema("positioner.v1.HallSample", "protobuf", file_descriptor_set())
        cid = w.register_channel(HALL, "protobuf", sid)
        for i in range(100):
            w.add_message(cid, i, _hall(i), i, i)
        w.finish()
    with Recording(path) as rec:
        assert rec.topics() == {HALL: "HallSample"} and not rec.truncated
        np.testing.assert_array_equal(rec.read(HALL)["seq"], np.arange(100))


def test_dataframe_expands_named_elements_and_indexes_by_time(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_run(path, n=20)
    df = to_dataframe(path, HALL)
    assert list(df.columns) == ["stamp_ns", "seq", "A_x", "A_y", "B_x", "B_y", "C_x", "C_y",
                                "log_time_ns"]
    assert df.index.name == "time_s" and df.index[0] == 0.0
    assert df.index[5] == pytest.approx(5e-3) and df["B_x"].iloc[3] == pytest.approx(3.2)
    out = to_parquet(path, EST, tmp_path / "est.parquet")
    back = __import__("pandas").read_parquet(out)
    assert back["section_x"].tolist() == [i % 8 for i in range(20)]


def test_golden_file_decodes_to_its_expected_content() -> None:
    expected = json.loads((DATA / "golden-small.json").read_text())
    with Recording(DATA / "golden-small.mcap") as rec:
        assert not rec.truncated
        assert rec.topics() == expected["topics"]
        assert rec.counts() == expected["counts"]
        assert rec.metadata() == expected["metadata"]
        for topic, columns in expected["samples"].items():
            got = rec.read(topic)
            assert set(got) == set(columns)
            for name, values in columns.items():
                assert got[name].tolist() == values, (topic, name)
        for topic, messages in expected["json"].items():
            assert rec.json(topic) == messages


def test_a_torn_last_chunk_of_a_part_file_is_dropped_not_fatal(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    w = RunWriter(path, fsync=False, flush_interval_s=3600, compression="")
    h = w.channel(HALL, "HallSample")
    for i in range(20):
        w.write(h, _hall(i), i, sequence=i)
        if i == 9:
            w.flush()
    part = w.abort()
    blob = bytearray(part.read_bytes())
    i = blob.index(_hall(15))
    blob[i + 30] ^= 0xFF  # corrupt the last chunk, as a power loss before fsync might
    torn = tmp_path / "torn.mcap.part"
    torn.write_bytes(bytes(blob))
    with Recording(torn) as rec:
        assert rec.truncated and rec.counts() == {HALL: 10}


def test_stamps_are_the_stamp_seq_and_log_time_columns_of_read(tmp_path: Path) -> None:
    """``stamps`` gives the rows ``read`` gives (same order, same skipped payloads), from
    indexed chunks, a walked (unindexed) last chunk and payloads off the fixed layout."""
    from positioner.datasets.proto import message_class

    path = tmp_path / "run.mcap"
    w = RunWriter(path, fsync=False, flush_interval_s=3600)
    h, e = w.channel(HALL, "HallSample"), w.channel(EST, "EstimatePose")
    w.write(w.channel(EVENTS, "json:event"), b"{}", 0)
    for i in range(300):
        w.write(h, _hall(i), 1_000_000 * i + 10, sequence=i)
        w.write(e, _est(i), 1_000_000 * i + 20, sequence=i)
        if i == 100:  # a stock serializer's encoding (zero stamp omitted), and two bad ones
            w.write(h, message_class("HallSample")(stamp_ns=0, seq=7, volts=[1.0] * 6)
                    .SerializeToString(), 5)
            w.write(h, b"OPERATOR-SETPOINT", 6)
            w.write(h, b"\xff" * len(_hall(0)), 7)
        if i == 120:  # a chunk ending in a payload shorter than the layout
            w.write(h, b"short", 8)
        if i in (120, 250):
            w.flush()
    snapshot = tmp_path / "snapshot.mcap.part"  # the last 49 samples are not on disk yet
    shutil.copy(w.part_path, snapshot)
    w.close()
    for p in (path, snapshot):
        with Recording(p) as rec:
            for topic in (HALL, EST):
                got = rec.stamps(topic)
                full = rec.read(topic)
                assert set(got) == {"stamp_ns", "seq", "log_ns"}
                assert got["stamp_ns"].dtype == np.int64 and got["seq"].dtype == np.uint64
                assert got["log_ns"].dtype == np.uint64
                np.testing.assert_array_equal(got["stamp_ns"], full["stamp_ns"])
                np.testing.assert_array_equal(got["seq"], full["seq"])
                np.testing.assert_array_equal(got["log_ns"], full["log_time_ns"])
            n = 300 if p == path else 251
            assert rec.stamps(HALL)["seq"].tolist() == [*range(101), 7, *range(101, n)]
            assert rec.stamps(HALL)["stamp_ns"][101] == 0
            assert rec.undecodable == 3  # each bad payload counted once, however often read
            with pytest.raises(ValueError, match="not fixed-layout samples; use json"):
                rec.stamps(EVENTS)


def test_stamps_of_an_empty_channel_and_of_a_corrupt_chunk(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with RunWriter(path, fsync=False) as w:
        w.channel(HALL, "HallSample")
    with Recording(path) as rec:
        got = rec.stamps(HALL)
        assert {k: v.size for k, v in got.items()} == {"stamp_ns": 0, "seq": 0, "log_ns": 0}
    _write_run(path, n=100, compression="")
    blob = bytearray(path.read_bytes())
    blob[blob.index(_hall(50)) + 30] ^= 0xFF
    path.write_bytes(bytes(blob))
    with Recording(path) as rec:
        for _ in range(2):  # the damaged chunk is left out each time, not read as good
            assert rec.stamps(HALL)["seq"].tolist() == list(range(51, 100))


@pytest.mark.parametrize("cache_bytes", [0, 10_000, 1 << 30])
def test_chunks_are_decompressed_once_across_channel_reads(tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           cache_bytes: int) -> None:
    """Every chunk holds every channel: reading a second channel (or its stamps) takes the
    chunks the first read decompressed, within ``cache_bytes``; the values never change."""
    path = tmp_path / "run.mcap"
    _write_run(path, n=500)  # two chunks of ~45 kB each
    calls: list[int] = []
    crc_calls: list[int] = []
    real = McapFile.decompress
    import zlib as _zlib

    from positioner.datasets import mcap_records

    def counting(self: McapFile, c: Chunk) -> bytes:
        calls.append(c.offset)
        return real(self, c)

    class _Zlib:
        @staticmethod
        def crc32(data: bytes) -> int:
            crc_calls.append(len(data))
            return _zlib.crc32(data)

    monkeypatch.setattr(McapFile, "decompress", counting)
    monkeypatch.setattr(mcap_records, "zlib", _Zlib)
    with Recording(path, cache_bytes=cache_bytes) as rec:
        chunks = len(list(rec._chunks()))
        first = rec.read(HALL)
        rec.read(EST)
        rec.stamps(HALL)
        again = rec.read(HALL)
        for k, v in first.items():
            np.testing.assert_array_equal(again[k], v)
        assert chunks == 2
        assert len(crc_calls) == chunks  # each chunk's CRC checked once
        # 10 kB is smaller than a chunk: nothing kept, every read decompresses again
        assert len(calls) == (chunks if cache_bytes > 10_000 else 4 * chunks)
    assert rec._file.cache == {}  # closed: released


@pytest.mark.parametrize("corrupt", [None, 0, 1, 4])
def test_chunks_decompressed_ahead_in_a_thread_read_the_same(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch,
                                                             corrupt: int | None) -> None:
    """A first read decompresses every other chunk in a helper thread: the same columns as
    without it, a corrupt chunk (the caller's or the helper's) left out the same way, and no
    thread outlives the read."""
    import threading

    from positioner.datasets import reader as reader_mod

    path = tmp_path / "run.mcap"
    with RunWriter(path, fsync=False, compression="") as w:
        h, e = w.channel(HALL, "HallSample"), w.channel(EST, "EstimatePose")
        for i in range(600):
            w.write(h, _hall(i), 1_000_000 * i + 10, sequence=i)
            w.write(e, _est(i), 1_000_000 * i + 20, sequence=i)
            if i % 100 == 99:
                w.flush()  # six chunks
    if corrupt is not None:
        blob = bytearray(path.read_bytes())
        blob[blob.index(_hall(100 * corrupt + 50)) + 30] ^= 0xFF
        path.write_bytes(bytes(blob))
    got = {}
    for ahead in (0, 3):
        monkeypatch.setattr(reader_mod, "PREFETCH_CHUNKS", ahead)
        with Recording(path) as rec:
            assert len(list(rec._chunks())) == 6
            got[ahead] = (rec.read(HALL), rec.stamps(EST))
        assert not [t for t in threading.enumerate() if t.name == "positioner-decompress"]
    for k, v in got[0][0].items():
        np.testing.assert_array_equal(got[3][0][k], v)
    for k, v in got[0][1].items():
        np.testing.assert_array_equal(got[3][1][k], v)
    lost = set() if corrupt is None else set(range(100 * corrupt, 100 * corrupt + 100))
    assert got[3][0]["seq"].tolist() == [i for i in range(600) if i not in lost]


# -- the record layer (mcap_records): what the reader and recover share ----------------------
def _message_record(cid: int, seq: int, data: bytes) -> bytes:
    return struct.pack("<BQHIQQ", Opcode.MESSAGE, MESSAGE_FIXED + len(data), cid, seq, seq, seq) \
        + data


def _chunk(raw: bytes, compression: str = "", crc: int | None = None) -> tuple[Chunk, bytes]:
    data = zstandard.ZstdCompressor().compress(raw) if compression == "zstd" else raw
    return Chunk(0, 0, len(data), compression, len(raw),
                 zlib.crc32(raw) if crc is None else crc), data


@pytest.mark.parametrize("tail", [b"\x05\x10", _message_record(1, 3, b"xyz")[:-1],
                                  struct.pack("<BQ", Opcode.MESSAGE, 4) + bytes(4)])
def test_a_chunks_whole_records_before_a_break_come_out_then_the_break_is_named(
        tail: bytes) -> None:
    """A head cut short, a record overrunning the chunk, a message shorter than its fixed
    fields: the records before it are framed and yielded, then one ChunkError where it is."""
    good = _message_record(1, 1, b"ab") + _message_record(2, 2, b"")
    chunk, raw = _chunk(good + tail)
    got = []
    with pytest.raises(ChunkError, match="chunk at offset 0 is corrupt") as e:
        for _op, pos, _length in chunk_records(chunk, raw):
            got.append(message_at(raw, pos))
    assert e.value.reason == "records overrun"
    assert got == [(1, 1, 1, 1, b"ab"), (2, 2, 2, 2, b"")]
    assert [r[1] for r in chunk_records(*_chunk(good))] == [0, len(good) - MESSAGE_PREFIX]


@pytest.mark.parametrize(("compression", "crc", "reason"), [
    ("zstd", None, None), ("", None, None), ("zstd", 1, "CRC mismatch"),
    ("brotli", None, "unsupported compression 'brotli'")])
def test_chunk_data_checks_size_and_crc_once_and_says_why_it_refuses(
        compression: str, crc: int | None, reason: str | None) -> None:
    raw = _message_record(1, 1, b"payload")
    chunk, data = _chunk(raw, compression, crc)
    if reason is None:
        assert chunk_data(chunk, data) == raw and chunk.verified
        chunk.crc ^= 1  # verified: a re-read does not pay for the CRC again
        assert chunk_data(chunk, data) == raw
        return
    with pytest.raises(ChunkError) as e:
        chunk_data(chunk, data)
    assert e.value.reason == reason and "chunk at offset 0" in str(e.value)
    assert not chunk.verified
    if compression == "zstd":  # damaged compressed bytes and a wrong size are said as such
        with pytest.raises(ChunkError) as e:
            chunk_data(chunk, data[:-3])
        assert e.value.reason == "does not decompress"
        chunk.uncompressed_size += 1
        with pytest.raises(ChunkError) as e:
            chunk_data(chunk, data)
        assert e.value.reason == "size mismatch"


def test_a_record_with_fields_appended_reads_but_is_no_exact_fit() -> None:
    """The spec lets later versions append fields: the reader takes them, recover's test of
    a record against garbage wants an exact fit."""
    body = struct.pack("<HH", 3, 1) + b"".join(
        struct.pack("<I", len(s)) + s for s in (b"positioner/sim0/events", b"json")) \
        + struct.pack("<I", 0)
    rec = parse_record(Opcode.CHANNEL, body, exact=True)
    assert rec == ChannelRecord(3, 1, "positioner/sim0/events", "json", {})
    assert parse_record(Opcode.CHANNEL, body + b"new field") == rec
    with pytest.raises(ValueError, match="does not match its fields"):
        parse_record(Opcode.CHANNEL, body + b"new field", exact=True)
    with pytest.raises(ValueError):
        parse_record(Opcode.CHANNEL, body[:-1])
