"""The run writer's bounds on what a crash or a full disk can cost (DESIGN.md section 8): chunks
end on a recording-time bound as well as on size and wall time, and a write the disk refuses
leaves the file at its last whole chunk with the chunk that did not fit kept for ``rescue``."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from positioner.datasets import channels
from positioner.datasets.codec import codec
from positioner.datasets.mcap_io import RunWriter
from positioner.datasets.reader import Recording

HALL = channels.key("sim0", channels.HALL)
EST = channels.key("sim0", channels.ESTIMATE)
MS = 1_000_000


def _hall(i: int) -> bytes:
    return codec("HallSample").pack(MS * i, i, [i + k / 10 for k in range(6)])


def _spans(path: Path) -> list[tuple[int, int, int]]:
    """(start, end, message count) of each chunk, from the file's chunk index."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    with Recording(path) as rec:
        total = sum(rec.counts().values())
    idx = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert sum(1 for _ in idx) and total
    return [(c.message_start_time, c.message_end_time, c.uncompressed_size) for c in idx]


def test_message_writes_end_chunks_within_a_second_of_recording(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    # no size or wall-time bound reached: only the recording-time bound ends chunks
    with RunWriter(path, fsync=False, flush_interval_s=3600, chunk_size=1 << 30) as w:
        h = w.channel(HALL, "HallSample")
        for i in range(3500):  # 3.5 s at 1 kHz
            w.write(h, _hall(i), MS * i, sequence=i)
    spans = _spans(path)
    assert len(spans) == 4
    assert all(end - start < 1_000_000_000 for start, end, _ in spans)
    with Recording(path) as rec:
        np.testing.assert_array_equal(rec.read(HALL)["seq"], np.arange(3500))


def test_block_writes_end_chunks_within_a_second_of_recording(tmp_path: Path) -> None:
    """The in-process runner's blocks (``write_rows``, a block per channel) obey the same
    bound, a block that straddles it split, and each channel's order is kept."""
    path = tmp_path / "run.mcap"
    c = codec("HallSample")
    n, block = 4200, 700  # blocks of 0.7 s: every other one straddles a bound
    rows = np.stack([np.frombuffer(_hall(i), np.uint8) for i in range(n)])
    with RunWriter(path, fsync=False, flush_interval_s=3600, chunk_size=1 << 30) as w:
        h, e = w.channel(HALL, "HallSample"), w.channel(EST, "HallSample")
        for b in range(0, n, block):
            seq = np.arange(b, b + block)
            w.write_rows(h, rows[b:b + block], MS * seq, 0, seq)
            w.write_rows(e, rows[b:b + block], MS * seq + 1, 0, seq)
    spans = _spans(path)
    assert all(end - start < 1_000_000_000 for start, end, _ in spans), spans
    assert len(spans) >= 5  # 4.2 s of recording
    with Recording(path) as rec:
        for key in (HALL, EST):
            np.testing.assert_array_equal(rec.read(key)["seq"], np.arange(n))
    assert c.size == rows.shape[1]


def test_a_nonpositive_chunk_span_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="chunk_span_s must be > 0 s"):
        RunWriter(tmp_path / "x.mcap", chunk_span_s=0)
    assert not list(tmp_path.iterdir())


_FULL = textwrap.dedent("""
    import resource, signal, sys
    from positioner.datasets.codec import codec
    from positioner.datasets.mcap_io import RunWriter
    # a file may not grow past LIMIT bytes (EFBIG instead of SIGXFSZ): the disk is 'full'
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    out, rescued, limit = sys.argv[1], sys.argv[2], int(sys.argv[3])
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    w = RunWriter(out, fsync=False, flush_interval_s=3600, chunk_span_s=0.2, compression="")
    w.metadata("run", {{"experiment": "full"}})
    h = w.channel({hall!r}, "HallSample")
    c = codec("HallSample")
    i = 0
    try:
        while True:
            w.write(h, c.pack(i * 1_000_000, i, [0.5] * 6), i * 1_000_000, sequence=i)
            i += 1
    except OSError as e:
        pending = w.pending()
        path, n = w.rescue(rescued, {{"rescued": {{"reason": e.strerror or str(e)}}}})
        w.abort()
        print(w.stats()[{hall!r}]["count"], pending, n, flush=True)
""")


def test_a_full_disk_costs_nothing_the_unwritten_chunk_is_rescued(tmp_path: Path) -> None:
    """A write refused (here EFBIG under RLIMIT_FSIZE, as ENOSPC on a full disk): the ``.part``
    is cut back to its last whole chunk (no torn record), and ``rescue`` writes the chunk that
    did not fit as a complete recording elsewhere: the two files hold every message once."""
    out, rescued = tmp_path / "run.mcap", tmp_path / "rescued" / "run.rescued.mcap"
    rescued.parent.mkdir()
    done = subprocess.run(
        [sys.executable, "-c", _FULL.format(hall=HALL), str(out), str(rescued), "60000"],
        capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 0, done.stderr
    written, pending, n = map(int, done.stdout.split())
    assert pending == n > 0
    part = Path(f"{out}.part")
    assert part.stat().st_size <= 60000
    with Recording(part) as rec:
        kept = rec.read(HALL)["seq"]
        assert rec.truncated
    with Recording(rescued) as rec:
        assert not rec.truncated
        saved = rec.read(HALL)["seq"]
        assert rec.metadata()["rescued"]["reason"]
        assert rec.metadata()["run"] == {"experiment": "full"}
    # every message the writer took (its count) is in exactly one of the two files, in order
    np.testing.assert_array_equal(np.concatenate([kept, saved]), np.arange(written))
    assert len(saved) == n and len(kept) > 0
