"""Read speed of ``Recording.read`` against the stock ``mcap`` reader (DESIGN.md section 7).

Writes a recording of N HallSample messages (1 kHz stamps, the logger's chunking) and times:
our ``Recording(path).read(topic)`` (all columns as numpy arrays), and
``make_reader(f, decoder_factories=[mcap_protobuf DecoderFactory()]).iter_decoded_messages()``
(protobuf objects; we only touch ``seq``, the minimum any user does). Also times
``Codec.pack`` and ``RunWriter.write``, the per-sample costs on the publishing and logging paths.

    python benchmarks/bench_read.py [N]
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from positioner.datasets import channels
from positioner.datasets.codec import codec
from positioner.datasets.mcap_io import RunWriter
from positioner.datasets.reader import Recording

TOPIC = channels.key("sim0", channels.HALL)


def _best(fn: Callable[[], None], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(n: int = 200_000) -> None:
    c = codec("HallSample")
    volts = np.random.default_rng(0).normal(size=(n, 6)).tolist()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        t0 = time.perf_counter()
        payloads = [c.pack(1_000_000 * i, i, volts[i]) for i in range(n)]
        t_pack = time.perf_counter() - t0
        t0 = time.perf_counter()
        with RunWriter(path, fsync=False) as w:  # includes chunk compression and close
            ch = w.channel(TOPIC, "HallSample")
            for i, data in enumerate(payloads):
                w.write(ch, data, 1_000_000 * i, sequence=i)
        t_write = time.perf_counter() - t0
        size = path.stat().st_size

        def ours() -> None:
            with Recording(path) as rec:
                d = rec.read(TOPIC)
            assert len(d["seq"]) == n and d["volts"].shape == (n, 6)

        def stock() -> None:
            with open(path, "rb") as f:
                reader = make_reader(f, decoder_factories=[DecoderFactory()])
                k = 0
                for _s, _c, _m, proto in reader.iter_decoded_messages(topics=[TOPIC]):
                    k += proto.seq >= 0
            assert k == n

        t_ours = _best(ours, 5)
        t_stock = _best(stock, 1)
    print(f"{n} HallSample messages, file {size / 1e6:.1f} MB")
    print(f"Codec.pack:                     {t_pack / n * 1e6:8.2f} us/message")
    print(f"RunWriter.write (+ chunking):   {t_write / n * 1e6:8.2f} us/message")
    print(f"Recording.read:                 {n / t_ours:12,.0f} messages/s  ({t_ours * 1e3:.1f} ms)")
    print(f"mcap iter_decoded_messages:     {n / t_stock:12,.0f} messages/s  ({t_stock * 1e3:.0f} ms)")
    print(f"ratio:                          {t_stock / t_ours:8.1f}x")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 200_000)
