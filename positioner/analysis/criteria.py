"""The paper's claims and how a measurement is judged against each (DESIGN.md section 7).

Each claim of Section V of Yu & Kim (2010) is quoted beside the constants that judge it, and
each row builder turns what ``measure`` found in one experiment into rows of the paper table.
Rig constants come from the parameters (``stage.params``: the platen mass of Section IV, the
1 kHz sampling, the command delay of DESIGN.md section 4), never typed in again here.
"""

from __future__ import annotations

import math

import numpy as np

from positioner.control.designs import XY
from positioner.control.loops import AxisPlant, margins
from positioner.stage.params import COMMAND_DELAY_S, MASS_KG, NOMINAL, SAMPLE_PERIOD_S

from .measure import MeasuredExperiment
from .metrics import CYCLIC_LOWPASS_HZ
from .report import Json, Row
from .responses import Motion, Staircase, StepSet
from .units import num, unit

# Section V: "A 100-um step response in the x-direction and a 20-um step response in the
# y-direction are presented in Fig. 4. The results demonstrate a rise time of less than 25 ms,
# a maximum overshoot of about 20%, and a settling time of less than 220 ms without any
# steady-state errors in the x- and y-axes."
RISE_MAX_S = 0.025
OVERSHOOT_RANGE_PCT = (15.0, 25.0)  # "about 20%"
SETTLING_MAX_S = 0.220
SSE_MAX_UM = 1.0  # "without any steady-state errors": |error| below 1 um

# Section V: "the position noise is 6 um rms in both the x- and y-axes."
NOISE_PAPER_UM = 6.0
NOISE_TOL_UM = 1.5
# DESIGN.md section 7: "position noise at most half the paper's through better decoding"
NOISE_BETTER_UM = NOISE_PAPER_UM / 2

# Section V: "The resolution is better than 10 um"; Fig. 5: "Staircase step responses of
# 0.1 deg and 0.01 deg rotations about the z-axis"
RESOLUTION_UM = 10.0
PSI_STEP_TOL = 0.20  # each measured step within 20 % of the commanded one
SIGNIFICANT_SE = 3.0  # and more than 3 standard errors of the plateau means

# Section V: "Fig. 6(a) presents the large-angle rotation motion of 18.6 deg."
ROTATION_DEG = 18.6
ROTATION_TOL = 0.01
# Section V: "The travel ranges of 220 mm in the x-direction and 200 mm in the y-direction
# were achieved in the x-y plane. The scanning velocity was 8 mm/s."
TRAVEL_MM = {"x": 220.0, "y": 200.0}
TRAVEL_TOL = 0.005
SCAN_MM_S = 8.0
SCAN_TOL = 0.02
RUNAWAY_TOL = 0.01  # a range beyond the commanded one + 1 % is a runaway, not a reproduction
# DESIGN.md section 7: "cyclic decoding error after a reference-free calibration at most
# 10 um rms over the whole travel"
CYCLIC_MAX_UM = 10.0

# Section V (Fig. 7): "a maximum velocity of 0.3 m/s was achieved between 0.2 s and 0.3 s with
# an acceleration of 3.6 m/s^2. Less than 5% overshoot due to the abrupt velocity change
# occurred at the ends of the steps."
SPEED_M_S = 0.3
SPEED_TOL = 0.02
ACCEL_M_S2 = 3.6
ACCEL_TOL = 0.10
END_OVERSHOOT_MAX_PCT = 5.0

# Section IV: "The crossover frequencies in the horizontal modes are 25.27 and 22.4 Hz with the
# phase margins of 73.1 deg and 66.3 deg, respectively."
PAPER_LOOP = {"x": (25.27, 73.1), "y": (22.4, 66.3)}
LOOP_TOL = 0.10
# DESIGN.md section 7: "The x phase margin of 73.1 deg cannot come from eq. 13 on eq. 10: eq. 13
# never leads by more than 66.2 deg ... Report it beside the paper's figure as the paper's
# inconsistency; it is not a target."
X_PHASE_MARGIN_NOTE = ("the paper's inconsistency (DESIGN.md section 7): eq. 13 never leads "
                       "by more than 66.2 deg, so no plant of eq. 10 gives 73.1 deg; not a "
                       "target")


