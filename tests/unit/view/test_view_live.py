"""The live view on the in-memory bus: its Rerun feed can stall without holding up the numbers
(issue 18: with live Rerun on, the view's data stalled; whatever Rerun does, the page's
numbers must keep up with the bus)."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from positioner.bus.memory import MemoryBus, MemoryHub
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec
from positioner.view import rerun_feed
from positioner.view.live import LiveView


def _truth(stamp_ns: int, seq: int, x_m: float) -> bytes:
    return codec("TruthPose").pack(stamp_ns, seq, x_m, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 6)


def test_a_stopped_rerun_child_costs_the_plots_not_the_numbers(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The feed's child is stopped (SIGSTOP) from the start, so it reads nothing: its pipe
    fills, then the feed's queue; the feed drops what comes next and the view's thread that
    streams to Rerun keeps its pace, the monitor keeps the page's numbers at the newest sample,
    and the view closes within bounds (it kills the stopped child)."""
    monkeypatch.setattr(rerun_feed, "QUEUE", 8)  # fills sooner
    hub = MemoryHub()
    with MemoryBus("sim0", hub) as node, MemoryBus("sim0", hub) as watcher:
        # a relay nobody listens on: the child is stopped before it could try to reach it
        view = LiveView(watcher, rerun_url="rerun+http://127.0.0.1:9/proxy", rate_hz=200.0)
        assert view.sink is not None and view.sink.pid is not None
        view.rerun_close_s = 1.0
        os.kill(view.sink.pid, signal.SIGSTOP)
        view.start()
        pub = node.publisher(ch.TRUTH)
        stop = threading.Event()
        sent = [0]

        def publish() -> None:  # faster than a run: 20 samples a millisecond or so
            k = 0
            while not stop.is_set():
                for _ in range(20):
                    k += 1
                    pub.put(_truth(k * 1_000_000, k, k * 1e-9))
                sent[0] = k
                time.sleep(0.001)

        th = threading.Thread(target=publish, daemon=True)
        th.start()
        try:
            deadline = time.monotonic() + 20.0
            while view.sink.dropped < 20 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert view.sink.dropped >= 20, (
                f"the feed dropped {view.sink.dropped}: its sends waited for the child")
            # the numbers follow the bus meanwhile: the newest stamp is a recent one
            for _ in range(5):
                newest = sent[0]
                snap = view.status()
                assert snap["stamp_ns"] is not None
                assert snap["stamp_ns"] >= (newest - 5000) * 1_000_000, (
                    f"the view shows sample {snap['stamp_ns'] // 1_000_000}, the bus is at "
                    f"{newest}")
                time.sleep(0.1)
            dropped = view.sink.dropped
            time.sleep(0.3)
            assert view.sink.dropped > dropped  # the streaming thread still runs, unblocked
            assert view.errors == 0
        finally:
            stop.set()
            th.join(2)
            closer = threading.Thread(target=view.close, daemon=True)
            closer.start()
            closer.join(5.0)
            if view.sink._proc.is_alive():  # never leave a stopped process behind
                view.sink._proc.kill()
        assert not closer.is_alive(), "close() waited on the stopped child"


@pytest.mark.parametrize("rerun", [False, True])
def test_without_rerun_the_view_decodes_only_the_newest_of_what_it_reads(rerun: bool) -> None:
    """50 truth samples wait in the monitor's ring before it starts reading: without Rerun
    (nothing streams the samples on) one read decodes the newest only and counts the others;
    a monitor that feeds Rerun (history) decodes every one. Both show the newest."""
    from positioner.nodes.monitor import Monitor

    hub = MemoryHub()
    with MemoryBus("sim0", hub) as node, MemoryBus("sim0", hub) as watcher:
        mon = Monitor(watcher, history=rerun) if rerun else LiveView(watcher).monitor
        pub = node.publisher(ch.TRUTH)
        for k in range(1, 51):
            pub.put(_truth(k * 1_000_000, k, k * 1e-6))
        mon.start()
        try:
            assert mon.wait_for(lambda s: s["received"].get(ch.TRUTH.suffix) == 50, 5.0)
            snap = mon.snapshot()
            assert snap["pose"]["x_um"] == 50.0 and snap["stamp_ns"] == 50_000_000
            decoded = mon.with_state(lambda st: len(st.history[ch.TRUTH.suffix]))
            assert decoded == (50 if rerun else 1)
            assert snap["undecodable"] == 0
        finally:
            mon.close()
