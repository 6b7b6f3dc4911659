"""Rerun export: the live view of ``positioner monitor --rerun`` and ``analyze --rerun FILE``.

One :class:`RerunSink` serves both: the monitor streams small batches of samples as they arrive,
:func:`export_recording` sends a whole recording at once. Everything temporal goes through
``send_columns`` on one duration timeline, ``time`` (seconds of the source clock, i.e. the
samples' ``stamp_ns``), so a file made live and a file made from the MCAP look the same. What
the file holds (entity paths, display units, the platen's transform, the blueprint) is
``rerun_layout``'s.

Sizes measured here (2 shared cores): 60 s at 1 kHz of truth, estimate and setpoint make a
29 MB ``.rrd``; ``export_recording`` writes it in ~2 s. Live, the sink sends what it holds every
``batch_s`` (0.5 s): ~5 % of a core at 1 kHz; sending each 50-sample batch at once would cost
~35 % and double the file (a send costs ~0.2 ms per series whatever its length).

Rerun is imported inside the functions that need it (``import rerun`` costs ~1 s, and the CLI's
other commands should not pay it).

A little over 400 lines on purpose: the live sink and the whole-recording export are one
writer (the export feeds the sink's own series and frame senders, so both make the same file).
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from importlib.util import find_spec
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING

import numpy as np

from positioner.datasets import channels as ch
from positioner.stage.limits import MAGNET_MATRIX_SIZE_M, TRAVEL_M
from positioner.stage.params import NOMINAL, PLATEN_SIZE_M, RigParams

from .rerun_layout import (
    AXES,
    COLORS,
    ERROR,
    ESTIMATE,
    EVENTS,
    GROUPS,
    PLATEN,
    SCALE,
    SETPOINT,
    TIMELINE,
    TRUTH,
    UNIT,
    as_duration,
    default_blueprint,
    duration_ns,
    entity,
    event_text,
    frame_rows,
    platen_quaternion,
)

if TYPE_CHECKING:
    import rerun as rr
    from rerun.sinks import LogSinkLike

    from positioner.datasets.reader import Recording

    from .reading import Channels, Columns

APPLICATION_ID = "positioner"
FRAME_RATE_HZ = 50.0  # platen transforms per second of source time (keeps files small)
_BLOCK = 100_000  # rows per send_columns call when exporting (chunks the viewer handles well)


class ViewerError(OSError):
    """No Rerun viewer can be spawned here. An OSError, so the CLI prints it as one line."""


def viewer_executable() -> str | None:
    """The Rerun viewer binary: on PATH, else the one the rerun-sdk wheel ships."""
    found = shutil.which("rerun")
    if found:
        return found
    spec = find_spec("rerun_cli")
    if spec is None or spec.origin is None:
        return None
    exe = Path(spec.origin).parent / ("rerun.exe" if sys.platform == "win32" else "rerun")
    return str(exe) if exe.is_file() else None


def _check_save_path(path: Path) -> None:
    if path.is_dir():
        raise ValueError(f"Rerun output {path}: is a directory; give a file name like run.rrd")
    if not path.parent.is_dir():
        raise ValueError(f"Rerun output {path}: directory {path.parent} does not exist")


# -- the sink --------------------------------------------------------------------------------
class RerunSink:
    """One Rerun recording stream (never the global one) to a viewer, a file or both.

    ``spawn=True`` starts a local viewer and streams to it; ``connect=URL`` streams to a running
    viewer or relay (``rerun+http://host:9876/proxy``); ``save=PATH`` writes an ``.rrd``: the
    data goes
    to ``<PATH>.part`` and ``close()`` renames it, so a half-written file never carries the
    final name (the ``.part`` of a killed monitor still opens in Rerun, up to its last write).

    A context manager: leaving the block normally or by Ctrl-C (the monitor's way to stop)
    closes the sink; any other exception aborts it (``.part`` left behind).
    """

    def __init__(self, recording_id: str, *, spawn: bool = False,
                 save: str | os.PathLike[str] | None = None, connect: str | None = None,
                 application_id: str = APPLICATION_ID, name: str | None = None,
                 frame_rate_hz: float = FRAME_RATE_HZ, batch_s: float = 0.5,
                 port: int = 9876, blueprint: bool = True) -> None:
        if not (spawn or save is not None or connect):
            raise ValueError("RerunSink: give spawn=True, connect=URL or save=PATH")
        if not frame_rate_hz > 0:
            raise ValueError(f"frame_rate_hz must be > 0, got {frame_rate_hz}")
        self.path = Path(save) if save is not None else None
        self.part_path = Path(f"{self.path}.part") if self.path is not None else None
        if self.path is not None:
            _check_save_path(self.path)
        exe = None
        if spawn:
            exe = viewer_executable()
            if exe is None:
                raise ViewerError("cannot spawn a Rerun viewer: no `rerun` executable on PATH "
                                  "or in the rerun-sdk package; use --rerun-save FILE.rrd")
            if sys.platform.startswith("linux") and not any(
                    os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")):
                raise ViewerError("cannot spawn a Rerun viewer: no display (DISPLAY and "
                                  "WAYLAND_DISPLAY unset); use --rerun-save FILE.rrd and open "
                                  "it elsewhere, or connect to a viewer on another machine")
        import rerun as rr

        self.frame_rate_hz = float(frame_rate_hz)
        self._period_ns = max(1, round(1e9 / self.frame_rate_hz))
        self._z0_m = NOMINAL.z0_m  # the gap the platen's z is measured from; scene() sets it
        self._last_bucket = np.iinfo(np.int64).min
        self._styled: set[str] = set()
        self.batch_s = float(batch_s)
        self._pending: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._pending_since: float | None = None
        self._pending_rows = 0
        self._closed = False
        self.counts: dict[str, int] = dict.fromkeys((*GROUPS, "platen_frames", EVENTS), 0)
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        sinks: list[LogSinkLike] = []
        try:
            if spawn:
                try:
                    rr.spawn(port=port, connect=False, executable_path=exe, recording=self.rec)
                except RuntimeError as e:  # the SDK's message is several lines
                    raise ViewerError(f"cannot spawn a Rerun viewer ({exe}): "
                                      f"{str(e).strip().splitlines()[0]}") from None
                sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
            if connect:
                sinks.append(rr.GrpcSink(connect))
            if self.part_path is not None:
                try:
                    sinks.append(rr.FileSink(self.part_path))
                except RuntimeError as e:
                    raise OSError(f"Rerun output {self.path}: {e}") from None
            self.rec.set_sinks(*sinks, default_blueprint=default_blueprint() if blueprint
                               else None)
        except BaseException:
            self.rec.disconnect()
            if self.part_path is not None:
                self.part_path.unlink(missing_ok=True)
            raise
        if name:
            self.rec.send_recording_name(name)

    # -- static scene ----------------------------------------------------------------------
    def scene(self, params: RigParams = NOMINAL) -> None:
        """Log, static: the magnet matrix (Table I, 304.8 mm square, assumed centred on the
        world origin) with lines one field pitch (2 pi / gamma1) apart through the field
        origin, the travel of the platen centre (Section V) and the platen (Section II) with
        its Hall sensors (Fig. 2)."""
        import rerun as rr

        self._check_open()
        log = self.rec.log
        log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        half = 0.5 * MAGNET_MATRIX_SIZE_M
        log("world/magnet_matrix", rr.Boxes3D(
            centers=[[0.0, 0.0, -0.5e-3]], half_sizes=[[half, half, 0.5e-3]],
            colors=[(90, 90, 100)], fill_mode="solid", labels=["magnet matrix"],
            show_labels=False), static=True)
        pitch = 2.0 * np.pi / params.gamma1
        strips = []
        for k, origin in enumerate(params.field_origin_m):
            lines = origin + pitch * np.arange(np.ceil((-half - origin) / pitch),
                                               np.floor((half - origin) / pitch) + 1)
            for v in lines:
                a, b = (v, -half), (v, half)
                strips.append([(*(a if k == 0 else a[::-1]), 0.0),
                               (*(b if k == 0 else b[::-1]), 0.0)])
        log("world/magnet_matrix/pitch_grid", rr.LineStrips3D(
            strips, colors=[(200, 200, 210)], radii=[2e-4]), static=True)
        (x0, x1), (y0, y1) = TRAVEL_M["x"], TRAVEL_M["y"]
        log("world/travel", rr.LineStrips3D(
            [[(x0, y0, 0.0), (x1, y0, 0.0), (x1, y1, 0.0), (x0, y1, 0.0), (x0, y0, 0.0)]],
            colors=[(255, 200, 0)], radii=[4e-4], labels=["travel of the platen centre"]),
            static=True)
        lx, ly, lz = PLATEN_SIZE_M
        log(f"{PLATEN}/body", rr.Boxes3D(
            centers=[[0.0, 0.0, 0.5 * lz]], half_sizes=[[0.5 * lx, 0.5 * ly, 0.5 * lz]],
            colors=[(70, 130, 180)], fill_mode="transparentfillmajorwireframe",
            labels=["platen"], show_labels=False), static=True)
        pts = np.array(params.sensor_points_m, dtype=float)
        log(f"{PLATEN}/hall_sensors", rr.Points3D(
            np.c_[pts, np.zeros(len(pts))], radii=[1.5e-3], colors=[(255, 80, 80)],
            labels=["A", "B", "C"][:len(pts)]), static=True)
        # no static transform at PLATEN: static data would shadow the temporal poses
        self._z0_m = params.z0_m

    # -- samples ---------------------------------------------------------------------------
    def samples(self, t_s: np.ndarray, pose: np.ndarray | None = None,
                setpoint: np.ndarray | None = None, estimate: np.ndarray | None = None) -> None:
        """Log a batch of n samples at times ``t_s`` (n,), seconds (float, or numpy
        timedelta64), each pose (n, 6) in m and rad (x, y, z, theta, phi, psi). ``pose`` is the
        true platen pose (``truth/*``); ``error/*`` is setpoint - pose, else setpoint -
        estimate. The platen's transform follows pose, else estimate, at most
        ``frame_rate_hz`` per second of source time. Batches must come in time order.

        Batches are held until ``batch_s`` of wall time has passed since the oldest one (or
        10 000 rows are held), then sent as one set of columns per series; ``flush()`` sends
        what is held (``close()`` does too)."""
        self._check_open()
        t = np.asarray(t_s)
        if t.ndim != 1:
            raise ValueError(f"samples: t_s must be 1-D, got shape {t.shape}")
        given = {}
        for label, arr in ((TRUTH, pose), (SETPOINT, setpoint), (ESTIMATE, estimate)):
            if arr is None:
                continue
            a = np.asarray(arr, dtype=np.float64)
            if a.shape != (t.size, 6):
                raise ValueError(f"samples: {label} must have shape ({t.size}, 6) (x, y, z, "
                                 f"theta, phi, psi), got {a.shape}")
            given[label] = a
        if t.size == 0 or not given:
            return
        t = as_duration(t)
        ref = given.get(TRUTH, given.get(ESTIMATE))
        if SETPOINT in given and ref is not None:
            given[ERROR] = given[SETPOINT] - ref
        for label, a in given.items():
            self._pending.setdefault(label, []).append((t, a))
        if ref is not None:
            idx, self._last_bucket = frame_rows(duration_ns(t), self._period_ns,
                                                 self._last_bucket)
            if idx.size:
                self._pending.setdefault(PLATEN, []).append((t[idx], ref[idx]))
        now = time.monotonic()
        if self._pending_since is None:
            self._pending_since = now
        self._pending_rows += t.size
        if now - self._pending_since >= self.batch_s or self._pending_rows >= 10_000:
            self.flush()

    def flush(self) -> None:
        """Send the samples held by ``samples()``."""
        pending, self._pending = self._pending, {}
        self._pending_since, self._pending_rows = None, 0
        for label, parts in pending.items():
            t = np.concatenate([p[0] for p in parts])
            v = np.concatenate([p[1] for p in parts])
            if label == PLATEN:
                self._send_frames(t, v)
            else:
                self._series(label, t, v)

    def event(self, t_s: float, text: str, level: str = "INFO") -> None:
        """A ``TextLog`` line on ``events`` at source time ``t_s`` (s); level INFO, WARN,
        ERROR, ..."""
        import rerun as rr

        self._check_open()
        self.rec.send_columns(EVENTS, indexes=[self._index(np.array([float(t_s)]))],
                              columns=rr.TextLog.columns(text=[text], level=[level]))
        self.counts[EVENTS] += 1

    def _index(self, t: np.ndarray) -> rr.TimeColumn:
        import rerun as rr

        return rr.TimeColumn(TIMELINE, duration=t)

    def _series(self, group: str, t: np.ndarray, values: np.ndarray) -> None:
        import rerun as rr

        for start in range(0, t.size, _BLOCK):
            rows = slice(start, start + _BLOCK)
            index = [self._index(t[rows])]
            for k, axis in enumerate(AXES):
                path = entity(group, axis)
                if path not in self._styled:
                    self.rec.log(path, rr.SeriesLines(
                        colors=[COLORS[group]], names=[f"{group} {axis} [{UNIT[axis]}]"],
                        widths=[1.0]), static=True)
                    self._styled.add(path)
                self.rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(
                    scalars=values[rows, k] * SCALE[axis]))
        self.counts[group] += t.size

    def _frames(self, t: np.ndarray, pose: np.ndarray) -> None:
        """The platen's transforms of a whole time-ordered series, decimated."""
        idx, self._last_bucket = frame_rows(duration_ns(t), self._period_ns,
                                             self._last_bucket)
        if idx.size:
            self._send_frames(t[idx], pose[idx])

    def _send_frames(self, t: np.ndarray, p: np.ndarray) -> None:
        import rerun as rr

        self.rec.send_columns(PLATEN, indexes=[self._index(t)],
                              columns=rr.Transform3D.columns(
                                  translation=np.c_[p[:, 0], p[:, 1], self._z0_m + p[:, 2]],
                                  quaternion=platen_quaternion(p[:, 3], p[:, 4], p[:, 5])))
        self.counts["platen_frames"] += t.size

    # -- ending ----------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise ValueError("RerunSink is closed")

    def close(self) -> Path | None:
        """Flush, end the stream and (for ``save=``) rename ``.part`` to the final name, which
        is returned."""
        if self._closed:
            return self.path
        self.flush()
        self._closed = True
        self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()  # drops the file sink, which writes the footer
        if self.part_path is not None and self.path is not None:
            os.replace(self.part_path, self.path)
        return self.path

    def abort(self) -> Path | None:
        """End the stream without renaming; returns the ``.part`` path (None if no file)."""
        if not self._closed:
            self._pending = {}
            self._closed = True
            self.rec.flush(timeout_sec=10.0)
            self.rec.disconnect()
        return self.part_path

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc is None or isinstance(exc, KeyboardInterrupt):
            self.close()
        else:
            self.abort()


# -- a whole recording -----------------------------------------------------------------------
def _poses(data: Columns) -> np.ndarray:
    return np.stack([data[a] for a in AXES], axis=1)


def export_recording(mcap_path: str | os.PathLike[str], rrd_path: str | os.PathLike[str],
                     progress: Callable[[float, float], None] | None = None, *,
                     rig: str | None = None, params: RigParams = NOMINAL) -> dict[str, int]:
    """Write a recording's truth, estimate and setpoint poses, their error and its events to
    an ``.rrd`` (absent channels are skipped; ``send_file``: a long recording a few chunks at
    a time, each series an envelope, ``decimation`` in the counts). ``progress(done,
    total)`` counts steps. Returns the counts: samples per group, platen frames, events. On
    an error the partial file is removed and the error raised."""
    from positioner.datasets.reader import Recording  # here: the live view needs no reader
    from positioner.datasets.segments import find_rig

    mcap_path, rrd_path = Path(mcap_path), Path(rrd_path)
    steps = 5.0

    def step(frac: float) -> None:  # reading is the first step, closing the last
        if progress is not None:
            progress(1.0 + 3.0 * frac, steps)

    with Recording(mcap_path) as rec:
        rig = find_rig(rec) if rig is None else ch.check_rig(rig)
        if progress is not None:
            progress(1.0, steps)
        stem = mcap_path.name.removesuffix(".part").removesuffix(".mcap")
        sink = RerunSink(stem, save=rrd_path, name=stem)
        try:
            every = send_file(sink, rec, rig, params, step)
            sink.close()
        except BaseException:
            part = sink.abort()
            if part is not None:
                part.unlink(missing_ok=True)
            raise
        if progress is not None:
            progress(steps, steps)
        counts = dict(sink.counts)
        if every is not None:
            counts["decimation"] = every  # each series: min and max of every N samples
        return counts


def send_file(sink: RerunSink, rec: Recording, rig: str, params: RigParams = NOMINAL,
              progress: Callable[[float], None] | None = None) -> int | None:
    """An open recording's poses, their error, the platen and the events into ``sink`` (the
    scene first): ``send_recording`` of its channels read whole, or for a long recording
    (``windowed.is_long``) ``rerun_windowed.send_windowed``, a few chunks at a time, each
    series the envelope of every N samples; returns N (None: read whole). ``progress(f)``
    with the share done, 0..1."""
    from . import windowed
    from .reading import Channels

    chans = Channels(rec, rig)
    events = chans.events()
    if windowed.is_long(rec, rig):
        from .rerun_windowed import send_windowed

        sink.scene(params)
        return send_windowed(sink, rec, rig, events, progress=lambda d, t: (
            progress(d / t) if progress is not None and t else None))
    done = 0

    def step() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done / 3)

    send_recording(sink, read_poses(chans), events, params, step)
    return None


def read_poses(chans: Channels) -> dict[str, Columns]:
    """A recording's truth, estimate and setpoint channels by Rerun group (absent ones left
    out)."""
    return {group: d for group, c in ((TRUTH, ch.TRUTH), (ESTIMATE, ch.ESTIMATE),
                                      (SETPOINT, ch.SETPOINT))
            if (d := chans.read(c)) is not None}


def send_recording(sink: RerunSink, data: Mapping[str, Columns],
                   events: Sequence[Mapping[str, object]], params: RigParams = NOMINAL,
                   step: Callable[[], None] | None = None) -> None:
    """A whole recording's poses (``read_poses``), their error, the platen and the events,
    into ``sink``: the scene, then one series per group. ``step()`` after each group."""
    from .reading import stamp_of

    sink.scene(params)
    for group in (TRUTH, ESTIMATE, SETPOINT):
        if group in data:
            sink._series(group, _stamps(data[group]), _poses(data[group]))
        if step is not None:
            step()
    ref = data.get(TRUTH, data.get(ESTIMATE))
    if ref is not None and SETPOINT in data:
        sp = data[SETPOINT]
        _, i_sp, i_ref = np.intersect1d(sp["stamp_ns"], ref["stamp_ns"],
                                        assume_unique=True, return_indices=True)
        sink._series(ERROR, _stamps(sp)[i_sp], _poses(sp)[i_sp] - _poses(ref)[i_ref])
    if ref is not None:
        sink._frames(_stamps(ref), _poses(ref))
    for ev in events:
        text, level = event_text(ev)
        sink.event(stamp_of(ev) * 1e-9, text, level)
    sink.flush()


def _stamps(data: Columns) -> np.ndarray:
    """A channel's ``stamp_ns`` as timedelta64[ns]: exact on the timeline (no float round)."""
    return data["stamp_ns"].astype(np.int64).astype("timedelta64[ns]")


__all__ = [
    "APPLICATION_ID",
    "FRAME_RATE_HZ",
    "RerunSink",
    "ViewerError",
    "export_recording",
    "read_poses",
    "send_file",
    "send_recording",
    "viewer_executable",
]
