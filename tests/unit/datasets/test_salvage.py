"""Salvage inside damaged chunks (issue 17, items 1 and 2): a torn or damaged chunk gives back
the records before the damage, every salvaged message byte for byte the original's; the
reader and ``analyze`` go on around the damage and say what was lost; only a file with
nothing salvageable is an error."""

from __future__ import annotations

import random
import struct
from collections import Counter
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
N = 1500  # samples per channel: one chunk of ~200 kB, several zstd blocks
STEP_NS = 500_000  # 2 kHz: the whole run within one chunk's time bound (1 s)


def _write(path: Path, n: int = N, chunk_size: int = 4 << 20) -> Path:
    rng = random.Random(7)  # noisy values, as a stage's: zstd keeps most as raw literals
    with RunWriter(path, fsync=False, chunk_size=chunk_size, flush_interval_s=3600) as w:
        h, e, ev = (w.channel(HALL, "HallSample"), w.channel(EST, "EstimatePose"),
                    w.channel(EVENTS, "json:event"))
        w.write(ev, encode_json({"stamp_ns": 0, "node": "launcher",
                                 "type": "experiment_start", "detail": {}}), 0)
        for i in range(n):
            t = STEP_NS * (i + 1)
            w.write(h, codec("HallSample").pack(t, i, [rng.gauss(0, 1) for _ in range(6)]),
                    t + 10, sequence=i)
            w.write(e, codec("EstimatePose").pack(t, i, *[rng.gauss(0, 1e-6) for _ in range(6)],
                                                  0, 0, 0, 0, 0.0), t + 20, sequence=i)
    return path


def _messages(path: Path) -> Counter[tuple[str, int, int, bytes]]:
    with open(path, "rb") as f:
        return Counter((ch.topic, m.sequence, m.log_time, m.data)
                       for _, ch, m in make_reader(f).iter_messages(log_time_order=False))


def _chunk(blob: bytes) -> tuple[int, int]:
    """(record offset, data offset) of the first chunk."""
    pos = 8
    while blob[pos] != 0x06:
        pos += 9 + struct.unpack_from("<Q", blob, pos + 1)[0]
    clen = struct.unpack_from("<I", blob, pos + 9 + 28)[0]
    return pos, pos + 9 + 32 + clen + 8


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Counter[Any]]:
    path = _write(tmp_path_factory.mktemp("salvage") / "run.mcap")
    return path, _messages(path)


def _salvaged(bad: bytes, tmp: Path, original: Counter[Any]) -> int:
    """Messages recover saves of ``bad``; asserts each one is the original's, byte for byte."""
    src, out = tmp / "bad.mcap", tmp / "out.mcap"
    src.write_bytes(bad)
    r = recover(src, out)
    got = _messages(out)
    assert not got - original, "a salvaged message differs from the original"
    assert sum(got.values()) == r["messages"]
    return r["messages"]


