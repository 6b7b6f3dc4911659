"""What ``recover`` salvages from a damaged recording, per kind of damage: a seeded corpus of
damage (truncation at 200 offsets, bit flips, zeroed 4 KiB pages, a page duplicated over the
next, each length field of a chunk altered) applied to one recording; each damaged copy is
recovered and every message it saved is compared byte for byte with the undamaged original.

Prints a table: kind, cases, messages salvaged %, lost %, mismatches (salvaged messages that
differ from the original: must be 0). ``--recording`` takes another file (default: the
issue's recording, a 1 s in-process step-x run with seed 5, written here once).

    python benchmarks/bench_salvage.py [--recording FILE] [--seed 1]
"""

from __future__ import annotations

import argparse
import random
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

from mcap.reader import make_reader

from positioner.datasets.recover import recover

PAGE = 4096
Message = tuple[str, int, int, bytes]  # topic, sequence, log time, payload


def messages(path: Path) -> list[Message]:
    """Every message of a finalised recording, through the stock mcap reader."""
    with open(path, "rb") as f:
        return [(ch.topic, m.sequence, m.log_time, m.data)
                for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]


def chunk_offsets(blob: bytes) -> list[tuple[int, int]]:
    """(record offset, record end) of each chunk, by walking the top-level records."""
    out, pos = [], 8
    while pos + 9 <= len(blob):
        op, length = struct.unpack_from("<BQ", blob, pos)
        if op == 0x06:
            out.append((pos, pos + 9 + length))
        if op == 0x0F:
            break
        pos += 9 + length
    return out


def cases(blob: bytes, seed: int, truncations: int = 200, flips: int = 60,
          pages: int = 20) -> Iterator[tuple[str, bytes]]:
    """(kind, damaged copy) of the seeded corpus."""
    rng = random.Random(seed)
    chunks = chunk_offsets(blob)
    first = chunks[0][0]
    for cut in sorted(rng.sample(range(first, len(blob)), truncations)):
        yield "truncation", blob[:cut]
    for _ in range(flips):
        b = bytearray(blob)
        b[rng.randrange(first, len(b))] ^= 1 << rng.randrange(8)
        yield "bit flip", bytes(b)
    for _ in range(pages):
        b = bytearray(blob)
        p = rng.randrange(first // PAGE + 1, len(b) // PAGE) * PAGE
        b[p:p + PAGE] = bytes(len(b[p:p + PAGE]))
        yield "zeroed page", bytes(b)
    for _ in range(pages):
        b = bytearray(blob)
        p = rng.randrange(first // PAGE + 1, len(b) // PAGE - 1) * PAGE
        b[p + PAGE:p + 2 * PAGE] = b[p:p + PAGE]
        yield "duplicated page", bytes(b)
    for start, _end in chunks:
        clen = struct.unpack_from("<I", blob, start + 9 + 28)[0]
        fields = {"record length": start + 1, "uncompressed size": start + 9 + 16,
                  "data length": start + 9 + 32 + clen}
        for name, at in fields.items():
            b = bytearray(blob)
            (v,) = struct.unpack_from("<Q", b, at)
            struct.pack_into("<Q", b, at, v + rng.choice([-1, 1]) * rng.randrange(1, 5000))
            yield f"length field ({name})", bytes(b)


def measure(recording: Path, seed: int, **sizes: int) -> dict[str, list[float]]:
    """kind -> [cases, salvaged, lost, mismatches, seconds]."""
    blob = recording.read_bytes()
    original = messages(recording)
    want = Counter(original)
    table: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        bad, out = Path(tmp) / "bad.mcap", Path(tmp) / "out.mcap"
        for kind, damaged in cases(blob, seed, **sizes):
            bad.write_bytes(damaged)
            row = table.setdefault(kind, [0, 0, 0, 0, 0.0])
            row[0] += 1
            t0 = time.perf_counter()
            try:
                recover(bad, out)
            except ValueError:  # not an MCAP file any more: nothing saved
                row[2] += len(original)
                continue
            row[4] += time.perf_counter() - t0
            got = messages(out)
            row[1] += len(got)
            row[2] += len(original) - len(got)
            # saved messages that are not the original's, byte for byte (as a multiset: events
            # may share a topic, sequence and log time)
            row[3] += sum((Counter(got) - want).values())
    return table


def default_recording(tmp: Path) -> Path:
    """The issue's recording: ``positioner run step-x --in-process --seed 5``, 1 s of it."""
    path = tmp / "step-x.mcap"
    subprocess.run([sys.executable, "-m", "positioner.cli.main", "run", "step-x",
                    "--in-process", "--seed", "5", "--duration", "1", "--out", str(path)],
                   check=True, capture_output=True)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", type=Path)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rec = args.recording or default_recording(Path(tmp))
        n = len(messages(rec))
        table = measure(rec, args.seed)
    print(f"recording: {rec.name if args.recording else 'step-x 1 s, seed 5'}, {n} messages")
    print(f"{'kind':32} {'cases':>5} {'salvaged %':>10} {'lost %':>7} {'mismatches':>10} "
          f"{'s/case':>7}")
    for kind, (cases_n, saved, lost, bad, secs) in table.items():
        total = cases_n * n
        print(f"{kind:32} {cases_n:5.0f} {100 * saved / total:10.1f} {100 * lost / total:7.1f} "
              f"{bad:10.0f} {secs / cases_n:7.2f}")


if __name__ == "__main__":
    main()
