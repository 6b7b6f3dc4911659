"""How good is a reference-free calibration? For each simulated build (stage seed):
calibrate from the shipped scan with ``--truth off`` (the fit sees what a real rig records),
then run ``travel-x``, ``travel-y``, ``step-x`` and ``step-y`` with the datasheet record and
with the fitted one, on both decoders, and score each run against the simulator's truth.

Prints, per stage seed and decoder: the cyclic decoding error over the travel (estimate less
truth, 100 Hz low-pass, mean removed; DESIGN.md section 7: at most 10 um rms) before and after
the calibration and their ratio, and the platen's own step (truth) against the commanded
100 um x and 20 um y steps, with its rise time, overshoot and settling time (Section V, Fig. 4).

    .venv/bin/python benchmarks/calibration_accuracy.py [--seeds 0 1 2 3] [--jobs 2]

Every run is in-process (lockstep, seed 0 for the noise); a few minutes per stage seed.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

DECODERS = ("quadrature", "paper")
# one stage seed's figures: (record, decoder, experiment, figure) -> value; stage_seed, wall_s
Figures = dict[str | tuple[str, str, str, str], float]


def _one(stage_seed: int) -> Figures:
    from positioner.analysis.paper import paper_table
    from positioner.calibration.record import datasheet_record, load_record
    from positioner.launch.inprocess import run_in_process
    from positioner.run.config import RunSpec
    from positioner.stage.params import NOMINAL

    t0 = time.perf_counter()
    out: Figures = {"stage_seed": stage_seed}
    with tempfile.TemporaryDirectory(prefix="positioner-calacc-") as tmp:
        d = Path(tmp)
        rec_path = d / "fitted.toml"
        run_in_process(RunSpec("calibration-scan", stage_seed=stage_seed, truth=False,
                               out=d / "scan.mcap"), record_out=rec_path)
        records = {"datasheet": datasheet_record("sim0", NOMINAL),
                   "fitted": load_record(rec_path, "sim0")}
        for label, rec in records.items():
            for dec in DECODERS:
                for exp in ("travel-x", "travel-y", "step-x", "step-y"):
                    res = run_in_process(RunSpec(exp, decoder=dec, stage_seed=stage_seed,
                                                 out=d / f"{label}-{dec}-{exp}.mcap"),
                                         calibration=rec)
                    for r in paper_table(res.path).rows:
                        if r.source != "truth":
                            continue
                        if "cyclic" in r.quantity:
                            out[(label, dec, exp, "cyclic_um")] = _or_nan(r.measured)
                        elif "platen step / commanded" in r.quantity:
                            out[(label, dec, exp, "ratio")] = _or_nan(r.measured)
                        elif r.figure == "step":
                            key = ("rise_ms" if "rise" in r.quantity else "overshoot_pct"
                                   if "overshoot" in r.quantity else "settling_ms")
                            out[(label, dec, exp, key)] = _or_nan(r.measured)
    out["wall_s"] = time.perf_counter() - t0
    return out


def _or_nan(v: float | None) -> float:
    """A figure the report could not measure prints as nan, like one it does not have."""
    return float("nan") if v is None else v


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    with ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(_one, args.seeds))
    print("cyclic decoding error over the travel, um rms (estimate - truth, 100 Hz low-pass, "
          "mean removed); DESIGN.md 7 aims at <= 10 um after calibration")
    print(f"{'stage seed':>10} {'decoder':>10} | {'x datasheet':>11} {'x fitted':>9} "
          f"{'ratio':>6} | {'y datasheet':>11} {'y fitted':>9} {'ratio':>6}")
    for r in results:
        for dec in DECODERS:
            cells = []
            for exp in ("travel-x", "travel-y"):
                a = r.get(("datasheet", dec, exp, "cyclic_um"), float("nan"))
                b = r.get(("fitted", dec, exp, "cyclic_um"), float("nan"))
                cells.append(f"{a:11.1f} {b:9.2f} {a / b:6.0f}x")
            print(f"{r['stage_seed']:>10} {dec:>10} | {cells[0]} | {cells[1]}")
    print()
    print("the platen's own step (truth) with the fitted record: size / commanded, rise, "
          "overshoot, settling (Section V: < 25 ms, about 20 %, < 220 ms)")
    for r in results:
        for dec in DECODERS:
            parts = []
            for exp, what in (("step-x", "100 um x"), ("step-y", "20 um y")):
                k = ("fitted", dec, exp)
                parts.append(f"{what}: {r.get((*k, 'ratio'), float('nan')):.3f}, "
                             f"{r.get((*k, 'rise_ms'), float('nan')):.1f} ms, "
                             f"{r.get((*k, 'overshoot_pct'), float('nan')):.1f} %, "
                             f"{r.get((*k, 'settling_ms'), float('nan')):.0f} ms")
            print(f"  stage seed {r['stage_seed']}, {dec:>10}: " + "; ".join(parts))
        print(f"  (stage seed {r['stage_seed']}: {r['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
