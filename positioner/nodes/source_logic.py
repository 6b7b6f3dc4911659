"""Logic of the source node: a rig (``nodes.rig.RigIO``: the simulator or a lab's DAQ) on the
sample clock, with the D/A timing, the command watchdog and the loop-timing statistics. The
node shell only moves bytes.

Per sample k (t_k = k T): ``sample()`` reads the sensors and returns the payloads;
``command()`` takes the controller's answer; ``advance()`` lets the rig run to t_k+1 with
the command applied at its arrival (t_k + d in lockstep, the measured arrival in realtime).
A sample with no command before t_k+1 is a deadline miss: the D/A holds the last command.
When no command has been applied for ``watchdog_ns`` the currents drop to zero (safe state:
the platen settles on its air bearings) and a ``safe_state`` event is raised.

``run_block`` runs a block of samples with the controller in the loop (the in-process runner):
on the simulator in one compiled call, on any other rig sample by sample through the same
methods.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from positioner.control.controller import COMMAND, CONTROL_OUT, O_CUR, PositionController
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import codec
from positioner.nodes.encoders import ENCODERS
from positioner.nodes.lockstep import (
    BAD_COMMAND,
    L_LAST_COMMAND,
    L_SAFE,
    RESUMED,
    SAFE_ENTERED,
    new_loop_state,
    watchdog_due,
)
from positioner.nodes.loop_timing import LoopTiming
from positioner.nodes.rig import Placing, Reading, RigIO
from positioner.nodes.sim_rig import SimRig
from positioner.run.schedule import Slot
from positioner.stage.params import NOMINAL, RigParams


@dataclass(frozen=True)
class SourceConfig:
    truth: bool = True  # publish the rig's truth/pose, when it has one (a simulator)
    watchdog_ns: int = 20_000_000  # 20 ms without a command -> safe state (issue 3)
    status_every: int = 100  # samples between status/loop messages (10 Hz at 1 kHz)


@dataclass
class Block:
    """A block of samples run by ``SourceLogic.run_block``: per sample its stamp, seq,
    readings, true pose and twist (None without truth), the controller's output (left as it
    was where the controller had halted) and status, the flags of ``lockstep``; and the event
    and status payloads the source would have sent."""

    stamp: np.ndarray
    seq: np.ndarray
    hall: np.ndarray
    laser: np.ndarray
    pose: np.ndarray | None
    twist: np.ndarray | None
    ctl: np.ndarray
    status: np.ndarray
    flags: np.ndarray
    out: ch.Out

    @classmethod
    def empty(cls, k0: int, n: int, truth: bool) -> Block:
        """The rows of samples k0 .. k0 + n - 1, to be filled."""
        return cls(np.empty(n, dtype=np.int64), np.arange(k0, k0 + n), np.empty((n, 6)),
                   np.empty((n, 3)), np.empty((n, 6)) if truth else None,
                   np.empty((n, 6)) if truth else None, np.empty((n, CONTROL_OUT)),
                   np.empty(n, dtype=np.int64), np.zeros(n, dtype=np.int64), [])

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays the encoder table reads (``nodes.encoders``)."""
        out = {"hall": self.hall, "laser": self.laser, "control": self.ctl}
        if self.pose is not None and self.twist is not None:
            out |= {"pose": self.pose, "twist": self.twist}
        return out