def _torn_at(run: tuple[Path, Counter[Any]], tmp_path: Path, cuts: int) -> list[int]:
    path, original = run
    blob = path.read_bytes()
    _, data = _chunk(blob)
    end = data + int.from_bytes(blob[data - 8:data], "little")
    saved = [_salvaged(blob[:cut], tmp_path, original)
             for cut in range(data + 1000, end, (end - data) // cuts)]
    assert saved == sorted(saved), "a longer prefix never gives back less"
    assert saved[0] == 0 and saved[-1] > 0.5 * sum(original.values())
    return saved


def test_a_torn_chunk_gives_back_its_whole_blocks_at_every_cut(run: tuple[Path, Counter[Any]],
                                                                tmp_path: Path) -> None:
    saved = _torn_at(run, tmp_path, 30)
    assert len(set(saved)) == 3  # the chunk's three zstd blocks: none, one, two of them


@pytest.mark.slow
def test_a_torn_chunk_at_200_offsets_never_gives_back_a_wrong_byte(
        run: tuple[Path, Counter[Any]], tmp_path: Path) -> None:
    _torn_at(run, tmp_path, 200)


def test_a_bit_flip_in_a_raw_literal_is_located_by_the_crc_and_repaired(
        run: tuple[Path, Counter[Any]], tmp_path: Path) -> None:
    path, original = run
    blob = path.read_bytes()
    rng = random.Random(3)
    _, data = _chunk(blob)
    whole = 0
    for _ in range(6):
        b = bytearray(blob)
        b[rng.randrange(data + 100, data + 150_000)] ^= 1 << rng.randrange(8)
        whole += _salvaged(bytes(b), tmp_path, original) == sum(original.values())
    assert whole >= 3  # most flips land in raw literals: one wrong byte, repaired


@pytest.mark.parametrize("kind", ["zeroed page", "duplicated page"])
def test_a_damaged_page_in_the_middle_keeps_the_blocks_before_it(
        run: tuple[Path, Counter[Any]], tmp_path: Path, kind: str) -> None:
    path, original = run
    blob = bytearray(path.read_bytes())
    _, data = _chunk(bytes(blob))
    p = (data + 90_000) // 4096 * 4096
    if kind == "zeroed page":
        blob[p:p + 4096] = bytes(4096)
    else:
        blob[p + 4096:p + 8192] = blob[p:p + 4096]
    saved = _salvaged(bytes(blob), tmp_path, original)
    assert 0 < saved < sum(original.values())


def test_forty_flipped_bytes_keep_what_is_before_them_or_nothing_never_a_wrong_byte(
        run: tuple[Path, Counter[Any]], tmp_path: Path) -> None:
    """A burst the decoder or a record's checks catch keeps the blocks before it; one that
    decodes silently inside the doubles of a sample (no check can see it) keeps nothing of
    the chunk, as its CRC says it is damaged and nothing says where."""
    path, original = run
    blob = path.read_bytes()
    _, data = _chunk(blob)
    saved = []
    for at in range(data + 60_000, data + 150_000, 15_000):
        b = bytearray(blob)
        for i in range(at, at + 40):
            b[i] ^= 0xFF
        saved.append(_salvaged(bytes(b), tmp_path, original))
    assert all(n < sum(original.values()) for n in saved)
    assert any(n > 0 for n in saved), saved


@pytest.mark.parametrize(("field", "at"), [("record length", 1), ("uncompressed size", 25)])
def test_an_altered_length_field_loses_nothing(run: tuple[Path, Counter[Any]], tmp_path: Path,
                                               field: str, at: int) -> None:
    path, original = run
    blob = bytearray(path.read_bytes())
    start, _ = _chunk(bytes(blob))
    (v,) = struct.unpack_from("<Q", blob, start + at)
    struct.pack_into("<Q", blob, start + at, v + 1234)
    assert _salvaged(bytes(blob), tmp_path, original) == sum(original.values()), field


# -- the reader and analyze ----------------------------------------------------------------
@pytest.mark.parametrize("delta", [-1234, 1234])
@pytest.mark.parametrize("field", ["record length", "uncompressed size", "data length"])
def test_the_reader_reads_a_chunk_whose_length_field_was_altered_whole(
        run: tuple[Path, Counter[Any]], tmp_path: Path, field: str, delta: int) -> None:
    path, _ = run
    blob = bytearray(path.read_bytes())
    start, data = _chunk(bytes(blob))
    at = {"record length": start + 1, "uncompressed size": start + 9 + 16,
          "data length": data - 8}[field]
    (v,) = struct.unpack_from("<Q", blob, at)
    struct.pack_into("<Q", blob, at, v + delta)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(blob))
    with Recording(path) as rec:
        want = {t: rec.read(t) for t in (HALL, EST)}
    with Recording(bad) as rec:
        for t, cols in want.items():
            got = rec.read(t)
            assert all(got[k].tolist() == v.tolist() for k, v in cols.items()), (field, t)
        assert rec.damage() == [] and rec.json(EVENTS)


def _flip_middle(path: Path, out: Path) -> Path:
    blob = bytearray(path.read_bytes())
    _, data = _chunk(bytes(blob))
    for i in range(data + 90_000, data + 90_040):
        blob[i] ^= 0xFF
    out.write_bytes(bytes(blob))
    return out


def test_the_reader_reads_around_a_damaged_chunk_and_says_what_was_lost(
        run: tuple[Path, Counter[Any]], tmp_path: Path) -> None:
    path, _ = run
    bad = _flip_middle(path, tmp_path / "bad.mcap")
    with Recording(path) as rec:
        want = rec.read(HALL)
    with Recording(bad) as rec:
        got = rec.read(HALL)
        est = rec.stamps(EST)
        damage = rec.damage()
        counts = rec.counts()
    n = len(got["seq"])
    assert 0 < n < N and got["seq"].tolist() == list(range(n))
    for k, v in got.items():
        assert v.tolist() == want[k][:n].tolist(), k
    assert len(damage) == 1 and damage[0]["lost"] == 2 * N + 1 - damage[0]["kept"]
    hall = damage[0]["topics"][HALL]
    assert hall["kept"] == n == counts[HALL] and hall["lost"] == N - n
    assert hall["from_ns"] == STEP_NS * (n + 1) + 10  # the first lost sample's log time
    assert damage[0]["topics"][EST]["kept"] == len(est["seq"])


def test_analyze_warns_in_one_line_and_a_file_with_nothing_left_is_an_error(
        run: tuple[Path, Counter[Any]], tmp_path: Path) -> None:
    path, _ = run
    bad = _flip_middle(path, tmp_path / "bad.mcap")
    res = CliRunner().invoke(app, ["analyze", str(bad), "--json"])
    assert res.exit_code == 0, res.stderr
    warn = [ln for ln in res.stderr.splitlines() if "damaged chunk" in ln]
    assert len(warn) == 1 and warn[0].startswith("positioner: warning: ")
    assert "read around" in warn[0] and "sensors/hall 0." in warn[0]
    assert res.stdout.count('"damage"') == 1
    blob = bytearray(path.read_bytes())
    _, data = _chunk(bytes(blob))
    blob[data + 20:data + 4116] = bytes(4096)  # the first block's: nothing before it
    dead = tmp_path / "dead.mcap"
    dead.write_bytes(bytes(blob))
    res = CliRunner().invoke(app, ["analyze", str(dead)])
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.exit_code == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith("positioner: error: ") and "nothing salvageable" in lines[0]


def test_recover_says_what_it_salvaged(run: tuple[Path, Counter[Any]], tmp_path: Path) -> None:
    path, _ = run
    bad = _flip_middle(path, tmp_path / "bad.mcap")
    res = CliRunner().invoke(app, ["recover", str(bad), str(tmp_path / "out.mcap")])
    assert res.exit_code == 0, res.stderr
    line = res.stdout.strip()
    assert "1 damaged chunk (" in line and "salvaged in part" in line and "\n" not in line


def test_an_lz4_chunk_of_the_stock_writer_is_salvaged_the_same_way(tmp_path: Path) -> None:
    """lz4 (the stock mcap writer's other compression) decodes block by block too: a torn
    chunk gives back its whole blocks, flipped bits are repaired or cut, never passed."""
    from mcap.writer import CompressionType, Writer

    path = tmp_path / "lz4.mcap"
    rng = random.Random(1)
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.LZ4, chunk_size=1 << 22)
        w.start()
        cid = w.register_channel(HALL, "protobuf",
                                 w.register_schema("positioner.HallSample", "protobuf", b""))
        for i in range(3000):
            t = 1_000_000 * (i + 1)
            w.add_message(cid, t, codec("HallSample").pack(
                t, i, [rng.gauss(0, 1) for _ in range(6)]), t, sequence=i)
        w.finish()
    original = _messages(path)
    blob = path.read_bytes()
    torn = [_salvaged(blob[:int(len(blob) * f)], tmp_path, original) for f in (0.2, 0.4, 0.6)]
    assert 0 < torn[0] < torn[1] < torn[2] < 3000
    flips = []
    for _ in range(4):
        b = bytearray(blob)
        b[rng.randrange(200, len(b) * 3 // 4)] ^= 1 << rng.randrange(8)
        flips.append(_salvaged(bytes(b), tmp_path, original))
    assert 3000 in flips, flips
