"""Write tests/data/golden-small.mcap and its expected content golden-small.json.

Run from the repository root: ``python tests/data/make_golden.py``. Regenerate only on purpose
(a format change); the test reads the committed files, so a reader change that misreads old
files fails. Values are chosen to be exact in binary (no rounding in the JSON).
"""

from __future__ import annotations

import json
from pathlib import Path

from positioner.datasets import channels
from positioner.datasets.codec import codec, encode_json
from positioner.datasets.mcap_io import RunWriter
from positioner.datasets.reader import Recording

HERE = Path(__file__).parent
MCAP, EXPECTED = HERE / "golden-small.mcap", HERE / "golden-small.json"


def main() -> None:
    rig = "golden"
    hall, est, loop = (channels.key(rig, c) for c in (channels.HALL, channels.ESTIMATE,
                                                       channels.LOOP))
    events, calib = channels.key(rig, channels.EVENTS), channels.key(rig, channels.CALIBRATION)
    with RunWriter(MCAP, fsync=False) as w:
        ids = {t: w.channel(t, m) for t, m in ((hall, "HallSample"), (est, "EstimatePose"),
                                               (loop, "LoopStatus"), (events, "json:event"),
                                               (calib, "json:calibration"))}
        w.metadata("run", {"rig": rig, "experiment": "golden", "seed": "0"})
        w.write(ids[calib], encode_json({"version": 1, "rig": rig, "gain": 0.5}), 0)
        w.write(ids[events], encode_json({"stamp_ns": 0, "node": "launcher",
                                          "type": "experiment_start", "detail": {}}), 0)
        for i in range(6):
            t = 1_000_000 * i
            w.write(ids[hall], codec("HallSample").pack(t, i, [0.25 * k - i for k in range(6)]),
                    t + 500, sequence=i)
            w.write(ids[est], codec("EstimatePose").pack(
                t, i, 0.5 * i, -0.25, 0.125, 0.0, 2.0**-10, -(2.0**-12), i, -1, i // 2, 0,
                0.0625), t + 700, sequence=i)
            if i == 2:
                w.flush()  # two chunks
        w.write(ids[loop], codec("LoopStatus").pack(6_000_000, 0, 6, 1, 20_000, 80_000, 95_000),
                6_000_000, sequence=0)
        w.write(ids[events], encode_json({"stamp_ns": 6_000_000, "node": "launcher",
                                          "type": "experiment_end", "detail": {"ok": True}}),
                6_000_000)
    with Recording(MCAP) as rec:
        expected = {
            "topics": rec.topics(), "counts": rec.counts(), "metadata": rec.metadata(),
            "samples": {t: {k: v.tolist() for k, v in rec.read(t).items()}
                        for t in (hall, est, loop)},
            "json": {t: rec.json(t) for t in (events, calib)},
        }
    EXPECTED.write_text(json.dumps(expected, indent=1, sort_keys=True) + "\n")
    print(f"wrote {MCAP} ({MCAP.stat().st_size} bytes) and {EXPECTED}")


if __name__ == "__main__":
    main()
