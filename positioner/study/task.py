"""One run of a study, whole: draw the rig, calibrate it without a reference, run the
experiment on the fit, analyse both recordings, and return the run's row.

This is the task a Dask worker runs (``study.driver``); it imports no Dask. The rig is the
simulator built for the run's stage seed with its tolerances and sensor noise scaled
(``StudyParams``); the calibration is the one ``positioner calibrate --in-process`` makes
(the calibrator's live fit of the scan, on the datasheet record), and the experiment runs on
it as ``positioner run --in-process --calibration FIT`` does, with the study's loop gains.

Every figure of the row comes from the recordings through the project's analysis, from what
the system measured (the estimate, the fit's own residuals), except the columns ending in
``_truth``: those score the run against the simulator's truth, which only a simulation has
(truth (simulation only)). Recordings go to a temporary directory that is removed with the
run: the row is the result.
"""

from __future__ import annotations

import math
import os
import socket
import tempfile
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from positioner.analysis.cyclic import decoding_errors
from positioner.analysis.measure import MeasuredExperiment, measure
from positioner.analysis.responses import StepSet
from positioner.analysis.units import unit
from positioner.calibration.record import CalibrationRecord, datasheet_record, load_record
from positioner.control.designs import PAPER_DESIGNS
from positioner.control.settings import ControllerConfig
from positioner.datasets.events import Kind
from positioner.datasets.reader import Recording
from positioner.launch import warm
from positioner.launch.inprocess import run_in_process
from positioner.nodes.sim_rig import SimRig
from positioner.stage.build import built_rig
from positioner.stage.params import NOMINAL, RigParams

from .columns import METRICS, Row
from .spec import RunInputs, StudyParams


def built(inputs: RunInputs, design: RigParams = NOMINAL) -> RigParams:
    """The simulated rig of a run: its stage seed's build, tolerances and sensor noise scaled
    (the simulator's truth: only the simulator is given it)."""
    p = inputs.params
    rig = built_rig(inputs.stage_seed, design, p.tolerances())
    k = p.noise_scale
    return rig.with_(hall=replace(rig.hall, resolution_t=rig.hall.resolution_t * k,
                                  electronics_noise_v=rig.hall.electronics_noise_v * k),
                     laser=replace(rig.laser, noise_m=rig.laser.noise_m * k))


def controller_config(p: StudyParams) -> ControllerConfig:
    """The paper's loops with the x and y gains times ``gain_scale`` and the tilt loops'
    times ``tilt_gain``."""
    designs = tuple(replace(d, gain=d.gain * p.gain_scale) if i in (0, 1) else d
                    for i, d in enumerate(PAPER_DESIGNS))
    return ControllerConfig(decoder=p.decoder, designs=designs, tilt_gain=p.tilt_gain)


def empty_row(inputs: RunInputs) -> Row:
    row: Row = {"run_id": inputs.run_id, **inputs.inputs()}
    row.update({k: (math.nan if k != "step_axis" else "") for k in METRICS})
    row["steps"] = 0
    row["faults"] = 0
    row.update({"ok": False, "error": "", "wall_s": math.nan,
                "worker": f"{socket.gethostname()}:{os.getpid()}"})
    return row


def run_study_task(inputs: RunInputs) -> Row:
    """The run of ``inputs``, whole: its row (``ok`` False and ``error`` saying why when it
    could not be completed: a fit that failed, a run refused)."""
    t0 = time.perf_counter()
    row = empty_row(inputs)
    try:
        warm.ensure()  # a no-op once this machine's cache holds this version's kernels
        # one BLAS thread: the fit's least squares gives other last bits on another count of
        # BLAS threads (the default is one per core), and the closed loop carries them into
        # every figure; a Dask nanny sets one, a plain process or a --no-nanny worker does not
        with threadpool_limits(limits=1, user_api="blas"), \
                tempfile.TemporaryDirectory(prefix="positioner-study-") as tmp:
            _run(inputs, Path(tmp), row)
        row["ok"] = True
    except Exception as e:  # noqa: BLE001 - a run that fails is a row that says why
        text = " ".join(str(e).split()) or type(e).__name__
        row["error"] = f"{type(e).__name__}: {text}"[:500]
    row["wall_s"] = time.perf_counter() - t0
    return row


