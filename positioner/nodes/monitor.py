"""The read-only monitor (DESIGN.md sections 1 and 8): what a colleague sees of a run from her
laptop.

``MonitorState`` is the logic, fed messages and liveliness changes, tested without a bus;
``Monitor`` is its shell on a bus session. The monitor only subscribes and queries; on a router
with roles it logs in as a ``monitor`` user, whose puts the router drops (``security.py``).

It must cost the loop nothing. It subscribes only to the pose channels, ``status/loop``, the
events and the calibration (not the Hall, laser and command channels), each pose channel into a
small ring that keeps the newest samples, so a slow terminal never backs up the router: the
ring drops, the socket keeps draining. A monitor process that stops altogether (SIGSTOP, a dead
link) only fills its socket buffers: ~3 k samples/s of ~120 B fit a few seconds in them
(measured: a ring subscriber SIGSTOPped for 2 s left another subscriber's largest gap at 15 ms,
against 39 ms of noise without it; ``benchmarks/bench_monitor.py`` measures the loop itself).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np

from positioner.analysis.rerun_layout import event_text
from positioner.bus.liveliness import Liveliness
from positioner.bus.protocol import Bus
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import codec, decode_json

SCHEMA = "positioner.monitor/1"
AXES = ("x", "y", "z", "theta", "phi", "psi")
# display units: micrometres for translations, microradians for angles
_SCALE = dict.fromkeys(AXES, 1e6)
UNITS = {"x": "um", "y": "um", "z": "um", "theta": "urad", "phi": "urad", "psi": "urad"}
POSE_CHANNELS = (ch.TRUTH, ch.ESTIMATE, ch.SETPOINT)
RECENT_EVENTS = 12
T = TypeVar("T")
# the estimate's decoder state shown beside the pose (messages.proto, EstimatePose)
HALL_FIELDS = ("section_x", "section_y", "pitch_x", "pitch_y", "residual")
HISTORY = 2000  # samples of each pose channel kept for plots (2 s at 1 kHz)


def _pose(values: dict[str, np.ndarray]) -> np.ndarray:
    p = [float(values[a]) for a in AXES]
    if not all(map(math.isfinite, p)):  # (np.isfinite of 6 values: a tenth of a view's CPU)
        raise ValueError("non-finite pose")
    return np.array(p)


@dataclass
class _Latest:
    stamp_ns: int
    seq: int
    pose: np.ndarray


class MonitorState:
    """What the monitor knows: fed bus messages, it answers ``snapshot()``."""

    def __init__(self, rig: str, history: int = HISTORY) -> None:
        self.rig = rig
        self.nodes: set[str] = set()
        self.latest: dict[str, _Latest] = {}
        self.history: dict[str, deque[tuple[int, np.ndarray]]] = {
            c.suffix: deque(maxlen=history) for c in POSE_CHANNELS}
        self.loop: dict[str, int] | None = None
        self.events: deque[events.Json] = deque(maxlen=RECENT_EVENTS)
        self.experiment: events.Json | None = None
        self.calibration: events.Json | None = None
        self.received: dict[str, int] = {}
        self.bad: int = 0
        # the Hall decoder's section and pitch count of the newest estimate (section III)
        self.hall: dict[str, float] | None = None
        # wall clock (unix ns) when the newest pose sample arrived: how old a view's numbers are
        self.received_unix_ns: int | None = None
        self._codecs = {c.suffix: codec(c.message) for c in (*POSE_CHANNELS, ch.LOOP)}

    # -- feeding
    def node(self, alive: set[str]) -> None:
        """The nodes whose liveliness token is alive now."""
        self.nodes = set(alive)

    def feed(self, suffix: str, payload: bytes) -> None:
        """One message on ``positioner/<rig>/<suffix>``; undecodable ones are counted."""
        self.received[suffix] = self.received.get(suffix, 0) + 1
        try:
            if suffix in self.history:
                v = self._codecs[suffix].decode(payload)
                pose = _pose(v)
                self.set_latest(suffix, int(v["stamp_ns"]), int(v["seq"]), pose)
                if suffix == ch.ESTIMATE.suffix:
                    self.hall = {k: float(v[k]) if k == "residual" else int(v[k])
                                 for k in HALL_FIELDS}
                self.received_unix_ns = time.time_ns()
            elif suffix == ch.LOOP.suffix:
                v = self._codecs[suffix].decode(payload)
                self.loop = {k: int(v[k]) for k in ("stamp_ns", "samples", "misses",
                                                    "latency_p50_ns", "latency_p99_ns",
                                                    "latency_max_ns")}
            elif suffix == ch.EVENTS.suffix:
                self._event(decode_json(payload))
            elif suffix == ch.CALIBRATION.suffix:
                self._record(decode_json(payload), in_use=False)
        except (ValueError, KeyError, TypeError):
            self.bad += 1

    def set_latest(self, suffix: str, stamp_ns: int, seq: int, pose: np.ndarray) -> None:
        """The newest sample of a pose channel (``feed`` decodes it; a recording's player
        gives it straight from the file's columns)."""
        self.latest[suffix] = _Latest(stamp_ns, seq, pose)
        self.history[suffix].append((stamp_ns, pose))

    def event(self, e: events.Json) -> None:
        """One event message ({stamp_ns, node, type, detail}), decoded."""
        self._event(e)

    def _event(self, e: events.Json) -> None:
        kind, detail = str(e.get("type", "")), e.get("detail") or {}
        self.events.append({"stamp_ns": int(e.get("stamp_ns", 0)), "node": e.get("node"),
                            "type": kind, "detail": detail})
        if kind == events.Kind.EXPERIMENT_START:
            self.experiment = {"name": detail.get("name"), "state": "running",
                               "start_ns": int(e.get("stamp_ns", 0)),
                               "duration_s": detail.get("duration_s")}
        elif kind == events.Kind.EXPERIMENT_END and self.experiment is not None:
            self.experiment = {**self.experiment, "state": "ended"}
        elif kind == events.Kind.RUN_END:
            self.experiment = {**(self.experiment or {}), "state": "run ended"}
        elif kind == events.Kind.CALIBRATION_LOADED:
            self.calibration = {**(self.calibration or {}), "name": detail.get("name"),
                                "decoder": detail.get("decoder"), "in_use": True}

    def _record(self, rec: events.Json, *, in_use: bool) -> None:
        """A calibration record (the queryable's answer, or a put on ``calibration``)."""
        name = rec.get("name")
        resid = rec.get("residuals") or {}
        keep = {"name": name, "model": rec.get("model"), "rig": rec.get("rig"),
                "residual_rms": resid.get("rms") if isinstance(resid, dict) else None}
        if self.calibration and self.calibration.get("in_use") and \
                self.calibration.get("name") != name:
            # a newer record on the bus; the controller takes it at the next experiment
            self.calibration = {**self.calibration, "published": name}
        else:
            self.calibration = {**(self.calibration or {}), **keep,
                                "in_use": in_use or bool((self.calibration or {}).get("in_use"))}

    def joined(self, payload: bytes) -> None:
        """The source's answer on ``status/experiment``: the start event of the running one."""
        try:
            e = decode_json(payload)
        except ValueError:
            self.bad += 1
            return
        if e.get("type") == events.Kind.EXPERIMENT_START:
            d = e.get("detail") or {}
            self.experiment = {"name": d.get("name"), "state": "running",
                               "start_ns": int(e.get("stamp_ns", 0)),
                               "duration_s": d.get("duration_s")}

    def record(self, payload: bytes) -> None:
        try:
            self._record(decode_json(payload), in_use=False)
        except ValueError:
            self.bad += 1

    # -- reading
    def pose_source(self) -> str | None:
        """The platen's pose: the simulator's truth where there is one, else the estimate."""
        for c in (ch.TRUTH, ch.ESTIMATE):
            if c.suffix in self.latest:
                return c.suffix
        return None

    def snapshot(self) -> events.Json:
        """One JSON-able view (schema ``positioner.monitor/1``, documented in the README)."""

        def axes(p: np.ndarray) -> dict[str, float]:
            return {f"{a}_{UNITS[a]}": round(float(p[i]) * _SCALE[a], 3)
                    for i, a in enumerate(AXES)}

        src = self.pose_source()
        out: events.Json = {
            "schema": SCHEMA, "rig": self.rig, "time_unix_s": round(time.time(), 3),
            "nodes": sorted(self.nodes), "experiment": self.experiment,
            "pose_from": src, "pose": None, "estimate": None, "setpoint": None,
            "error": None, "decoder_error": None, "stamp_ns": None, "loop": None,
            "events": list(self.events), "calibration": self.calibration,
            "received": dict(sorted(self.received.items())), "undecodable": self.bad,
            "hall": self.hall, "received_unix_ns": self.received_unix_ns,
        }
        for key, c in (("estimate", ch.ESTIMATE), ("setpoint", ch.SETPOINT)):
            if c.suffix in self.latest:
                out[key] = axes(self.latest[c.suffix].pose)
        if src is not None:
            cur = self.latest[src]
            out["pose"], out["stamp_ns"] = axes(cur.pose), cur.stamp_ns
        est, sp = self.latest.get(ch.ESTIMATE.suffix), self.latest.get(ch.SETPOINT.suffix)
        if est is not None and sp is not None:  # the tracking error, as the loop sees it
            out["error"] = axes(sp.pose - est.pose)
        if est is not None and src == ch.TRUTH.suffix:  # the simulator only: what the
            out["decoder_error"] = axes(est.pose - cur.pose)  # decoder gets wrong
        if self.loop is not None:
            lp = self.loop
            out["loop"] = {"samples": lp["samples"], "misses": lp["misses"],
                           "latency_p50_us": lp["latency_p50_ns"] / 1e3,
                           "latency_p99_us": lp["latency_p99_ns"] / 1e3,
                           "latency_max_us": lp["latency_max_ns"] / 1e3,
                           "miss_fraction": lp["misses"] / lp["samples"] if lp["samples"]
                           else 0.0}
        return out

    def take_history(self, suffix: str) -> tuple[np.ndarray, np.ndarray]:
        """(stamps in s, poses (n, 6)) buffered for ``suffix`` since the last call; emptied."""
        buf = self.history[suffix]
        items = list(buf)
        buf.clear()
        if not items:
            return np.zeros(0), np.zeros((0, 6))
        return (np.array([s for s, _ in items], dtype=np.float64) * 1e-9,
                np.array([p for _, p in items]))


class Monitor:
    """``MonitorState`` on a bus: reads in its own thread, so rendering never holds a reader.

    ``history=False`` (nothing streams the samples on, e.g. a view without Rerun): of each
    pose channel's messages read at once only the newest is decoded, the others counted (a
    monitor starved of CPU for a while catches up in one decode, not in thousands)."""

    def __init__(self, bus: Bus, ring: int = 256, *, history: bool = True) -> None:
        self.bus = bus
        self.keep_history = history
        self.state = MonitorState(bus.rig)
        self._lock = threading.Lock()
        self._subs = [(c.suffix, bus.subscribe(c, capacity=ring, lossy=True))
                      for c in (*POSE_CHANNELS, ch.LOOP)]
        # sparse channels: every message matters, and they are too rare to back anything up
        self._subs += [(c.suffix, bus.subscribe(c, capacity=1024, lossy=True))
                       for c in (ch.EVENTS, ch.CALIBRATION)]
        self._nodes = Liveliness(bus)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="monitor", daemon=True)
        # who watches; on a router with roles a monitor's token is dropped, which is harmless
        self.token = bus.token("monitor")

    def start(self) -> Monitor:
        """Asks for what a late joiner missed (the record, the running experiment), then reads."""
        record = self.bus.query(ch.CALIBRATION, timeout=1.0)
        running = self.bus.query(ch.EXPERIMENT, timeout=0.5)
        with self._lock:
            if record is not None:
                self.state.record(record)
            if running is not None and self.state.experiment is None:
                self.state.joined(running)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            got = False
            for suffix, sub in self._subs:
                msgs = sub.drain()
                if msgs:
                    got = True
                    skip = 0 if self.keep_history or suffix not in self.state.history \
                        else len(msgs) - 1
                    with self._lock:
                        for m in msgs[skip:]:
                            self.state.feed(suffix, m.payload)
                        if skip:
                            self.state.received[suffix] += skip
            before = set(self._nodes.alive)
            self._nodes.poll()
            if self._nodes.alive != before:
                with self._lock:
                    self.state.node(self._nodes.alive)
            if not got:
                self._stop.wait(0.02)

    def snapshot(self) -> events.Json:
        with self._lock:
            return self.state.snapshot()

    def with_state(self, fn: Callable[[MonitorState], T]) -> T:
        with self._lock:
            return fn(self.state)

    def wait_for(self, ready: Callable[[events.Json], bool], timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if ready(self.snapshot()):
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.token.close()


class SampleSink(Protocol):
    """Where ``stream_to_rerun`` sends: ``analysis.rerun_view.RerunSink``, or a proxy of one."""

    def samples(self, t_s: np.ndarray, pose: np.ndarray | None = ...,
                setpoint: np.ndarray | None = ..., estimate: np.ndarray | None = ...) -> None: ...

    def event(self, t_s: float, text: str, level: str = ...) -> None: ...


def stream_to_rerun(mon: Monitor, sink: SampleSink, snap: events.Json, seen: int) -> int:
    """Send ``sink`` the pose samples buffered since the last call, per channel, and the events
    after the first ``seen``; returns the events counted so far (the next call's ``seen``).
    ``positioner monitor --rerun`` and ``positioner view`` stream a run this way."""
    hist = mon.with_state(lambda st: {k: st.take_history(k) for k in st.history})
    src = ch.TRUTH.suffix if len(hist[ch.TRUTH.suffix][0]) else ch.ESTIMATE.suffix
    t, pose = hist[src]
    if len(t):
        def at(key: str) -> np.ndarray | None:
            ts, ps = hist[key]
            if len(ts) == 0:
                return None
            idx = np.clip(np.searchsorted(ts, t), 0, len(ts) - 1)  # nearest newer sample
            return ps[idx]
        sink.samples(t, pose=pose, setpoint=at(ch.SETPOINT.suffix),
                     estimate=at(ch.ESTIMATE.suffix) if src != ch.ESTIMATE.suffix else None)
    count = int(snap["received"].get(ch.EVENTS.suffix, 0))
    recent = snap["events"]
    fresh = min(max(0, count - seen), len(recent))
    for e in recent[len(recent) - fresh:]:
        text, level = event_text(e)
        sink.event(e["stamp_ns"] * 1e-9, text, level)
    return count
