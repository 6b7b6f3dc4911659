"""The columns of a study's results table (a row per run: ``task`` fills it, ``results``
writes it), apart from the task so that the client never loads what a run needs."""

from __future__ import annotations

__all__ = ["METRICS", "STATUS", "TIMINGS", "Row"]

Row = dict[str, object]
# the metric columns of a row, in order (inputs first: ``RunInputs.inputs``); NaN where a run
# did not measure one. "_truth": against the simulator's truth (simulation only)
METRICS: dict[str, str] = {
    "fit_residual_uv": "rich model's residual, rms over the six Hall channels (uV)",
    "fit_noise_uv": "the fit's estimate of the Hall noise (uV)",
    "step_axis": "the axis whose steps were measured",
    "steps": "steps in the ensemble",
    "rise_ms": "rise time 10-90 %, estimate (ms)",
    "overshoot_pct": "overshoot, estimate (%)",
    "settling_ms": "settling time, estimate (ms)",
    "steady_state_error": "steady-state error, estimate (um; urad for angles)",
    "noise_x_um": "hold: x noise of the estimate, rms (um)",
    "noise_y_um": "hold: y noise of the estimate, rms (um)",
    "noise_psi_urad": "hold: psi noise of the estimate, rms (urad)",
    "faults": "the controller's faults in the experiment",
    "cyclic_x_um_truth": "cyclic decoding error in x over the scan after the fit, against "
                         "truth (simulation only) (um rms)",
    "cyclic_y_um_truth": "the same in y (um rms)",
    "cyclic_psi_urad_truth": "the same in psi (urad rms)",
    "overshoot_pct_truth": "overshoot of the platen, truth (simulation only) (%)",
    "settling_ms_truth": "settling time of the platen, truth (simulation only) (ms)",
}
STATUS = ("ok", "error")  # whether the run completed; what stopped it ("" when it did)
# where and how long: not results (they differ run to run). wall_s: the run's own time, its
# rig's calibration apart; calibration_s: that calibration's, made once for the runs that
# share it (and counted in each of their rows)
TIMINGS = ("wall_s", "calibration_s", "worker")
