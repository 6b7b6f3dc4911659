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

from positioner.control.controller import COMMAND, CONTROL_OUT, PositionController
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import codec
from positioner.nodes.lockstep import BAD_COMMAND, RESUMED, SAFE_ENTERED, closed_loop
from positioner.run.schedule import Slot
from positioner.stage.params import RigParams
from positioner.stage.simulator import LAST_COMMAND, SAFE, Sample, StageSimulator, sim_advance


@dataclass(frozen=True)
class SourceConfig:
    seed: int = 0
    truth: bool = True
    watchdog_ns: int = 20_000_000  # 20 ms without a command -> safe state (issue 3)
    status_every: int = 100  # samples between status/loop messages (10 Hz at 1 kHz)


# the run's latencies, as a histogram: constant memory over any run length (a list of every
# sample's grew the source by ~9 MiB a minute in realtime); 1 us bins up to 20 ms, longer
# ones in the last bin, the maximum kept exactly
LATENCY_BIN_NS = 1_000
LATENCY_BINS = 20_000


class LoopTiming:
    """Sample-to-command latency and deadline misses; windowed percentiles, and the whole
    run's from a histogram of 1 us bins."""

    def __init__(self) -> None:
        self.samples = 0
        self.misses = 0
        self.window: list[int] = []
        self._hist = np.zeros(LATENCY_BINS, dtype=np.int64)  # answered latencies
        self.max_ns = 0

    def record(self, latency_ns: int | None) -> None:
        self.samples += 1
        if latency_ns is None:
            self.misses += 1
        else:
            self.window.append(latency_ns)
            self._hist[min(max(latency_ns, 0) // LATENCY_BIN_NS, LATENCY_BINS - 1)] += 1
            self.max_ns = max(self.max_ns, latency_ns)

    def record_block(self, latencies: np.ndarray, every: int) -> list[tuple[int, int, int, int,
                                                                           int, int]]:
        """``record`` of a block of samples at once (latency -1: a miss). Returns, for each
        status window that closes in the block (every ``every`` samples since the start), its
        index in the block, the samples and misses so far and its p50, p99 and max."""
        out = []
        lat = np.asarray(latencies, dtype=np.int64)
        answered = lat[lat >= 0]
        if answered.size:  # the run's histogram, once for the whole block
            self._hist += np.bincount(np.minimum(answered // LATENCY_BIN_NS, LATENCY_BINS - 1),
                                      minlength=LATENCY_BINS)
            self.max_ns = max(self.max_ns, int(answered.max()))
        start = 0
        while start < lat.size:
            stop = min(lat.size, start + every - self.samples % every)
            part = lat[start:stop]
            got = part[part >= 0]
            self.samples += part.size
            self.misses += int(part.size - got.size)
            self.window.extend(got.tolist())
            if self.samples % every == 0:
                out.append((stop - 1, self.samples, self.misses, *self.take_window()))
            start = stop
        return out

    def percentile_ns(self, q: float) -> int:
        """The run's q-th percentile of the answered latencies, to the bin (its lower edge,
        never above the maximum); 0 when none was answered."""
        cum = np.cumsum(self._hist)
        n = int(cum[-1])
        if n == 0:
            return 0
        rank = max(1, math.ceil(q / 100.0 * n))
        return min(int(np.searchsorted(cum, rank)) * LATENCY_BIN_NS, self.max_ns)

    def take_window(self) -> tuple[int, int, int]:
        w = np.array(self.window or [0], dtype=np.int64)
        self.window = []
        if w.min() == w.max():  # lockstep: every latency the modelled delay
            return int(w[0]), int(w[0]), int(w[0])
        return (int(np.percentile(w, 50)), int(np.percentile(w, 99)), int(w.max()))


@dataclass
class Block:
    """A block of samples run in one compiled call (``SimSource.run_block``): per sample its
    stamp, seq, readings, true pose and twist, the controller's output and status, the flags
    of ``lockstep``; and the status and event payloads the source would have sent."""

    stamp: np.ndarray
    seq: np.ndarray
    hall: np.ndarray
    laser: np.ndarray
    pose: np.ndarray
    twist: np.ndarray
    ctl: np.ndarray
    status: np.ndarray
    flags: np.ndarray
    out: ch.Out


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
        self._hall = codec("HallSample").pack
        self._laser = codec("LaserSample").pack
        self._truth = codec("TruthPose").pack
        self._loop = codec("LoopStatus").pack
        self._currents = codec("PhaseCurrents").values  # (stamp_ns, seq, currents)
        self._status_seq = 0
        self._next: Sample | None = None  # readings at the next t_k, taken after advance()

    def begin(self, slot: Slot) -> ch.Out:
        """Start an experiment of the schedule: re-home the simulated stage to its start
        pose at the slot's first stamp (the rig would drive there; the simulation places
        it) and announce it."""
        sim = self.sim
        if slot.index:
            sim.safe_state()
            sim.t_ns = slot.t0_ns
            sim.q = np.asarray(slot.experiment.start, dtype=float).copy()
            sim.dq = np.zeros(6)
            sim.si[LAST_COMMAND] = -1
            self._next = None
        return [(ch.EVENTS, events.event(slot.t0_ns, self.name, events.Kind.EXPERIMENT_START,
                                         experiment_detail(slot)))]

    def end(self, slot: Slot) -> ch.Out:
        return [(ch.EVENTS, events.event(self.sim.t_ns, self.name, events.Kind.EXPERIMENT_END,
                                         experiment_detail(slot)))]

    def finish(self, published: events.Counts | None = None,
               received: events.Counts | None = None) -> ch.Out:
        """The last message of a run: loop timing over the whole run, and what the source
        ``published`` per channel (this event included) and ``received`` (commands)."""
        t = self.timing
        detail: dict[str, object] = {
            "samples": t.samples, "misses": t.misses, "late_applied": self.late,
            "latency_p50_ns": t.percentile_ns(50), "latency_p99_ns": t.percentile_ns(99),
            "latency_p999_ns": t.percentile_ns(99.9), "latency_max_ns": t.max_ns}
        if published is not None:
            detail["published"] = published.snapshot(plus_event=True)
        if received is not None:
            detail["received"] = received.snapshot()
        return [(ch.EVENTS, events.event(self.sim.t_ns, self.name, events.Kind.RUN_END, detail))]

    def stop(self, reason: str) -> ch.Out:
        """The run stops before its end (a signal, the launcher or the router gone): the
        currents drop to zero (safe state, unless the watchdog got there first) and the
        events say why."""
        out: ch.Out = []
        if not self.safe:
            last = int(self.sim.si[LAST_COMMAND])
            self.sim.safe_state()
            self.sim.si[SAFE] = 1
            out.append((ch.EVENTS, events.event(
                self.sim.t_ns, self.name, events.Kind.SAFE_STATE,
                {"reason": "stopped", "last_command_ns": last if last >= 0 else None,
                 "seq": self.k})))
        out.append((ch.EVENTS, events.event(self.sim.t_ns, self.name, events.Kind.STOPPED,
                                            {"reason": reason, "seq": self.k})))
        return out

    def sample(self) -> ch.Out:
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
        out: ch.Out = [(ch.HALL, self._hall(self.t_k, self.k, s.hall_v)),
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
        cur = np.array(values, dtype=float)
        out: ch.Out = []
        if self.sim.si[SAFE]:
            self.sim.si[SAFE] = 0
            out.append((ch.EVENTS, events.resumed(self.t_k, self.name, seq)))
        if late:
            assert latency_ns is not None
            self._late_applied = True
            self.late += 1
            self.sim.command(cur, self.t_k + max(0, int(latency_ns) - self.period_ns))
            return out
        lat = self.delay_ns if latency_ns is None else int(latency_ns)
        if lat >= self.period_ns:
            return out  # arrived after t_k+1: a miss (applied by the late path next sample)
        self._answered = True
        self._latency = lat
        self.sim.command(cur, self.t_k + lat)
        return out

    def advance(self) -> ch.Out:
        """Integrate to t_k+1 (``stage.simulator.advance``: the watchdog, the plant, the
        airflow); returns status and event payloads due at this sample."""
        out: ch.Out = []
        self.timing.record(self._latency if self._answered else None)
        sim = self.sim
        last = int(sim.si[LAST_COMMAND])
        if sim_advance(sim.sf, sim.si, sim.tf, sim.ti, self.t_k, self.period_ns,
                       self._answered, self.config.watchdog_ns, sim.noise.normal("airflow", 6)):
            out.append((ch.EVENTS, events.event(
                self.t_k + self.period_ns, self.name, events.Kind.SAFE_STATE,
                {"reason": "no command", "last_command_ns": last if last >= 0 else None,
                 "timeout_ns": self.config.watchdog_ns, "seq": self.k})))
        self._next = sim.sample()
        if (self.k + 1) % self.config.status_every == 0:
            p50, p99, pmax = self.timing.take_window()
            out.append((ch.LOOP, self._loop(self.t_k, self._status_seq, self.timing.samples,
                                            self.timing.misses, p50, p99, pmax)))
            self._status_seq += 1
        return out

    def run_block(self, ctl: PositionController, n: int) -> Block:
        """``n`` samples of lockstep with the controller in the loop, in one compiled call
        (``lockstep.closed_loop``): the same sample, command and advance as ``sample``,
        ``command`` and ``advance`` with a controller that answers every sample at t_k + d."""
        sim, noise = self.sim, self.sim.noise
        first = self._next if self._next is not None else sim.sample()
        hall, laser = first.hall_v.copy(), first.laser_m.copy()
        noise_read = np.empty((n, 15))
        noise_read[:, 0:6] = noise.normal("hall.field", 6 * n).reshape(n, 6)
        noise_read[:, 6:12] = noise.normal("hall.electronics", 6 * n).reshape(n, 6)
        noise_read[:, 12:15] = noise.normal("laser", 3 * n).reshape(n, 3)
        noise_air = noise.normal("airflow", 6 * n).reshape(n, 6)
        b = Block(np.empty(n, dtype=np.int64), np.arange(self.k + 1, self.k + 1 + n),
                  np.empty((n, 6)), np.empty((n, 3)), np.empty((n, 6)), np.empty((n, 6)),
                  np.empty((n, CONTROL_OUT)), np.empty(n, dtype=np.int64),
                  np.empty(n, dtype=np.int64), [])
        last = int(sim.si[LAST_COMMAND])  # the arrival of the last command applied
        closed_loop(n, sim.sf, sim.si, sim.tf, sim.ti, ctl.buf, ctl.index, ctl.state,
                    ctl.knots, ctl.table, ctl.t0_s, self.period_ns, self.delay_ns,
                    self.config.watchdog_ns, hall, laser, noise_read, noise_air, b.stamp,
                    b.hall, b.laser, b.pose, b.twist, b.ctl, b.status, b.flags)
        # what sample, command and advance report along the way
        answered = (b.status == COMMAND) & (b.flags & BAD_COMMAND == 0)
        for i in np.flatnonzero(b.flags & (RESUMED | SAFE_ENTERED)):
            k, t = int(b.seq[i]), int(b.stamp[i])
            if b.flags[i] & RESUMED:
                b.out.append((ch.EVENTS, events.resumed(t, self.name, k)))
            if b.flags[i] & SAFE_ENTERED:
                before = np.flatnonzero(answered[:i])
                at = int(b.stamp[before[-1]]) + self.delay_ns if before.size else last
                b.out.append((ch.EVENTS, events.event(
                    t + self.period_ns, self.name, events.Kind.SAFE_STATE,
                    {"reason": "no command", "last_command_ns": at if at >= 0 else None,
                     "timeout_ns": self.config.watchdog_ns, "seq": k})))
        for i, samples, misses, p50, p99, pmax in self.timing.record_block(
                np.where(answered, self.delay_ns, -1), self.config.status_every):
            b.out.append((ch.LOOP, self._loop(int(b.stamp[i]), self._status_seq, samples,
                                              misses, p50, p99, pmax)))
            self._status_seq += 1
        self.k += n
        self.t_k = int(b.stamp[-1])
        self._next = Sample(sim.t, hall, laser, sim.q, sim.dq)
        return b

    @property
    def safe(self) -> bool:
        """Whether the stage is in its safe state (currents dropped by the watchdog)."""
        return bool(self.sim.si[SAFE])


def experiment_detail(slot: Slot) -> dict[str, object]:
    e = slot.experiment
    return {"name": e.name, "index": slot.index, "duration_s": e.duration_s,
            "figures": list(e.figures), "paper_ref": e.paper_ref, "description": e.description,
            "start": list(e.start), "t0_ns": slot.t0_ns, "samples": slot.samples}