def _common(s: StepSet) -> Json:
    f = s.figures
    return {"n_steps": f.n_steps, "step_size": s.ensemble.size,
            "window_s": float(s.ensemble.t[-1]), "settling_band_pct": f.band * 100,
            "plateau_sigma_pct": f.plateau_sigma * 100, "peak_time_s": f.peak_time_s,
            "settling_time_raw_s": f.settling_time_raw_s}


def step_rows(e: MeasuredExperiment) -> list[Row]:
    """Fig. 4: rise, overshoot, settling and steady-state error of every step ensemble."""
    rows: list[Row] = []
    lo, hi = OVERSHOOT_RANGE_PCT
    for s in e.steps:
        f = s.figures
        k, u = unit(s.axis)
        commanded = float(np.mean(np.abs(s.ensemble.sizes))) * k
        name = f"{s.axis} {commanded:.4g} {u} step, mean of {f.n_steps}"
        common = _common(s)
        rows += [
            Row("step", f"{name}: rise time 10-90 %", "< 25 ms", num(f.rise_time_s * 1e3),
                "ms", bool(f.rise_time_s < RISE_MAX_S) if math.isfinite(f.rise_time_s)
                else False, "< 25 ms", s.source, e.name, detail=common),
            Row("step", f"{name}: overshoot", "about 20 %", num(f.overshoot_pct), "%",
                bool(lo <= f.overshoot_pct <= hi) if math.isfinite(f.overshoot_pct)
                else False, f"{lo:g}-{hi:g} %", s.source, e.name, detail=common),
            Row("step", f"{name}: settling time (band +-{f.band * 100:.1f} %)", "< 220 ms",
                num(f.settling_time_s * 1e3), "ms",
                bool(f.settling_time_s < SETTLING_MAX_S)
                if math.isfinite(f.settling_time_s) else False, "< 220 ms", s.source,
                e.name, detail=common),
        ]
        if s.source == "truth":
            rows.append(Row("step", f"{name}: platen step / commanded step", "1",
                            num(s.scale), "", None, "informational (decoder scale error)",
                            s.source, e.name, detail=common))
        else:
            sse = f.steady_state_error * k
            rows.append(Row("step", f"{name}: steady-state error", "none", num(sse), u,
                            bool(abs(sse) < SSE_MAX_UM), f"|e| < {SSE_MAX_UM:g} {u}",
                            s.source, e.name, detail=common))
    return rows


def noise_rows(e: MeasuredExperiment, decoder: str) -> list[Row]:
    """Section V's 6 um rms, and DESIGN.md's half of it with better decoding."""
    rows: list[Row] = []
    for source, signal_name in (("estimate", "estimate"), ("truth", "platen")):
        per = e.noise.get(signal_name)
        if not per:
            continue
        for axis in ("x", "y"):
            rms = per[axis].rms * 1e6
            if source == "truth":
                ok, crit = None, "informational (platen motion)"
            elif decoder == "paper":
                ok, crit = bool(abs(rms - NOISE_PAPER_UM) <= NOISE_TOL_UM), \
                    f"{NOISE_PAPER_UM:g} +- {NOISE_TOL_UM:g} um"
            else:
                ok, crit = bool(rms <= NOISE_BETTER_UM), (f"<= {NOISE_BETTER_UM:g} um "
                                                          "(DESIGN 7: half the paper's)")
            rows.append(Row("noise", f"{axis} noise rms (detrended)", "6 um rms", num(rms),
                            "um", ok, crit, source, e.name,
                            detail={"samples": per[axis].samples, "skip_s": e.noise_skip_s}))
        rows.append(Row("noise", "psi noise rms (detrended)", "not given",
                        num(per["psi"].rms * 1e6), "urad", None, "informational", source,
                        e.name, detail={"samples": per["psi"].samples}))
    return rows


def _stair(e: MeasuredExperiment, axis: str) -> Staircase | None:
    return next((s for s in e.staircases if s.axis == axis), None)


