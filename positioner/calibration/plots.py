"""PNG plots of a calibration: the Lissajous curve of each quadrature pair with its ellipse,
and each channel's residual against the rich model along the scan.

Made from the recorded scan and the record alone (matplotlib, no screen needed).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from positioner.figure_io import pyplot, save_png
from positioner.sensing.common import Normaliser
from positioner.sensing.decoder import QuadratureDecoder
from positioner.stage.field import sensor_field_many
from positioner.stage.harmonics import fundamental_t
from positioner.stage.sensors import HALL_CHANNELS

from .ellipse import PAIRS
from .record import CalibrationRecord
from .samples import Scan


def lissajous_png(scan: Scan, record: CalibrationRecord, path: Path) -> Path:
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(10, 9))
    ell = record.fit.get("ellipse", {})
    t = np.linspace(0, 2 * math.pi, 400)
    step = max(1, scan.hall_v.shape[0] // 20000)
    for ax, (a, b) in zip(axes.ravel(), PAIRS):
        i, j = HALL_CHANNELS.index(a), HALL_CHANNELS.index(b)
        ax.plot(scan.hall_v[::step, i] * 1e3, scan.hall_v[::step, j] * 1e3, ",", color="0.5",
                label="scan samples")
        e = ell.get(f"{a}/{b}")
        if e:
            (cu, cv), (au, av), p = e["center_v"], e["amplitude_v"], math.radians(e["phase_deg"])
            ax.plot((cu + au * np.sin(t)) * 1e3, (cv + av * np.sin(t + p)) * 1e3, "C3",
                    lw=1, label=f"ellipse (phase {e['phase_deg']:.2f} deg)")
            ax.plot(cu * 1e3, cv * 1e3, "C3+", ms=10)
        ax.set_xlabel(f"{a} (mV)")
        ax.set_ylabel(f"{b} (mV)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        ax.set_title(f"{a} against {b}")
    fig.suptitle(f"Lissajous curves of the quadrature pairs - {record.name}")
    fig.tight_layout()
    out = save_png(fig, path)
    plt.close(fig)
    return out


def residual_png(scan: Scan, record: CalibrationRecord, path: Path,
                 max_samples: int = 8000) -> Path:
    """Each channel's measured voltage less the rich model's, at the pose the quadrature
    decoder finds with the record, against the platen position along the channel's axis."""
    plt = pyplot()
    p = record.params("quadrature")
    dec = QuadratureDecoder(p, start_pose=scan.start)
    norm = Normaliser(p)
    n = scan.hall_v.shape[0]
    keep = set(np.linspace(0, n - 1, min(n, max_samples)).round().astype(int).tolist())
    poses, gaps, idx = [], [], []
    for i in range(n):  # every sample: the decoder tracks from the homed start
        pose = dec.decode(scan.hall_v[i], scan.laser_m[i]).pose
        if i in keep:
            zthph = norm.vertical(scan.laser_m[i], float(pose[5]))
            gaps.append(norm.normalise(scan.hall_v[i], zthph, float(pose[5]))[1])
            poses.append((pose[0], pose[1], pose[5]))
            idx.append(i)
    xyp, g = np.array(poses), np.array(gaps)
    orders = np.array([1.0, *p.harmonics])
    rel, _ = sensor_field_many(xyp, g, np.ascontiguousarray(p.sensor_points_m, dtype=float),
                               np.asarray(p.sensor_rotation_rad, dtype=float),
                               np.array([1.0, *p.harmonic_ratio]), orders, p.gamma1,
                               *p.field_origin_m)
    # 1/omega at the reference gap, changing with the gap as the field's fundamental does
    amp = fundamental_t(1.0, p.gamma1, np.repeat(g, 2, axis=1) - p.gap_ref_m) / np.asarray(
        p.omega)
    resid = scan.hall_v[idx] - np.asarray(p.offset_v) - amp * rel
    fig, axes = plt.subplots(3, 2, figsize=(11, 9), sharey=True)
    for j, (ax, name) in enumerate(zip(axes.ravel(), HALL_CHANNELS)):
        along = xyp[:, 0] if name.endswith("_x") else xyp[:, 1]
        ax.plot(along * 1e3, resid[:, j] * 1e6, ",", color="C0")
        ax.set_title(f"{name}: rms {np.sqrt(np.mean(resid[:, j] ** 2)) * 1e6:.1f} uV")
        ax.set_xlabel(f"platen {name[-1]} (mm)")
        ax.set_ylabel("measured - model (uV)")
        ax.grid(alpha=0.3)
    fig.suptitle(f"Residuals of the rich model along the scan - {record.name}")
    fig.tight_layout()
    out = save_png(fig, path)
    plt.close(fig)
    return out


def write_plots(scan: Scan, record: CalibrationRecord, directory: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    return [lissajous_png(scan, record, directory / f"{record.name}-lissajous.png"),
            residual_png(scan, record, directory / f"{record.name}-residuals.png")]