def _run(inputs: RunInputs, tmp: Path, row: Row) -> None:
    p = inputs.params
    rig = partial(SimRig, built=built(inputs))
    sheet = datasheet_record("sim0", NOMINAL)
    scan = run_in_process(inputs.run_spec(inputs.scan, tmp / "scan.mcap"), calibration=sheet,
                          record_out=tmp / "fit.toml", rig_factory=rig)
    if not scan.fitted:
        raise RuntimeError(f"the calibration fit failed: {_fit_failure(scan.path)}")
    record = load_record(scan.fitted[-1])
    _fit_figures(record, row)
    for err in decoding_errors(scan.path, {"fit": record.params(p.decoder)},
                               decoders=(p.decoder,)):
        row.update(cyclic_x_um_truth=err.x_um, cyclic_y_um_truth=err.y_um,
                   cyclic_psi_urad_truth=err.psi_urad)
    res = run_in_process(inputs.run_spec(inputs.experiment, tmp / "experiment.mcap"),
                         calibration=record, controller=controller_config(p), rig_factory=rig)
    with Recording(res.path) as rec:
        measured = measure(rec)
    if not measured.experiments:
        raise RuntimeError("the experiment's recording holds no estimate to measure")
    _experiment_figures(measured.experiments[0], row)


def _fit_failure(path: Path) -> str:
    with Recording(path) as rec:
        topic = next((t for t in rec.topics() if t.endswith("/events")), None)
        evs = rec.json(topic) if topic else []
    why = [e.get("detail", {}).get("reason", "") for e in evs
           if e.get("type") == Kind.CALIBRATION_FAILED]
    return why[-1] if why else "no record"


def _fit_figures(record: CalibrationRecord, row: Row) -> None:
    rich = record.fit.get("rich", {})
    residual = np.asarray(rich.get("residual_rms_v", []), dtype=float)
    if residual.size:
        row["fit_residual_uv"] = float(np.sqrt(np.mean(residual ** 2))) * 1e6
    if "noise_v" in rich:
        row["fit_noise_uv"] = float(rich["noise_v"]) * 1e6


def _main_steps(steps: list[StepSet], source: str) -> StepSet | None:
    """The ensemble with the most steps (the experiment's own; small ones are incidental)."""
    mine = [s for s in steps if s.source == source]
    return max(mine, key=lambda s: s.figures.n_steps) if mine else None


def _experiment_figures(exp: MeasuredExperiment, row: Row) -> None:
    row["faults"] = len(exp.faults)
    est = _main_steps(exp.steps, "estimate")
    if est is not None:
        f = est.figures
        scale, _ = unit(est.axis)
        row.update(step_axis=est.axis, steps=f.n_steps, rise_ms=f.rise_time_s * 1e3,
                   overshoot_pct=float(f.overshoot_pct), settling_ms=f.settling_time_s * 1e3,
                   steady_state_error=f.steady_state_error * scale)
        tru = next((s for s in exp.steps if s.source == "truth" and s.axis == est.axis
                    and s.figures.n_steps == f.n_steps), None)
        if tru is not None:
            row.update(overshoot_pct_truth=float(tru.figures.overshoot_pct),
                       settling_ms_truth=tru.figures.settling_time_s * 1e3)
    noise = exp.noise.get("estimate", {})
    for axis, key in (("x", "noise_x_um"), ("y", "noise_y_um"), ("psi", "noise_psi_urad")):
        if axis in noise:
            row[key] = noise[axis].rms * unit(axis)[0]
