"""One run of a study, whole: draw the rig, calibrate it without a reference, run the
experiment on the fit, analyse both recordings, and return the run's row.

These are the tasks a Dask worker runs (``study.driver``); they import no Dask. The rig's
calibration is a task of its own (``calibrate_rig``), which the runs on that rig share (they
differ in what does not touch the scan: a loop gain, the decoder, the experiment); a run
given none makes its own. The rig is the
simulator built for the run's stage seed with its tolerances and sensor noise scaled
(``StudyParams``); the calibration is the one ``positioner calibrate --in-process`` makes
(the calibrator's live fit of the scan, on the datasheet record), and the experiment runs on
it as ``positioner run --in-process --calibration FIT`` does, with the study's loop gains.

Every figure of the row comes from the recordings through the project's analysis, from what
the system measured (the estimate, the fit's own residuals), except the columns ending in
``_truth``: those score the run against the simulator's truth, which only a simulation has
(truth (simulation only)). Recordings go to a temporary directory that is removed with the
run, and stay out of the run catalog (entering them cost 5 % of a task): the row is the
result.
"""

from __future__ import annotations

import math
import os
import socket
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from dataclasses import field as dc_field
from functools import partial
from pathlib import Path

import numpy as np

# scipy's BLAS loaded now: threadpool_limits limits only the libraries loaded when it is
# entered, and a fit that loaded it (the first in a process) ran on one thread per core
import scipy.linalg  # noqa: F401
from threadpoolctl import threadpool_limits

from positioner.analysis.cyclic import decoding_errors
from positioner.analysis.measure import MeasuredExperiment, measure
from positioner.analysis.responses import StepSet
from positioner.analysis.units import unit
from positioner.calibration.record import CalibrationRecord, datasheet_record, parse_record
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
from .spec import CalibrationInputs, RunInputs, StudyParams


def built(inputs: RunInputs | CalibrationInputs, design: RigParams = NOMINAL) -> RigParams:
    """The simulated rig of a run: its stage seed's build, tolerances and sensor noise scaled
    (the simulator's truth: only the simulator is given it)."""
    cal = inputs.calibration() if isinstance(inputs, RunInputs) else inputs
    rig = built_rig(cal.stage_seed, design, cal.tolerances())
    k = cal.noise_scale
    return rig.with_(hall=replace(rig.hall, resolution_t=rig.hall.resolution_t * k,
                                  electronics_noise_v=rig.hall.electronics_noise_v * k),
                     laser=replace(rig.laser, noise_m=rig.laser.noise_m * k))


def controller_config(p: StudyParams) -> ControllerConfig:
    """The paper's loops with the x and y gains times ``gain_scale`` and the tilt loops'
    times ``tilt_gain``."""
    designs = tuple(replace(d, gain=d.gain * p.gain_scale) if i in (0, 1) else d
                    for i, d in enumerate(PAPER_DESIGNS))
    return ControllerConfig(decoder=p.decoder, designs=designs, tilt_gain=p.tilt_gain)


@dataclass(frozen=True)
class Calibrated:
    """A rig's calibration, as the runs that share it take it (small: it travels between
    Dask workers): the fitted record as its TOML text, the fit's figures, and per decoder the
    cyclic error over the scan after the fit (truth (simulation only)). ``error`` says why
    there is no record ("" when there is one)."""

    key: str
    record_toml: str = ""
    error: str = ""
    figures: Row = dc_field(default_factory=dict)
    cyclic: dict[str, Row] = dc_field(default_factory=dict)
    wall_s: float = math.nan

    def record(self) -> CalibrationRecord:
        return parse_record(self.record_toml, f"the calibration of {self.key}")


def calibrate_rig(cal: CalibrationInputs, decoders: Sequence[str]) -> Calibrated:
    """The rig of ``cal`` drawn and calibrated without a reference, as ``positioner calibrate
    --in-process`` does (the calibrator's live fit of the scan, on the datasheet record); the
    cyclic error after the fit scored for each of ``decoders``."""
    t0 = time.perf_counter()
    try:
        warm.ensure()  # a no-op once this machine's cache holds this version's kernels
        with _one_blas_thread(), tempfile.TemporaryDirectory(prefix="positioner-study-") as tmp:
            out = _calibrate(cal, decoders, Path(tmp))
    except Exception as e:  # noqa: BLE001 - a fit that fails is rows that say why
        out = Calibrated(cal.key, error=_error_text(e))
    return replace(out, wall_s=time.perf_counter() - t0)


