"""Compile (after an install) or load (later) every compiled kernel a run uses, up front.

numba compiles a kernel the first time it is called and caches the machine code on disk
(``positioner/__init__.py`` chooses the directory). The first run after an install would
otherwise compile inside each node process at once, past the launcher's start-up timeout, and
a node's first sample would wait for it; ``warm`` does it once, before anything starts, and
leaves a marker so later runs skip it.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np

MARKER = ".positioner-warm"


def cache_dir() -> Path:
    return Path(os.environ.get("NUMBA_CACHE_DIR", ""))


def warmed() -> bool:
    """Whether this version's kernels are in the cache already."""
    return (cache_dir() / MARKER).is_file()


def warm() -> float:
    """Run every kernel once on throwaway data; returns the seconds it took."""
    from positioner.calibration.record import datasheet_record
    from positioner.control.controller import ControllerConfig, PositionController
    from positioner.control.trajectory import Trajectory
    from positioner.sensing.decoder import DECODERS
    from positioner.sensing.quadrature import gauss_newton_many
    from positioner.stage.field import sensor_field_many
    from positioner.stage.params import NOMINAL

    from .schedule import Schedule, load_run
    from .source import SimSource, SourceConfig, warm_source

    t0 = time.perf_counter()
    warm_source()
    record = datasheet_record("sim0", NOMINAL)
    slot = Schedule(load_run("hold", 0.01)[1], 1_000_000).slots[0]
    for decoder in DECODERS:
        params = record.params(decoder)
        src = SimSource(NOMINAL, SourceConfig(), np.zeros(6))
        s = src.sim.sample()
        DECODERS[decoder](params).decode(s.hall_v, s.laser_m)
        ctl = PositionController(NOMINAL, params, Trajectory(np.zeros(6), {}),
                                 ControllerConfig(decoder=decoder), np.zeros(6))
        ctl.step_status(0.0, s.hall_v, s.laser_m)
        src.begin(slot)
        src.run_block(ctl, 2)  # the in-process loop
    xyp, gaps = np.zeros((1, 3)), np.full((1, 3), 4e-3)
    pts, rot, one = np.zeros((3, 2)), np.zeros(3), np.ones(1)
    sensor_field_many(xyp, gaps, pts, rot, one, one, 123.0, 0.0, 0.0)
    gauss_newton_many(np.zeros((1, 6)), np.ones((1, 6)), xyp, gaps, pts, rot, one, one, 123.0,
                      0.0, 0.0, 1)
    d = cache_dir()
    if str(d):
        try:
            d.mkdir(parents=True, exist_ok=True)
            (d / MARKER).write_text(f"{time.time():.0f}\n")
        except OSError:
            pass  # an unwritable cache: numba keeps the code in memory only
        prune(d)
    return time.perf_counter() - t0


def prune(keep: Path, max_age_s: float = 14 * 86400.0) -> list[Path]:
    """Remove the caches of other source versions (each checkout or edit makes one) that no
    run has warmed for ``max_age_s``; returns what went. Another checkout's recent cache stays."""
    gone: list[Path] = []
    now = time.time()
    for d in keep.parent.iterdir() if keep.parent.is_dir() else []:
        marker = d / MARKER
        if d == keep or not d.is_dir() or len(d.name) != 16:
            continue
        try:
            age = now - (marker.stat().st_mtime if marker.exists() else d.stat().st_mtime)
            if age > max_age_s:
                shutil.rmtree(d)
                gone.append(d)
        except OSError:
            pass  # in use or already gone: another run's business
    return gone
