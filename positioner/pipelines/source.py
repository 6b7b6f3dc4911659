"""Logic of the source node: the simulated stage on the sample clock, with the D/A timing,
the command watchdog and the loop-timing statistics. The node shell only moves bytes.

Per sample k (t_k = k T): ``sample()`` reads the sensors and returns the payloads;
``command()`` takes the controller's answer; ``advance()`` integrates the plant to t_k+1 with
the command applied at its arrival (t_k + d in lockstep, the measured arrival in realtime).
A sample with no command before t_k+1 is a deadline miss: the D/A holds the last command.
When no command has been applied for ``watchdog_ns`` the currents drop to zero (safe state:
the platen settles on its air bearings) and a ``safe_state`` event is raised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from positioner.datasets import channels as ch
from positioner.datasets.codec import codec
from positioner.stage.params import RigParams
from positioner.stage.simulator import Sample, StageSimulator

from . import events
from .schedule import Slot

Out = list[tuple[ch.Channel, bytes]]


@dataclass(frozen=True)
class SourceConfig:
    seed: int = 0
    truth: bool = True
    watchdog_ns: int = 20_000_000  # 20 ms without a command -> safe state (issue 3)
    status_every: int = 100  # samples between status/loop messages (10 Hz at 1 kHz)


class LoopTiming:
    """Sample-to-command latency and deadline misses; windowed percentiles."""

    def __init__(self) -> None:
        self.samples = 0
        self.misses = 0
        self.window: list[int] = []
        self.all: list[int] = []

    def record(self, latency_ns: int | None) -> None:
        self.samples += 1
        if latency_ns is None:
            self.misses += 1
        else:
            self.window.append(latency_ns)
            self.all.append(latency_ns)

    def take_window(self) -> tuple[int, int, int]:
        w = np.array(self.window or [0], dtype=np.int64)
        self.window = []
        return (int(np.percentile(w, 50)), int(np.percentile(w, 99)), int(w.max()))


class SimSource:
    name = "source"

    def __init__(self, rig: RigParams, config: SourceConfig, start_pose: np.ndarray) -> None:
        self.rig = rig
        self.config = config
        self.sim = StageSimulator(rig, config.seed, start_pose)
        self.period_ns = int(round(rig.sample_period_s * 1e9))
        self.delay_ns = int(round(rig.command_delay_s * 1e9))
        self.k = -1  # seq of the last sample taken
        self.t_k = 0
        self.timing = LoopTiming()
        self._answered = True
        self._late_applied = False
        self.late = 0  # realtime commands applied after their deadline
        self._latency: int | None = None
        self.last_command_ns: int | None = None
        self.safe = False
        self._hall = codec("HallSample").pack
        self._laser = codec("LaserSample").pack
        self._truth = codec("TruthPose").pack
        self._loop = codec("LoopStatus").pack
        self._currents = codec("PhaseCurrents").values  # (stamp_ns, seq, currents)
        self._status_seq = 0
        self._next: Sample | None = None  # readings at the next t_k, taken after advance()

    def begin(self, slot: Slot) -> Out:
        """Start an experiment of the schedule: re-home the simulated stage to its start
        pose at the slot's first stamp (the rig would drive there; the simulation places
        it) and announce it."""
        sim = self.sim
        if slot.index:
            sim.safe_state()
            sim.t_ns = slot.t0_ns
            sim.q = np.asarray(slot.experiment.start, dtype=float).copy()
            sim.dq = np.zeros(6)
            self.last_command_ns = None
            self._next = None
        return [(ch.EVENTS, events.event(slot.t0_ns, self.name, events.EXPERIMENT_START,
                                         experiment_detail(slot)))]

    def end(self, slot: Slot) -> Out:
        return [(ch.EVENTS, events.event(self.sim.t_ns, self.name, events.EXPERIMENT_END,
                                         experiment_detail(slot)))]

    def finish(self) -> Out:
        """The last message of a run: loop timing over the whole run."""
        lat = np.array(self.timing.all or [0], dtype=np.int64)
        detail = {"samples": self.timing.samples, "misses": self.timing.misses,
                  "late_applied": self.late,
                  "latency_p50_ns": int(np.percentile(lat, 50)),
                  "latency_p99_ns": int(np.percentile(lat, 99)),
                  "latency_p999_ns": int(np.percentile(lat, 99.9)),
                  "latency_max_ns": int(lat.max())}
        return [(ch.EVENTS, events.event(self.sim.t_ns, self.name, events.RUN_END, detail))]

    def sample(self) -> Out:
        """Take sample k: the sensor readings at t_k, as payloads. They were read already
        at the end of the last ``advance`` (the state at t_k is final then), so in realtime
        the sample goes out at its tick without the simulator's compute time."""
        self.k += 1
        self.t_k = self.sim.t_ns
        self._answered = False
        self._late_applied = False
        self._latency = None
        s = self._next if self._next is not None else self.sim.sample()
        self._next = None
        out: Out = [(ch.HALL, self._hall(self.t_k, self.k, s.hall_v)),
                    (ch.LASER, self._laser(self.t_k, self.k, s.laser_m))]
        if self.config.truth:
            p = s.pose.tolist() if type(s.pose) is np.ndarray else s.pose
            out.append((ch.TRUTH, self._truth(self.t_k, self.k, p[0], p[1], p[2], p[3], p[4],
                                              p[5], s.twist)))
        return out

    @property
    def answered(self) -> bool:
        """Whether the current sample has its command."""
        return self._answered

    def command(self, payload: bytes, latency_ns: int | None = None) -> Out:
        """A command/currents payload. ``latency_ns``: measured time from the answered
        sample to the command's arrival (realtime); None in lockstep, where it arrives at the
        modelled delay d.

        The D/A outputs whatever was written last: a realtime command that answers the
        previous sample and arrives during this one (a deadline miss) is applied when it
        arrives, unless this sample's own command came first."""
        msg = self._currents(payload)
        seq = int(msg[1])
        late = latency_ns is not None and seq == self.k - 1 and not self._answered \
            and not self._late_applied
        if (seq != self.k or self._answered) and not late:
            return []  # older still, or a duplicate: superseded
        values = msg[2]  # floats, checked without numpy (per sample: numpy costs more here)
        if len(values) != 9 or not all(map(math.isfinite, values)):
            return [(ch.EVENTS, events.event(self.t_k, self.name, events.FAULT,
                                             {"reason": "non-finite command", "seq": seq}))]
        cur = np.array(values, dtype=float)
        out: Out = []
        if self.safe:
            self.safe = False
            out.append((ch.EVENTS, events.event(self.t_k, self.name, "resumed", {"seq": seq})))
        if late:
            assert latency_ns is not None
            at = self.t_k + max(0, int(latency_ns) - self.period_ns)
            self._late_applied = True
            self.late += 1
            self.last_command_ns = at
            self.sim.command(cur, at)
            return out
        lat = self.delay_ns if latency_ns is None else int(latency_ns)
        if lat >= self.period_ns:
            return out  # arrived after t_k+1: a miss (applied by the late path next sample)
        self._answered = True
        self._latency = lat
        self.last_command_ns = self.t_k + lat
        self.sim.command(cur, self.t_k + lat)
        return out

    def advance(self) -> Out:
        """Integrate to t_k+1; returns status and event payloads due at this sample."""
        out: Out = []
        self.timing.record(self._latency if self._answered else None)
        t_next = self.t_k + self.period_ns
        last = self.last_command_ns if self.last_command_ns is not None else 0
        if not self.safe and not self._answered and t_next - last >= self.config.watchdog_ns:
            self.sim.safe_state()
            self.safe = True
            out.append((ch.EVENTS, events.event(
                t_next, self.name, events.SAFE_STATE,
                {"reason": "no command", "last_command_ns": self.last_command_ns,
                 "timeout_ns": self.config.watchdog_ns, "seq": self.k})))
        self.sim.step(t_next)
        self._next = self.sim.sample()
        if (self.k + 1) % self.config.status_every == 0:
            p50, p99, pmax = self.timing.take_window()
            out.append((ch.LOOP, self._loop(self.t_k, self._status_seq, self.timing.samples,
                                            self.timing.misses, p50, p99, pmax)))
            self._status_seq += 1
        return out


def experiment_detail(slot: Slot) -> dict[str, object]:
    e = slot.experiment
    return {"name": e.name, "index": slot.index, "duration_s": e.duration_s,
            "figures": list(e.figures), "paper_ref": e.paper_ref, "description": e.description,
            "start": list(e.start), "t0_ns": slot.t0_ns, "samples": slot.samples}