def resolution_rows(e: MeasuredExperiment) -> list[Row]:
    """Section V: "The resolution is better than 10 um"."""
    rows: list[Row] = []
    for axis in ("x", "y"):
        st = _stair(e, axis)
        if st is None:
            continue
        m = st.metrics
        sizes = m["step_sizes"] * 1e6
        det = {"commanded_um": st.commanded * 1e6, "step_sizes_um": sizes,
               "stderr_um": st.stderr * 1e6, "levels_um": m["levels"] * 1e6,
               "dwell_s": st.dwell_s, "settle_s": st.settle_s}
        cmd = f"{np.mean(np.abs(st.commanded)) * 1e6:.3g} um"
        rows += [
            Row("resolution", f"{axis} {cmd} staircase: measured steps (min |step|)",
                f"better than {RESOLUTION_UM:g} um", num(np.min(np.abs(sizes))), "um", None,
                "informational", "estimate", e.name, text=", ".join(f"{s:+.1f}" for s in sizes),
                detail=det),
            Row("resolution", f"{axis} staircase: pooled plateau noise", "6 um rms",
                num(m["sigma"] * 1e6), "um", None, "informational", "estimate", e.name),
            Row("resolution", f"{axis} staircase: single readings distinguishable "
                "(|step| > 2*sqrt2*sigma)", f"{RESOLUTION_UM:g} um steps distinguishable",
                float(m["distinguishable"]), "", None,
                f"informational; threshold {m['threshold'] * 1e6:.1f} um", "estimate",
                e.name, text=str(m["distinguishable"]).lower()),
            Row("resolution", f"{axis} staircase: plateau means differ (|step| > 3 SE)",
                f"{RESOLUTION_UM:g} um steps distinguishable", float(m["significant"]), "",
                bool(m["significant"]), "every step significant", "estimate", e.name,
                text=str(m["significant"]).lower()),
        ]
    return rows


def psi_rows(e: MeasuredExperiment) -> list[Row]:
    """Fig. 5: the 0.1 deg and 0.01 deg staircases about z, each step as commanded."""
    st = _stair(e, "psi")
    if st is None:
        return []
    m = st.metrics
    sizes = np.degrees(m["step_sizes"])
    cmd = np.degrees(st.commanded)
    rows: list[Row] = []
    for g in sorted({round(abs(c), 6) for c in cmd}, reverse=True):
        sel = np.isclose(np.abs(cmd), g, rtol=1e-3)
        within = np.abs(sizes[sel] - cmd[sel]) <= PSI_STEP_TOL * np.abs(cmd[sel])
        signif = np.abs(m["step_sizes"][sel]) > SIGNIFICANT_SE * st.stderr[sel]
        rows.append(Row(
            "psi_staircase", f"psi {g:g} deg steps ({int(sel.sum())}): measured sizes",
            f"{g:g} deg staircase", num(np.mean(sizes[sel])), "deg",
            bool(within.all() and signif.all()), "each within 20 % of commanded and > 3 SE",
            "estimate", e.name, text=", ".join(f"{s:+.4f}" for s in sizes[sel]),
            detail={"commanded_deg": cmd[sel], "sizes_deg": sizes[sel],
                    "stderr_deg": np.degrees(st.stderr[sel]), "within_20pct": within,
                    "significant": signif, "sigma_urad": m["sigma"] * 1e6}))
    return rows


def _motion(e: MeasuredExperiment, axis: str) -> Motion | None:
    return next((m for m in e.motions if m.axis == axis), None)


def rotation_rows(e: MeasuredExperiment) -> list[Row]:
    """Fig. 6(a): 18.6 deg about z."""
    mo = _motion(e, "psi")
    if mo is None:
        return []
    rng = math.degrees(mo.travel.range)
    cmd = math.degrees(mo.commanded_range)
    need = ROTATION_DEG * (1 - ROTATION_TOL)
    return [Row("rotation", "psi range", f"{ROTATION_DEG:g} deg", num(rng), "deg",
                bool(need <= rng <= (1 + RUNAWAY_TOL) * cmd + 0.01),
                f">= {need:.2f} deg ({ROTATION_DEG:g} - 1 %), <= commanded + 1 %", "estimate",
                e.name, detail={"min_deg": math.degrees(mo.travel.minimum),
                                "max_deg": math.degrees(mo.travel.maximum),
                                "commanded_deg": cmd})]


