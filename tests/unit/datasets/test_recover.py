"""``positioner recover``: whatever a damaged recording holds intact ends up in a complete,
indexed MCAP that the stock mcap reader reads through, and what could not be saved is counted
(DESIGN.md section 8: "corrupt or truncated MCAP files" get a clear one-line error and change
nothing; a killed logger's file is "repairable by a recover command")."""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from positioner.cli.main import app
from positioner.datasets import channels
from positioner.datasets.codec import codec, encode_json
from positioner.datasets.mcap_io import RunWriter
from positioner.datasets.reader import Recording
from positioner.datasets.recover import recover

HALL = channels.key("sim0", channels.HALL)
EST = channels.key("sim0", channels.ESTIMATE)
EVENTS = channels.key("sim0", channels.EVENTS)
N = 300  # samples per sample channel
TOTAL = 2 * N + 1  # and one event


def _write(path: Path, compression: str = "zstd") -> Path:
    """Three channels, about twenty chunks of ~3 kB each (chunks bounded by size)."""
    with RunWriter(path, fsync=False, chunk_size=3000, flush_interval_s=3600,
                   compression=compression) as w:
        h, e, ev = (w.channel(HALL, "HallSample"), w.channel(EST, "EstimatePose"),
                    w.channel(EVENTS, "json:event"))
        w.metadata("run", {"rig": "sim0"})
        w.write(ev, encode_json({"stamp_ns": 0, "node": "launcher", "type": "experiment_start",
                                 "detail": {}}), 0)
        for i in range(N):
            w.write(h, codec("HallSample").pack(1_000_000 * i, i, [0.1 * k for k in range(6)]),
                    1_000_000 * i + 10, sequence=i)
            w.write(e, codec("EstimatePose").pack(1_000_000 * i, i, 1e-6 * i, 0.0, 0.0, 0.0,
                                                  0.0, 0.0, 0, 0, 0, 0, 0.0),
                    1_000_000 * i + 20, sequence=i)
    return path


def _chunks(path: Path) -> list[tuple[int, int, int]]:
    """(start offset, end offset, messages) of every chunk, from the stock reader's index."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    out = []
    for ci in summary.chunk_indexes:
        n = 0
        with open(path, "rb") as f:
            f.seek(ci.chunk_start_offset + ci.chunk_length)  # the indexes follow the chunk
            blob = f.read(ci.message_index_length)
        pos = 0
        while pos < len(blob):  # message index records: op, len, channel, entries length
            length = int.from_bytes(blob[pos + 1:pos + 9], "little")
            n += int.from_bytes(blob[pos + 11:pos + 15], "little") // 16
            pos += 9 + length
        out.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, n))
    return out


def _read_back(path: Path) -> int:
    """Messages the stock reader finds; the summary (statistics, chunk indexes) must be there."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        n = sum(1 for _ in reader.iter_messages())
        assert summary.statistics.message_count == n
        assert len(summary.chunk_indexes) == summary.statistics.chunk_count
    return n


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _write(tmp_path_factory.mktemp("recover") / "run.mcap")


def test_a_chunk_failing_its_crc_is_skipped_and_its_messages_counted(tmp_path: Path) -> None:
    path = _write(tmp_path / "raw.mcap", compression="")  # uncompressed: a flip hits a payload
    start, end, n = _chunks(path)[3]
    blob = bytearray(path.read_bytes())
    blob[(start + end) // 2] ^= 0x10
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(blob))
    r = recover(bad, tmp_path / "out.mcap")
    assert r["skipped_chunks"] == [{"offset": start, "reason": "CRC mismatch", "lost": n,
                                    "kept": 0}]  # uncompressed: the flip is not located
    assert r["messages"] == TOTAL - n and r["lost"] == n
    assert _read_back(tmp_path / "out.mcap") == TOTAL - n
    # the reader refuses the file (analyze says so in one line); the copy reads
    with Recording(tmp_path / "out.mcap") as rec:
        assert sum(rec.counts().values()) == TOTAL - n


def test_a_flipped_chunk_opcode_is_recognised_by_the_chunks_own_layout(run: Path,
                                                                        tmp_path: Path) -> None:
    start, _, _ = _chunks(run)[2]
    blob = bytearray(run.read_bytes())
    blob[start] ^= 0x01  # CHUNK (0x06) -> MESSAGE_INDEX (0x07)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(blob))
    r = recover(bad, tmp_path / "out.mcap")
    assert r["messages"] == TOTAL and not r["skipped_chunks"] and not r["bad_records"]