def _one_blas_thread() -> threadpool_limits:
    # one BLAS thread: the fit's least squares gives other last bits on another count of BLAS
    # threads (the default is one per core), and the closed loop carries them into every
    # figure; a Dask nanny sets one, a plain process or a --no-nanny worker does not
    return threadpool_limits(limits=1, user_api="blas")


def _calibrate(cal: CalibrationInputs, decoders: Sequence[str], tmp: Path) -> Calibrated:
    sheet = datasheet_record("sim0", NOMINAL)
    scan = run_in_process(cal.run_spec(tmp / "scan.mcap"), calibration=sheet,
                          record_out=tmp / "fit.toml", catalog=False,
                          rig_factory=partial(SimRig, built=built(cal)))
    if not scan.fitted:
        return Calibrated(cal.key, error="RuntimeError: the calibration fit failed: "
                                         f"{_fit_failure(scan.path)}")
    text = Path(scan.fitted[-1]).read_text()
    record = parse_record(text, str(scan.fitted[-1]))
    cyclic: dict[str, Row] = {}
    for decoder in dict.fromkeys(decoders):
        for err in decoding_errors(scan.path, {"fit": record.params(decoder)},
                                   decoders=(decoder,)):
            cyclic[decoder] = {"cyclic_x_um_truth": err.x_um, "cyclic_y_um_truth": err.y_um,
                               "cyclic_psi_urad_truth": err.psi_urad}
    return Calibrated(cal.key, text, figures=_fit_figures(record), cyclic=cyclic)


def empty_row(inputs: RunInputs) -> Row:
    row: Row = {"run_id": inputs.run_id, **inputs.inputs()}
    row.update({k: (math.nan if k != "step_axis" else "") for k in METRICS})
    row["steps"] = 0
    row["faults"] = 0
    row.update({"ok": False, "error": "", "wall_s": math.nan, "calibration_s": math.nan,
                "worker": f"{socket.gethostname()}:{os.getpid()}"})
    return row


def run_study_task(inputs: RunInputs, calibrated: Calibrated | None = None) -> Row:
    """The run of ``inputs``, whole: its row (``ok`` False and ``error`` saying why when it
    could not be completed: a fit that failed, a run refused). ``calibrated``: its rig's
    calibration, made for it here when not given (``calibrate_rig``)."""
    if calibrated is None:
        calibrated = calibrate_rig(inputs.calibration(), (inputs.params.decoder,))
    t0 = time.perf_counter()
    row = empty_row(inputs)
    row["calibration_s"] = calibrated.wall_s
    try:
        if calibrated.key != inputs.calibration().key:
            raise ValueError(f"the calibration {calibrated.key} is not this run's rig's "
                             f"({inputs.calibration().key})")
        if calibrated.error:
            row["error"] = calibrated.error
        else:
            row.update(calibrated.figures)
            row.update(calibrated.cyclic.get(inputs.params.decoder, {}))
            warm.ensure()
            with _one_blas_thread(), \
                    tempfile.TemporaryDirectory(prefix="positioner-study-") as tmp:
                _run(inputs, calibrated.record(), Path(tmp), row)
            row["ok"] = True
    except Exception as e:  # noqa: BLE001 - a run that fails is a row that says why
        row["error"] = _error_text(e)
    row["wall_s"] = time.perf_counter() - t0
    return row


def _error_text(e: Exception) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return f"{type(e).__name__}: {text}"[:500]


def _run(inputs: RunInputs, record: CalibrationRecord, tmp: Path, row: Row) -> None:
    res = run_in_process(inputs.run_spec(inputs.experiment, tmp / "experiment.mcap"),
                         calibration=record, controller=controller_config(inputs.params),
                         rig_factory=partial(SimRig, built=built(inputs)), catalog=False)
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


def _fit_figures(record: CalibrationRecord) -> Row:
    row: Row = {}
    rich = record.fit.get("rich", {})
    residual = np.asarray(rich.get("residual_rms_v", []), dtype=float)
    if residual.size:
        row["fit_residual_uv"] = float(np.sqrt(np.mean(residual ** 2))) * 1e6
    if "noise_v" in rich:
        row["fit_noise_uv"] = float(rich["noise_v"]) * 1e6
    return row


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