def travel_rows(e: MeasuredExperiment, decoder: str) -> list[Row]:
    """Fig. 6(b): the travel ranges and the 8 mm/s scan; DESIGN.md's cyclic error bound."""
    moves = [m for m in e.motions if m.axis in TRAVEL_MM]
    if not moves:
        return []
    mo = max(moves, key=lambda m: m.commanded_range)
    axis = mo.axis
    paper_mm = TRAVEL_MM[axis]
    need = paper_mm * (1 - TRAVEL_TOL)
    rng, cmd = mo.travel.range * 1e3, mo.commanded_range * 1e3
    rows = [Row("travel", f"{axis} range", f"{paper_mm:g} mm", num(rng), "mm",
                bool(need <= rng <= (1 + RUNAWAY_TOL) * cmd + 0.01),
                f">= {need:.1f} mm ({paper_mm:g} - 0.5 %), <= commanded + 1 %", "estimate",
                e.name, detail={"min_mm": mo.travel.minimum * 1e3,
                                "max_mm": mo.travel.maximum * 1e3, "commanded_mm": cmd})]
    if math.isfinite(mo.scan_speed):
        speed = mo.scan_speed * 1e3
        rows.append(Row("travel", f"{axis} scan speed (constant-velocity part)",
                        f"{SCAN_MM_S:g} mm/s", num(speed), "mm/s",
                        bool(abs(speed - SCAN_MM_S) <= SCAN_TOL * SCAN_MM_S),
                        f"{SCAN_MM_S:g} mm/s +- {SCAN_TOL * 100:g} %", "estimate", e.name,
                        detail={"window_s": mo.scan_window_s,
                                "commanded_mm_s": mo.scan_commanded * 1e3}))
    if mo.cyclic_samples:
        rms = mo.cyclic_error_rms * 1e6
        judged = decoder != "paper"  # the paper's decoder ignores the field's harmonics
        rows.append(Row(
            "travel", f"{axis} cyclic decoding error over the travel (estimate - truth, "
            f"{CYCLIC_LOWPASS_HZ:g} Hz low-pass, mean removed)", "not given", num(rms), "um",
            bool(rms <= CYCLIC_MAX_UM) if judged else None,
            f"<= {CYCLIC_MAX_UM:g} um (DESIGN 7)" if judged else
            "informational (the paper's decoder ignores the harmonics)", "truth", e.name,
            detail={"samples": mo.cyclic_samples, "calibration": (e.calibration or {}).get(
                "name")}))
    return rows


def velocity_rows(e: MeasuredExperiment) -> list[Row]:
    """Fig. 7: 0.3 m/s at 3.6 m/s^2 in y, < 5 % overshoot at the move ends."""
    mo = _motion(e, "y")
    if mo is None or mo.velocity is None:
        return []
    vm = mo.velocity
    over = max(vm.overshoot_pct) if vm.overshoot_pct else math.nan
    rows = [
        Row("velocity", "y max speed", f"{SPEED_M_S:g} m/s", num(vm.max_speed), "m/s",
            bool(vm.max_speed >= SPEED_M_S * (1 - SPEED_TOL)),
            f">= {SPEED_M_S * (1 - SPEED_TOL):.3f} m/s ({SPEED_M_S:g} - 2 %)", "estimate",
            e.name),
        Row("velocity", "y peak acceleration (incl. the corners' transients)",
            f"{ACCEL_M_S2:g} m/s^2", num(vm.max_accel), "m/s^2", None,
            "informational: the ramp row below is the criterion", "estimate", e.name),
        Row("velocity", "y overshoot at the move ends (max)", f"< {END_OVERSHOOT_MAX_PCT:g} %",
            num(over), "%", bool(over < END_OVERSHOOT_MAX_PCT) if math.isfinite(over) else None,
            f"< {END_OVERSHOOT_MAX_PCT:g} %", "estimate", e.name,
            text=", ".join(f"{o:.2f}" for o in vm.overshoot_pct),
            detail={"per_move_pct": list(vm.overshoot_pct)}),
    ]
    if math.isfinite(mo.ramp_accel):
        rows.append(Row("velocity", "y acceleration on the ramps (median |a|)",
                        f"{ACCEL_M_S2:g} m/s^2", num(mo.ramp_accel), "m/s^2",
                        bool(abs(mo.ramp_accel - ACCEL_M_S2) <= ACCEL_TOL * ACCEL_M_S2),
                        f"{ACCEL_M_S2:g} +- {ACCEL_TOL * 100:g} % m/s^2", "estimate", e.name,
                        detail={"reference_median_m_s2": mo.ramp_accel_commanded}))
    a, b = mo.first_fast_s
    if math.isfinite(a):
        rows.append(Row("velocity", "first move at >= 95 % of max speed", "0.2-0.3 s",
                        num(b - a), "s", None, "informational", "estimate", e.name,
                        text=f"{a:.3f}-{b:.3f}", detail={"from_s": a, "to_s": b}))
    return rows