def test_truncated_anywhere_keeps_every_complete_chunk(run: Path, tmp_path: Path) -> None:
    blob = run.read_bytes()
    chunks = _chunks(run)
    cuts = sorted({*range(0, len(blob), len(blob) // 97), *(e for _, e, _ in chunks),
                   *(e - 1 for _, e, _ in chunks), *(s + 9 for s, _, _ in chunks), len(blob) - 1})
    part = tmp_path / "run.mcap.part"
    out = tmp_path / "out.mcap"
    for cut in cuts:
        part.write_bytes(blob[:cut])
        if cut < 8:
            with pytest.raises(ValueError, match=r"run\.mcap\.part: (empty|not an MCAP)"):
                recover(part, out)
            continue
        r = recover(part, out)
        whole = sum(n for _, e, n in chunks if e <= cut)
        assert r["messages"] == whole, cut
        assert not r["skipped_chunks"] and not r["garbage_bytes"], cut
        assert r["truncated"] or cut > chunks[-1][1], cut
        assert _read_back(out) == whole, cut
        assert not Path(f"{out}.recovering").exists()


def test_no_bit_flip_crashes_recover_or_loses_messages_unsaid(run: Path, tmp_path: Path) -> None:
    blob = run.read_bytes()
    rng = random.Random(10)
    bad, out = tmp_path / "bad.mcap", tmp_path / "out.mcap"
    for off in sorted(rng.sample(range(len(blob)), 150)) + [0, 9, len(blob) - 1]:
        flipped = bytearray(blob)
        flipped[off] ^= 1 << rng.randrange(8)
        bad.write_bytes(bytes(flipped))
        try:
            r: dict[str, Any] = recover(bad, out)
        except ValueError as e:  # only the magic is beyond repair
            assert off < 8 and "not an MCAP file" in str(e)
            continue
        assert _read_back(out) == r["messages"], off
        said = (r["lost"] + r["orphans"] + r["lost_unknown_chunks"] + r["bad_records"]
                + r["garbage_bytes"] + r["missing"])
        assert r["messages"] + r["lost"] + r["orphans"] == TOTAL or said, (off, r)


def test_a_zero_filled_tail_is_dropped_like_a_torn_one(run: Path, tmp_path: Path) -> None:
    _, end, _ = _chunks(run)[4]
    part = tmp_path / "run.mcap.part"
    part.write_bytes(run.read_bytes()[:end] + bytes(5000))  # power loss: length kept, blocks not
    r = recover(part, tmp_path / "out.mcap")
    assert r["tail_bytes"] >= 5000 and r["truncated"]
    assert r["messages"] == sum(n for _, _, n in _chunks(run)[:5])


# -- the command ---------------------------------------------------------------------------

def _cli(*args: str) -> Any:
    return CliRunner().invoke(app, ["recover", *args])


def _one_error_line(res: Any, *needles: str) -> None:
    assert res.exit_code == 2, (res.exit_code, res.stdout, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("positioner: error: "), res.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_recover_reports_saved_lost_and_skipped_in_one_line(tmp_path: Path) -> None:
    path = _write(tmp_path / "raw.mcap", compression="")
    start, end, n = _chunks(path)[1]
    blob = bytearray(path.read_bytes())
    blob[(start + end) // 2] ^= 0x01
    cut = len(blob) - 300  # and the footer torn off: the stock reader refuses the file
    part = tmp_path / "raw.mcap.part"
    part.write_bytes(bytes(blob[:cut]))
    res = _cli(str(part), str(tmp_path / "fixed.mcap"))
    assert res.exit_code == 0, res.stderr
    lines = res.stdout.splitlines()
    assert len(lines) == 1, lines
    assert f": {TOTAL - n} messages saved, {n} lost, 1 chunk skipped (CRC mismatch)" in lines[0]
    assert "fixed.mcap" in lines[0] and res.stderr == ""
    assert _read_back(tmp_path / "fixed.mcap") == TOTAL - n


@pytest.mark.parametrize(("content", "needle"), [(b"", "empty file"),
                                                  (b"hello, world\n" * 10, "not an MCAP file")])
def test_a_file_that_is_not_mcap_is_one_error_line(tmp_path: Path, content: bytes,
                                                   needle: str) -> None:
    src = tmp_path / "in.mcap"
    src.write_bytes(content)
    _one_error_line(_cli(str(src), str(tmp_path / "out.mcap")), "in.mcap", needle)
    assert not any(p.name.startswith("out.mcap") for p in tmp_path.iterdir())


def test_recover_refuses_in_place_missing_input_and_an_existing_output(run: Path,
                                                                        tmp_path: Path) -> None:
    _one_error_line(_cli(str(run), str(run)), "OUT is IN")
    _one_error_line(_cli(str(tmp_path / "nope.mcap"), str(tmp_path / "o.mcap")), "no such file")
    _one_error_line(_cli(str(tmp_path), str(tmp_path / "o.mcap")), "is a directory")
    _one_error_line(_cli(str(run), str(tmp_path)), "is a directory")
    (tmp_path / "file").write_text("x")
    _one_error_line(_cli(str(run), str(tmp_path / "file" / "o.mcap")), "not a directory")
    out = tmp_path / "o.mcap"
    out.write_text("precious")
    _one_error_line(_cli(str(run), str(out)), "exists", "--force")
    assert out.read_text() == "precious"
    res = _cli(str(run), str(out), "--force")
    assert res.exit_code == 0 and _read_back(out) == TOTAL
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "o.mcap"]
