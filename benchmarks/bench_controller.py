"""Controller compute time per sample, for both decoders: the node's whole path (two sensor
payloads in, four payloads out), the compiled controller step alone, and the decoder alone;
the controller step again with numba's JIT disabled, for the ratio compiling buys.

The sensor payloads are recorded first from a closed-loop run (simulated stage and the same
controller, not timed), then replayed into a fresh controller:

- node: ``ControllerLogic.on_sensor`` on the Hall and laser payloads (unpack, pair by seq,
  the compiled step, pack currents, estimate, setpoint and wrench);
- step: ``PositionController.step_status`` on the readings as arrays (decode, observer, six
  loops, allocation: one compiled call);
- decoder: the decoder's own ``decode`` on the same readings.

    .venv/bin/python benchmarks/bench_controller.py [--samples 2000] [--repeat 5] [--no-compare]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import time

import numpy as np
from _interpreted import interpreted

from positioner.calibration.record import datasheet_record
from positioner.control.controller import COMMAND
from positioner.control.settings import ControllerConfig
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec
from positioner.nodes.controller_logic import ControllerLogic
from positioner.nodes.rig import RigSetup
from positioner.nodes.sim_rig import SimRig
from positioner.nodes.source_logic import SourceConfig, SourceLogic
from positioner.run.schedule import Schedule, Slot, load_run
from positioner.sensing.decoder import DECODERS
from positioner.stage.params import NOMINAL

HALL_KEY, LASER_KEY = "positioner/sim0/sensors/hall", "positioner/sim0/sensors/laser"
Pairs = list[tuple[bytes, bytes]]


def record(slot: Slot, decoder: str, samples: int, seed: int) -> Pairs:
    """Sensor payloads of a closed-loop run (untimed)."""
    src = SourceLogic(SimRig(RigSetup(seed=seed, start_pose=tuple(slot.experiment.start)),
                             NOMINAL), SourceConfig(truth=False))
    ctl = _logic(slot, decoder)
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


def _logic(slot: Slot, decoder: str) -> ControllerLogic:
    cal = datasheet_record("sim0", NOMINAL).params(decoder)
    return ControllerLogic.for_slot(NOMINAL, cal, slot, ControllerConfig(decoder=decoder))


def readings(pairs: Pairs) -> list[tuple[float, np.ndarray, np.ndarray]]:
    hc, lc = codec("HallSample"), codec("LaserSample")
    out = []
    for h, l in pairs:
        hv, lv = hc.values(h), lc.values(l)
        out.append((hv[0] * 1e-9, np.asarray(hv[2], float), np.asarray(lv[2], float)))
    return out


def time_node(slot: Slot, decoder: str, pairs: Pairs) -> float:
    ctl = _logic(slot, decoder)
    on = ctl.on_sensor
    t0 = time.perf_counter()
    for hall, laser in pairs:
        on(HALL_KEY, hall)
        on(LASER_KEY, laser)
    dt_s = time.perf_counter() - t0
    assert ctl.commands == len(pairs) and not ctl.faults, "the replay must command every sample"
    return dt_s / len(pairs)


def time_step(slot: Slot, decoder: str, rows: list[tuple[float, np.ndarray, np.ndarray]]) -> float:
    step = _logic(slot, decoder).controller.step_status  # a fresh PositionController
    t0 = time.perf_counter()
    bad = sum(step(t, h, l) != COMMAND for t, h, l in rows)
    dt_s = time.perf_counter() - t0
    assert not bad, "the replay must command every sample"
    return dt_s / len(rows)


def time_decoder(slot: Slot, decoder: str,
                 rows: list[tuple[float, np.ndarray, np.ndarray]]) -> float:
    dec = DECODERS[decoder](datasheet_record("sim0", NOMINAL).params(decoder),
                            np.asarray(slot.experiment.start))
    t0 = time.perf_counter()
    for _, h, l in rows:
        dec.decode(h, l)
    return (time.perf_counter() - t0) / len(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=5, help="best of this many replays")
    ap.add_argument("--experiment", default="step-x")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-compare", action="store_true", help="skip the interpreted run")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    _, exps = load_run(args.experiment)
    slot = Schedule(exps, round(NOMINAL.sample_period_s * 1e9)).slots[0]
    figures: dict[str, float] = {}
    if not args.json:
        print(f"bench_controller  {dt.datetime.now().isoformat(timespec='seconds')}  "
              f"cpus={os.cpu_count()}  {args.experiment}, {args.samples} samples, "
              f"best of {args.repeat}")
    for decoder in ("paper", "quadrature"):
        pairs = record(slot, decoder, args.samples, args.seed)
        rows = readings(pairs)
        node, step, dec = [], [], []
        for _ in range(args.repeat):  # interleaved, so that all see the same machine load
            node.append(time_node(slot, decoder, pairs))
            step.append(time_step(slot, decoder, rows))
            dec.append(time_decoder(slot, decoder, rows))
        figures[decoder] = min(step) * 1e6
        if args.json:
            continue
        print(f"{decoder:>10}: node {min(node) * 1e6:6.1f} us per sample; compiled step "
              f"{min(step) * 1e6:5.1f} us; decoder alone {min(dec) * 1e6:5.1f} us")
    if args.json:
        print("JSON " + json.dumps(figures))
        return
    if not args.no_compare:
        slow = interpreted(__file__, "--samples", "200", "--repeat", "1")
        for decoder, us in slow.items():
            print(f"{decoder:>10}: step interpreted (NUMBA_DISABLE_JIT=1) {us:7.1f} us: "
                  f"compiled is {us / figures[decoder]:.0f}x faster")


if __name__ == "__main__":
    main()
