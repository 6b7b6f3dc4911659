"""The monitor's logic on the in-memory bus: what a colleague sees of a run (issue 9)."""

from __future__ import annotations

import numpy as np

from positioner.bus.liveliness import Liveliness
from positioner.bus.memory import MemoryBus, MemoryHub
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import codec, encode_json
from positioner.nodes.monitor import SCHEMA, Monitor, MonitorState


def _pose(name: str, stamp: int, seq: int, pose: list[float]) -> bytes:
    c = codec(name)
    extra = {"TruthPose": {"twist": [0.0] * 6},
             "EstimatePose": {"section_x": 0, "section_y": 0, "pitch_x": 0, "pitch_y": 0,
                              "residual": 0.0}}.get(name, {})
    return c.pack(stamp, seq, *pose, *extra.values())


def test_snapshot_names_pose_setpoint_and_both_errors() -> None:
    st = MonitorState("sim0")
    st.feed("truth/pose", _pose("TruthPose", 5_000_000, 5, [10e-6, 0, 0, 0, 0, 1e-3]))
    st.feed("estimate/pose", _pose("EstimatePose", 5_000_000, 5, [12e-6, 0, 0, 0, 0, 1e-3]))
    st.feed("setpoint/pose", _pose("SetpointPose", 5_000_000, 5, [20e-6, 0, 0, 0, 0, 0]))
    snap = st.snapshot()
    assert snap["schema"] == SCHEMA and snap["pose_from"] == "truth/pose"
    assert snap["pose"]["x_um"] == 10.0 and snap["pose"]["psi_urad"] == 1000.0
    assert snap["error"]["x_um"] == 8.0  # setpoint - estimate: the loop's tracking error
    assert snap["decoder_error"]["x_um"] == 2.0  # estimate - truth
    assert snap["stamp_ns"] == 5_000_000 and snap["received"]["truth/pose"] == 1


def test_without_truth_the_pose_is_the_estimate_and_bad_payloads_are_counted() -> None:
    st = MonitorState("rig1")
    st.feed("estimate/pose", _pose("EstimatePose", 1, 1, [1e-6, 2e-6, 0, 0, 0, 0]))
    st.feed("estimate/pose", b"\x00garbage")
    st.feed("estimate/pose", _pose("EstimatePose", 2, 2, [np.nan, 0, 0, 0, 0, 0]))
    st.feed("events", b"not json")
    snap = st.snapshot()
    assert snap["pose_from"] == "estimate/pose" and snap["pose"]["y_um"] == 2.0
    assert snap["decoder_error"] is None and snap["undecodable"] == 3


def test_events_set_the_experiment_and_the_calibration_in_use() -> None:
    st = MonitorState("sim0")
    st.feed("events", events.event(0, "source", events.Kind.EXPERIMENT_START,
                                   {"name": "step-x", "duration_s": 8.0}))
    st.feed("events", events.event(0, "controller", events.Kind.CALIBRATION_LOADED,
                                   {"name": "sim0-20261216", "decoder": "quadrature"}))
    snap = st.snapshot()
    assert snap["experiment"]["name"] == "step-x" and snap["experiment"]["state"] == "running"
    assert snap["calibration"] == {"name": "sim0-20261216", "decoder": "quadrature",
                                   "in_use": True}
    st.feed("calibration", encode_json({"name": "sim0-newer", "rig": "sim0"}))
    st.feed("events", events.event(8, "source", events.Kind.EXPERIMENT_END, {"name": "step-x"}))
    snap = st.snapshot()
    assert snap["calibration"]["published"] == "sim0-newer"  # taken at the next experiment
    assert snap["experiment"]["state"] == "ended" and len(snap["events"]) == 3


def test_loop_status_and_liveliness() -> None:
    st = MonitorState("sim0")
    st.feed("status/loop", codec("LoopStatus").pack(1, 1, 1000, 5, 300_000, 900_000, 1_200_000))
    hub = MemoryHub()
    with MemoryBus("sim0", hub) as watcher, MemoryBus("sim0", hub) as nodes:
        live = Liveliness(watcher)
        nodes.token("controller")
        source = nodes.token("source")
        assert live.poll() == ["controller", "source"]
        source.close()  # its token leaves
        assert live.poll() == [] and live.seen == {"controller", "source"}
        st.node(live.alive)
        live.close()
    snap = st.snapshot()
    assert snap["nodes"] == ["controller"]
    assert snap["loop"]["latency_p99_us"] == 900.0 and snap["loop"]["miss_fraction"] == 0.005


def test_monitor_on_a_bus_asks_a_late_joiner_what_it_missed() -> None:
    """A monitor that joins mid-run queries the calibration and the running experiment, then
    follows samples; it keeps only the newest (a ring), never backing up a publisher."""
    hub = MemoryHub()
    with MemoryBus("sim0", hub) as node, MemoryBus("sim0", hub) as watcher:
        node.serve(ch.CALIBRATION, lambda: encode_json({"name": "fit-1", "rig": "sim0"}))
        node.serve(ch.EXPERIMENT, lambda: events.event(0, "source", events.Kind.EXPERIMENT_START,
                                                       {"name": "hold"}))
        node.token("source")
        mon = Monitor(watcher, ring=8).start()
        try:
            pub = node.publisher(ch.TRUTH)
            for k in range(100):  # more than the ring holds: the oldest go, nothing blocks
                pub.put(_pose("TruthPose", k * 1_000_000, k, [k * 1e-6, 0, 0, 0, 0, 0]))
            assert mon.wait_for(lambda s: s["pose"] is not None
                                and s["pose"]["x_um"] == 99.0, 2.0)
            snap = mon.snapshot()
            assert snap["experiment"]["name"] == "hold"
            assert snap["calibration"]["name"] == "fit-1"
            assert "source" in snap["nodes"]
        finally:
            mon.close()
