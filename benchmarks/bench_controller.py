"""Controller compute time per sample: ControllerLogic from one Hall + laser payload pair to
its currents (and the estimate, setpoint and wrench payloads), for both decoders.

The sensor payloads are recorded first from a closed-loop run (simulated stage and the same
controller, not timed), then replayed into a fresh controller: every timed sample is the
controller's whole per-sample path (decode the two payloads, decode the pose, observer,
six loops, allocation, pack four payloads). The same replay is timed again with the decoder
replaced by one that hands back the poses it decoded (the decoders are tuned on their own):
the difference is the decoder's share.

    .venv/bin/python benchmarks/bench_controller.py [--samples 2000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import time

import numpy as np

from positioner.calibration.record import datasheet_record
from positioner.control.controller import ControllerConfig
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec
from positioner.pipelines.control_node import ControllerLogic
from positioner.pipelines.schedule import Schedule, load_run
from positioner.pipelines.source import SimSource, SourceConfig
from positioner.stage.params import NOMINAL

HALL_KEY, LASER_KEY = "positioner/sim0/sensors/hall", "positioner/sim0/sensors/laser"


def record(slot, decoder: str, samples: int, seed: int) -> list[tuple[bytes, bytes]]:
    """Sensor payloads of a closed-loop run (untimed)."""
    cal = datasheet_record("sim0", NOMINAL).params(decoder)
    src = SimSource(NOMINAL, SourceConfig(seed=seed, truth=False),
                    np.asarray(slot.experiment.start))
    ctl = ControllerLogic.for_slot(NOMINAL, cal, slot, ControllerConfig(decoder=decoder))
    pairs = []
    for _ in range(samples):
        out = src.sample()
        hall, laser = out[0][1], out[1][1]
        pairs.append((hall, laser))
        for c, p in ctl.on_sensor(HALL_KEY, hall) + ctl.on_sensor(LASER_KEY, laser):
            if c == ch.CURRENTS:
                src.command(p)
        src.advance()
    return pairs


class _Replayed:
    """A decoder that hands back the poses a real one decoded from the same readings."""

    def __init__(self, decoded: list) -> None:
        self._next = iter(decoded).__next__

    def decode(self, hall_v: object, laser_m: object) -> object:
        return self._next()


def _logic(slot, decoder: str) -> ControllerLogic:
    cal = datasheet_record("sim0", NOMINAL).params(decoder)
    return ControllerLogic.for_slot(NOMINAL, cal, slot, ControllerConfig(decoder=decoder))


def decoded_poses(slot, decoder: str, pairs: list[tuple[bytes, bytes]]) -> list:
    dec = _logic(slot, decoder).controller.decoder
    hc, lc = codec("HallSample"), codec("LaserSample")
    return [dec.decode(hc.decode(h)["volts"], lc.decode(l)["distances"]) for h, l in pairs]


def time_controller(slot, decoder: str, pairs: list[tuple[bytes, bytes]],
                    decoded: list | None = None) -> float:
    """Seconds per sample of ControllerLogic on the recorded payloads (fresh controller);
    with ``decoded``, the decoder is replaced by one handing back those poses (no decoding
    cost: the rest of the controller alone)."""
    ctl = _logic(slot, decoder)
    if decoded is not None:
        ctl.controller.decoder = _Replayed(decoded)  # type: ignore[assignment]
    on = ctl.on_sensor
    t0 = time.perf_counter()
    for hall, laser in pairs:
        on(HALL_KEY, hall)
        on(LASER_KEY, laser)
    dt_s = time.perf_counter() - t0
    assert ctl.commands == len(pairs) and not ctl.faults, "the replay must command every sample"
    return dt_s / len(pairs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=5, help="best of this many replays")
    ap.add_argument("--experiment", default="step-x")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    _, exps = load_run(args.experiment)
    slot = Schedule(exps, round(NOMINAL.sample_period_s * 1e9)).slots[0]
    print(f"bench_controller  {dt.datetime.now().isoformat(timespec='seconds')}  "
          f"cpus={os.cpu_count()}  {args.experiment}, {args.samples} samples, "
          f"best of {args.repeat}")
    for decoder in ("paper", "quadrature"):
        pairs = record(slot, decoder, args.samples, args.seed)
        decoded = decoded_poses(slot, decoder, pairs)
        total, rest = [], []
        for _ in range(args.repeat):  # interleaved, so that both see the same machine load
            total.append(time_controller(slot, decoder, pairs))
            rest.append(time_controller(slot, decoder, pairs, decoded))
        t, r = min(total), min(rest)
        print(f"{decoder:>10}: {t * 1e6:7.1f} us per sample; without the decoder "
              f"{r * 1e6:6.1f} us (decoder's share {(t - r) * 1e6:6.1f} us)")


if __name__ == "__main__":
    main()