class SourceLogic:
    name = "source"

    def __init__(self, rig: RigIO, config: SourceConfig, design: RigParams = NOMINAL) -> None:
        self.rig = rig
        self.config = config
        self.truth = config.truth and rig.truth
        self.period_ns = int(round(design.sample_period_s * 1e9))
        self.delay_ns = int(round(design.command_delay_s * 1e9))  # lockstep's modelled d
        self.k = -1  # seq of the last sample taken
        self.t_k = 0
        self.t_ns = 0  # the rig's time: the next sample's stamp once advanced
        self.loop = new_loop_state()  # safe, last command's arrival (``nodes.lockstep``)
        self.timing = LoopTiming()
        self._answered = True
        self._late_applied = False
        self.late = 0  # realtime commands applied after their deadline
        self._latency: int | None = None
        self._hall = ENCODERS[ch.HALL].pack
        self._laser = ENCODERS[ch.LASER].pack
        self._truth = ENCODERS[ch.TRUTH].pack
        self._loop = codec("LoopStatus").pack
        self._currents = codec("PhaseCurrents").values  # (stamp_ns, seq, currents)
        self._status_seq = 0

    def begin(self, slot: Slot) -> ch.Out:
        """Start an experiment of the schedule at the slot's first stamp: after the first one
        the currents drop over the pause, and a rig that can place the platen
        (``rig.Placing``: the simulator) starts it at rest at its start pose; announce it."""
        if slot.index:
            rig = self.rig
            rig.safe_state()
            if isinstance(rig, Placing):
                rig.place(np.asarray(slot.experiment.start, dtype=float), slot.t0_ns)
            else:
                rig.advance(slot.t0_ns)
            self.t_ns = slot.t0_ns
            self.loop[L_LAST_COMMAND] = -1
        return [(ch.EVENTS, events.event(slot.t0_ns, self.name, events.Kind.EXPERIMENT_START,
                                         experiment_detail(slot)))]

    def end(self, slot: Slot) -> ch.Out:
        return [(ch.EVENTS, events.event(self.t_ns, self.name, events.Kind.EXPERIMENT_END,
                                         experiment_detail(slot)))]

    def finish(self, published: events.Counts | None = None,
               received: events.Counts | None = None,
               extra: events.Detail | None = None) -> ch.Out:
        """The last message of a run: loop timing over the whole run, what the source
        ``published`` per channel (this event included) and ``received`` (commands), and
        ``extra`` (the node's: what publishing and the loop's link cost)."""
        t = self.timing
        detail: dict[str, object] = {
            "samples": t.samples, "misses": t.misses, "late_applied": self.late,
            "latency_p50_ns": t.percentile_ns(50), "latency_p99_ns": t.percentile_ns(99),
            "latency_p999_ns": t.percentile_ns(99.9), "latency_max_ns": t.max_ns}
        if published is not None:
            detail["published"] = published.snapshot(plus_event=True)
        if received is not None:
            detail["received"] = received.snapshot()
        detail.update(extra or {})
        return [(ch.EVENTS, events.event(self.t_ns, self.name, events.Kind.RUN_END, detail))]

    def stop(self, reason: str) -> ch.Out:
        """The run stops before its end (a signal, the launcher or the router gone): the
        currents drop to zero (safe state, unless the watchdog got there first) and the
        events say why."""
        out = self._safe_now("stopped")
        out.append((ch.EVENTS, events.event(self.t_ns, self.name, events.Kind.STOPPED,
                                            {"reason": reason, "seq": self.k})))
        return out

    def controller_lost(self) -> ch.Out:
        """The controller's end of the loop link closed (its process ended): the currents
        drop now, not a watchdog period later."""
        return self._safe_now("controller gone")

    def _safe_now(self, reason: str) -> ch.Out:
        """Drop the currents (unless the stage is safe already) and say why."""
        if self.safe:
            return []
        last = int(self.loop[L_LAST_COMMAND])
        self.rig.safe_state()
        self.loop[L_SAFE] = 1
        return [(ch.EVENTS, events.safe_state(self.t_ns, self.name, reason, last, self.k))]

    def _take(self) -> Reading:
        """Sample k: its readings at t_k."""
        self.k += 1
        self.t_k = self.t_ns
        self._answered = False
        self._late_applied = False
        self._latency = None
        return self.rig.read(self.k, self.t_k)

    def sample(self) -> ch.Out:
        """Take sample k: the sensor readings at t_k, as payloads (Hall and laser first: the
        controller's; then the truth, when published)."""
        r = self._take()
        out: ch.Out = [(ch.HALL, self._hall(self.t_k, self.k, r.hall_v)),
                       (ch.LASER, self._laser(self.t_k, self.k, r.laser_m))]
        if self.truth and r.pose is not None and r.twist is not None:
            out.append((ch.TRUTH, self._truth(self.t_k, self.k, r.pose.tolist(), r.twist)))
        return out

    @property
    def answered(self) -> bool:
        """Whether the current sample has its command."""
        return self._answered

    def command(self, payload: bytes, latency_ns: int | None = None) -> ch.Out:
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
            return [(ch.EVENTS, events.event(self.t_k, self.name, events.Kind.FAULT,
                                             {"reason": "non-finite command", "seq": seq}))]
        return self._apply(np.array(values, dtype=float), seq, late, latency_ns)

    def _apply(self, cur: np.ndarray, seq: int, late: bool, latency_ns: int | None) -> ch.Out:
        """Nine finite currents answering sample ``seq`` to the rig, at their arrival."""
        out: ch.Out = []
        loop = self.loop
        if loop[L_SAFE]:
            loop[L_SAFE] = 0
            out.append((ch.EVENTS, events.resumed(self.t_k, self.name, seq)))
        if late:
            assert latency_ns is not None
            self._late_applied = True
            self.late += 1
            at = self.t_k + max(0, int(latency_ns) - self.period_ns)
            self.rig.write(cur, at)
            loop[L_LAST_COMMAND] = at
            return out
        lat = self.delay_ns if latency_ns is None else int(latency_ns)
        if lat >= self.period_ns:
            return out  # arrived after t_k+1: a miss (applied by the late path next sample)
        self._answered = True
        self._latency = lat
        self.rig.write(cur, self.t_k + lat)
        loop[L_LAST_COMMAND] = self.t_k + lat
        return out

    def advance(self) -> ch.Out:
        """Run the rig to t_k+1: the watchdog (no command applied for ``watchdog_ns``: safe
        state), then the rig's time; returns status and event payloads due at this sample."""
        out: ch.Out = []
        self.timing.record(self._latency if self._answered else None)
        loop, t_next = self.loop, self.t_k + self.period_ns
        last = int(loop[L_LAST_COMMAND])
        if watchdog_due(int(loop[L_SAFE]), self._answered, t_next, last,
                        self.config.watchdog_ns):
            self.rig.safe_state()
            loop[L_SAFE] = 1
            out.append((ch.EVENTS, events.safe_state(t_next, self.name, "no command", last,
                                                     self.k, self.config.watchdog_ns)))
        self.rig.advance(t_next)
        self.t_ns = t_next
        if (self.k + 1) % self.config.status_every == 0:
            p50, p99, pmax = self.timing.take_window()
            out.append((ch.LOOP, self._loop(self.t_k, self._status_seq, self.timing.samples,
                                            self.timing.misses, p50, p99, pmax)))
            self._status_seq += 1
        return out

    def run_block(self, ctl: PositionController, n: int) -> Block:
        """``n`` samples of lockstep with the controller in the loop, answering every sample
        at t_k + d: on the simulator in one compiled call (``SimRig.closed_loop``), on any
        other rig sample by sample (``sample``, ``command`` and ``advance`` on arrays)."""
        if isinstance(self.rig, SimRig):
            return self._compiled_block(self.rig, ctl, n)
        b = Block.empty(self.k + 1, n, self.truth)
        for i in range(n):
            r = self._take()
            b.stamp[i] = self.t_k
            b.hall[i], b.laser[i] = r.hall_v, r.laser_m
            if b.pose is not None and b.twist is not None:
                b.pose[i], b.twist[i] = r.pose, r.twist
            status = ctl.step_status(self.t_k * 1e-9, r.hall_v, r.laser_m)
            b.status[i] = status
            b.ctl[i] = ctl.out
            if status == COMMAND:
                cur = ctl.out[O_CUR:O_CUR + 9]
                if np.isfinite(cur).all():
                    if self.loop[L_SAFE]:
                        b.flags[i] |= RESUMED
                    b.out.extend(self._apply(cur.copy(), self.k, False, None))
                else:
                    b.flags[i] |= BAD_COMMAND
            safe = self.loop[L_SAFE]
            b.out.extend(self.advance())
            if self.loop[L_SAFE] and not safe:
                b.flags[i] |= SAFE_ENTERED
        return b

    def _compiled_block(self, rig: SimRig, ctl: PositionController, n: int) -> Block:
        b = Block.empty(self.k + 1, n, True)
        assert b.pose is not None and b.twist is not None
        last = int(self.loop[L_LAST_COMMAND])  # the arrival of the last command applied
        rig.closed_loop(ctl, self.loop, self.period_ns, self.delay_ns, self.config.watchdog_ns,
                        b.stamp, b.hall, b.laser, b.pose, b.twist, b.ctl, b.status, b.flags)
        # what sample, command and advance report along the way
        answered = (b.status == COMMAND) & (b.flags & BAD_COMMAND == 0)
        for i in np.flatnonzero(b.flags & (RESUMED | SAFE_ENTERED)):
            k, t = int(b.seq[i]), int(b.stamp[i])
            if b.flags[i] & RESUMED:
                b.out.append((ch.EVENTS, events.resumed(t, self.name, k)))
            if b.flags[i] & SAFE_ENTERED:
                before = np.flatnonzero(answered[:i])
                at = int(b.stamp[before[-1]]) + self.delay_ns if before.size else last
                b.out.append((ch.EVENTS, events.safe_state(
                    t + self.period_ns, self.name, "no command", at, k,
                    self.config.watchdog_ns)))
        for j, samples, misses, p50, p99, pmax in self.timing.record_block(
                np.where(answered, self.delay_ns, -1), self.config.status_every):
            b.out.append((ch.LOOP, self._loop(int(b.stamp[j]), self._status_seq, samples,
                                              misses, p50, p99, pmax)))
            self._status_seq += 1
        self.k += n
        self.t_k = int(b.stamp[-1])
        self.t_ns = self.t_k + self.period_ns
        if not self.truth:
            b.pose = b.twist = None
        return b

    @property
    def safe(self) -> bool:
        """Whether the stage is in its safe state (currents dropped by the watchdog)."""
        return bool(self.loop[L_SAFE])


def experiment_detail(slot: Slot) -> dict[str, object]:
    e = slot.experiment
    return {"name": e.name, "index": slot.index, "duration_s": e.duration_s,
            "figures": list(e.figures), "paper_ref": e.paper_ref, "description": e.description,
            "start": list(e.start), "t0_ns": slot.t0_ns, "samples": slot.samples}
