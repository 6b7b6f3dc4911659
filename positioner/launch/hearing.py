"""What the launcher hears of a run on the bus (where it is, the experiments done, the fits,
the source's run_end, what to warn of), its view of the router, and what it says itself when
a node is lost."""

from __future__ import annotations

import contextlib
from collections.abc import Callable

from positioner.bus.liveliness import ROUTER_WAIT_S, RouterPresence
from positioner.bus.protocol import Bus, BusError, Message
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import codec
from positioner.launch.processes import LaunchError
from positioner.nodes import realtime as rt


class RunClock:
    """Where the run is, as the launcher hears it: the experiment running and the source
    clock (from ``status/loop``, 10 Hz), to stamp and name what it reports."""

    def __init__(self) -> None:
        self.stamp_ns = 0
        self.experiment = ""
        self._status = codec("LoopStatus").values

    def on_event(self, e: events.Json) -> None:
        self.stamp_ns = max(self.stamp_ns, int(e.get("stamp_ns", 0) or 0))
        if e.get("type") == events.Kind.EXPERIMENT_START:
            d = e.get("detail")
            self.experiment = str(d.get("name", "")) if isinstance(d, dict) else ""
        elif e.get("type") == events.Kind.EXPERIMENT_END:
            self.experiment = ""

    def on_status(self, payload: bytes) -> None:
        try:
            self.stamp_ns = max(self.stamp_ns, int(self._status(payload)[0]))
        except ValueError:
            pass

    def during(self) -> str:
        at = f" at {self.stamp_ns * 1e-9:.1f} s" if self.stamp_ns else ""
        return f"{at} of {self.experiment}" if self.experiment and at else at


class RouterWatch:
    """The launcher's session and its router: a stretch without it is a warning of the run
    (the recording has a gap there); longer than ``ROUTER_WAIT_S`` it stops the run."""

    def __init__(self, bus: Bus, endpoint: str) -> None:
        self.router, self.endpoint = RouterPresence(bus), endpoint

    def look(self, warnings: list[str], clock: RunClock) -> None:
        away = self.router.look()
        if away is not None:
            warnings.append(f"the router at {self.endpoint} was away for {away:.1f} s"
                            f"{clock.during()}: the recording's seq gaps say what it missed")
        elif self.router.away_for() > ROUTER_WAIT_S:
            raise LaunchError(f"the router at {self.endpoint} went away{clock.during()} "
                              f"and did not come back within {ROUTER_WAIT_S:g} s")


def node_lost(bus: Bus, clock: RunClock, node: str, what: str) -> None:
    """Say on the bus that a node is lost (the logger records it, unless it is the one), and
    count it, as the nodes count what they publish."""
    detail = {"node": node, "what": what, "experiment": clock.experiment,
              "action": "stopping the run"}
    published = events.Counts()
    with contextlib.suppress(BusError):  # best effort: the run is being stopped anyway
        bus.put(ch.EVENTS, events.event(clock.stamp_ns, "launcher", events.Kind.NODE_LOST, detail))
        published.add(ch.EVENTS.suffix)
        bus.put(ch.EVENTS, events.node_counts(clock.stamp_ns, "launcher", published,
                                              events.Counts()))


class Hearing:
    """What the launcher hears of the run on ``events`` and ``status/loop``: where it is
    (``clock``), the experiments done, the fits, the source's run_end, and what to warn of."""

    def __init__(self, on_event: Callable[[events.Json], None] | None) -> None:
        self.on_event = on_event
        self.clock = RunClock()
        self.sim_done = 0.0
        self.loop: events.Json = {}  # the source's run_end detail
        self.calibrations: list[events.Json] = []
        self.warnings: list[str] = []

    def take(self, msgs: list[Message]) -> None:
        for m in msgs:
            e = events.decode(m.payload)
            if e is None:
                continue
            self.clock.on_event(e)
            if self.on_event is not None:
                self.on_event(e)
            kind, detail = e.get("type"), events.detail_of(e)
            if kind == events.Kind.REALTIME and (slow := rt.wakeup_warning(detail)) is not None:
                self.warnings.append(slow)  # beside the run's misses, which it explains
            elif kind in (events.Kind.CALIBRATION_FITTED, events.Kind.CALIBRATION_FAILED):
                self.calibrations.append(e)
            elif kind == events.Kind.EXPERIMENT_END:
                self.sim_done += float(detail.get("duration_s", 0.0))
            elif kind == events.Kind.RUN_END:
                self.loop = dict(detail)