def paper_rows(e: MeasuredExperiment, decoder: str) -> list[Row]:
    """The rows of the paper's figures this experiment reproduces (its ``figures`` list)."""
    figs = set(e.segment.figures)
    rows: list[Row] = []
    if "step" in figs:
        rows += step_rows(e)
    if "noise" in figs:
        rows += noise_rows(e, decoder)
    if "resolution" in figs:
        rows += resolution_rows(e)
    if "psi_staircase" in figs:
        rows += psi_rows(e)
    if "rotation" in figs:
        rows += rotation_rows(e)
    if "travel" in figs:
        rows += travel_rows(e, decoder)
    if "velocity" in figs:
        rows += velocity_rows(e)
    if not e.segment.complete:  # the recording ends inside this experiment
        for r in rows:
            r.experiment = f"{e.name} (incomplete)"
            r.detail["segment_complete"] = False
    return rows


# The design model of Section IV ("designed with the dynamic models"): eq. 10's M q'' = f,
# sampled with a zero-order hold at 1 kHz; the compute delay is not part of it.
DESIGN_PLANT = AxisPlant(inertia=MASS_KG)
# The loop as the controller's model of the rig runs it: with the air film's damping (the
# nominal parameters, stage/params.py) and the command delay d of DESIGN.md section 4.
LOOP_PLANT = AxisPlant(inertia=MASS_KG, damping=NOMINAL.disturbance.damping_n_s_per_m)


def loop_design_rows() -> list[Row]:
    """Crossover and phase margin of eq. 13 on the design model (against Section IV), and on
    the loop as the rig runs it (informational). Figures of the model, not of a recording."""
    design = margins(XY, DESIGN_PLANT, period=SAMPLE_PERIOD_S, delay=1e-9)
    run = margins(XY, LOOP_PLANT, period=SAMPLE_PERIOD_S, delay=COMMAND_DELAY_S)
    det = {"plant": {"inertia": DESIGN_PLANT.inertia, "damping": 0.0},
           "period_s": SAMPLE_PERIOD_S, "delay_s": 0.0, "hold": "zero-order"}
    det_run = {"plant": {"inertia": LOOP_PLANT.inertia, "damping": LOOP_PLANT.damping},
               "period_s": SAMPLE_PERIOD_S, "delay_s": COMMAND_DELAY_S}
    rows = []
    for axis, (fc, pm) in PAPER_LOOP.items():
        rows += [
            Row("loop_design", f"{axis} crossover", f"{fc:g} Hz", design.crossover_hz, "Hz",
                bool(abs(design.crossover_hz - fc) <= LOOP_TOL * fc), f"{fc:g} Hz +- 10 %",
                "model", "", detail=det),
            Row("loop_design", f"{axis} phase margin", f"{pm:g} deg",
                design.phase_margin_deg, "deg",
                bool(abs(design.phase_margin_deg - pm) <= LOOP_TOL * pm),
                f"{pm:g} deg +- 10 %", "model", "", detail=det,
                note=X_PHASE_MARGIN_NOTE if axis == "x" else ""),
        ]
    rows += [
        Row("loop_design", "x/y crossover as run", "", run.crossover_hz, "Hz", None,
            "informational (damping, 0.2 ms delay)", "model", "", detail=det_run),
        Row("loop_design", "x/y phase margin as run", "", run.phase_margin_deg, "deg", None,
            "informational (damping, 0.2 ms delay)", "model", "", detail=det_run),
    ]
    return rows


__all__ = ["loop_design_rows", "noise_rows", "paper_rows", "psi_rows", "resolution_rows",
           "rotation_rows", "step_rows", "travel_rows", "velocity_rows"]
