"""Replay on the in-memory bus: order, selection, the command refusal, truncated files, and
the pacing on a fake clock (``positioner.nodes.replay``)."""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from positioner.bus.memory import MemoryBus, MemoryHub, _MemoryPublisher
from positioner.bus.protocol import (
    BusError,
    Message,
    Subscription,
)
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import codec, encode_json
from positioner.datasets.mcap_io import RunWriter
from positioner.datasets.reader import Recording
from positioner.nodes.replay import (
    ReplayError,
    ReplayOptions,
    TimingErrors,
    replay,
    run_replay,
    select,
)

RIG = "sim0"
MS = 1_000_000
EPOCH = 1_700_000_000 * 10**9  # log time = a run's epoch + stamp, as the logger writes it


def topic(c: ch.Channel, rig: str = RIG) -> str:
    return ch.key(rig, c)


def _hall(k: int) -> bytes:
    return codec("HallSample").pack(k * MS, k, [k + i / 10 for i in range(6)])


def _laser(k: int) -> bytes:
    return codec("LaserSample").pack(k * MS, k, [4e-3 + k * 1e-9] * 3)


def _currents(k: int) -> bytes:
    return codec("PhaseCurrents").pack(k * MS + MS // 5, k, [0.01 * k] * 9)


def _record(stamp_ns: int, name: str = "datasheet-sim0", rig: str = RIG) -> bytes:
    return encode_json({"version": 2, "rig": rig, "name": name, "stamp_ns": stamp_ns})


def write_run(path: Path, n: int = 300, block: int = 50, chunk_size: int = 4000,
              rig: str = RIG) -> list[tuple[str, int, bytes]]:
    """A small recording written as the in-process runner writes one: a block of ``block``
    samples per channel at a time, in chunks of ``chunk_size`` bytes -- so chunks split inside
    blocks and their time spans overlap. Returns what was written, (topic, log time,
    payload), in log-time order (file order among equal log times)."""
    written: list[tuple[int, int, str, bytes]] = []  # (log time, file position, topic, data)
    with RunWriter(path, fsync=False, chunk_size=chunk_size) as w:
        ids: dict[str, int] = {}

        def put(c: ch.Channel, stamp: int, data: bytes, seq: int = 0) -> None:
            t = topic(c, rig)
            if t not in ids:
                ids[t] = w.channel(t, c.message)
            w.write(ids[t], data, EPOCH + stamp, sequence=seq)
            written.append((EPOCH + stamp, len(written), t, data))

        w.metadata("run", {"experiment": "hold"})
        w.metadata("config", {"duration_s": str(n / 1000), "decoder": "quadrature"})
        put(ch.CALIBRATION, 0, _record(0))
        put(ch.EVENTS, 0, events.event(0, "source", events.Kind.EXPERIMENT_START, {"name": "hold"}))
        put(ch.EVENTS, 0, events.event(0, "controller", events.Kind.CALIBRATION_LOADED, {}))
        for k0 in range(0, n, block):
            ks = range(k0, min(n, k0 + block))
            for k in ks:
                put(ch.HALL, k * MS, _hall(k), k)
            for k in ks:
                put(ch.LASER, k * MS, _laser(k), k)
            for k in ks:
                put(ch.CURRENTS, k * MS + MS // 5, _currents(k), k)
        put(ch.EVENTS, n * MS, events.event(n * MS, "source", events.Kind.RUN_END, {}))
    written.sort(key=lambda r: (r[0], r[1]))
    return [(t, log, data) for log, _, t, data in written]


Run = tuple[Path, list[tuple[str, int, bytes]]]


@pytest.fixture
def run(tmp_path: Path) -> Run:
    path = tmp_path / "run.mcap"
    return path, write_run(path)


class FakeClock:
    """Monotonic ns that only ``sleep`` moves (plus ``stall``), so a replay's schedule is
    exact and a test can see each message's send time."""

    def __init__(self) -> None:
        self.t = 10**12

    def now(self) -> int:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += max(0, round(s * 1e9))


class TimedBus(MemoryBus):
    """The in-memory bus, noting the clock at every put (what a subscriber's arrival would
    be on a bus that takes no time)."""

    def __init__(self, clock: FakeClock, rig: str = RIG, hub: MemoryHub | None = None) -> None:
        super().__init__(rig, hub)
        self.clock = clock
        self.sent: list[tuple[int, str, bytes]] = []
        self.after_put: Callable[[], None] = lambda: None

    def publisher(self, channel: ch.Channel, *, block: bool = True) -> _TimedPublisher:
        inner = super().publisher(channel, block=block)
        return _TimedPublisher(inner.bus, inner.key, inner.encoding, inner.block)


class _TimedPublisher(_MemoryPublisher):
    def put(self, payload: bytes) -> None:
        bus = self.bus
        assert isinstance(bus, TimedBus)
        bus.sent.append((bus.clock.now(), self.key, payload))
        super().put(payload)
        bus.after_put()


def received(sub: Subscription) -> list[Message]:
    return sub.drain()


# ------------------------------------------------------------------------------- order


def test_overlapping_chunks_are_merged_into_log_time_order(run: Run) -> None:
    path, written = run
    with Recording(path) as rec:
        assert len(list(rec._chunks())) > 5, "the fixture must span several chunks"
        file_order = [r[2] for r in rec.records()]
        by_time = list(rec.records_by_time())
    assert file_order != sorted(file_order), "the fixture's chunks must be out of time order"
    assert [(rec.channels[c].topic, log, d) for c, _, log, _, d in by_time] == written


def test_replay_publishes_every_selected_message_in_log_time_order(run: Run) -> None:
    path, written = run
    clock = FakeClock()
    with Recording(path) as rec, TimedBus(clock) as bus:
        sub = bus.subscribe("**", capacity=10_000)
        stats = replay(rec, bus, select(rec.topics()), speed=None, clock=clock.now,
                       sleep=clock.sleep)
        got = [(m.key, m.payload) for m in received(sub)]
    want = [(t, d) for t, _, d in written if "/command/" not in t]
    assert got == want
    assert stats.counts == {"calibration": 1, "events": 3, "sensors/hall": 300,
                            "sensors/laser": 300}
    assert not stats.truncated and not stats.stopped


def test_replay_under_another_rig_keeps_the_payloads(run: Run) -> None:
    path, written = run
    clock = FakeClock()
    with Recording(path) as rec, MemoryBus("bench2") as bus:
        sub = bus.subscribe(ch.HALL, capacity=10_000)
        replay(rec, bus, select(rec.topics(), ["sensors/hall"]), speed=None, clock=clock.now,
               sleep=clock.sleep)
        msgs = received(sub)
    assert {m.key for m in msgs} == {"positioner/bench2/sensors/hall"}
    assert [m.payload for m in msgs] == [d for t, _, d in written if t.endswith("/hall")]


# ------------------------------------------------------------------------ the selection


def test_commands_are_refused_by_default_and_said_so() -> None:
    topics = [topic(c) for c in (ch.HALL, ch.CURRENTS, ch.WRENCH, ch.EVENTS)]
    sel = select(topics)
    assert {c.suffix for c in sel.channels.values()} == {"sensors/hall", "events"}
    assert sel.skipped_commands == ("command/currents", "command/wrench")


def test_commands_go_out_only_with_allow_commands(run: Run) -> None:
    path, _ = run
    clock = FakeClock()
    with Recording(path) as rec, MemoryBus() as bus:
        sub = bus.subscribe("command/**", capacity=10_000)
        replay(rec, bus, select(rec.topics()), speed=None, clock=clock.now, sleep=clock.sleep)
        assert received(sub) == [], "a command went out without --allow-commands"
        replay(rec, bus, select(rec.topics(), allow_commands=True), speed=None,
               clock=clock.now, sleep=clock.sleep)
        assert len(received(sub)) == 300


def test_topics_that_select_only_commands_are_an_error_without_allow_commands() -> None:
    topics = [topic(c) for c in (ch.HALL, ch.CURRENTS, ch.WRENCH)]
    with pytest.raises(ReplayError, match=r"only command channels .*--allow-commands"):
        select(topics, ["command/*"])
    assert set(select(topics, ["command/*"], allow_commands=True).channels) == {
        topic(ch.CURRENTS), topic(ch.WRENCH)}
    # a selection with some commands in it replays the rest and names what it left out
    sel = select(topics, ["command/currents,sensors/*"])
    assert set(sel.channels) == {topic(ch.HALL)} and sel.skipped_commands == (
        "command/currents",)
    with pytest.raises(ReplayError, match=r"the recording holds only command channels"):
        select([topic(ch.CURRENTS)])


def test_topics_are_fnmatch_patterns_repeatable_and_comma_separated() -> None:
    topics = [topic(c) for c in (ch.HALL, ch.LASER, ch.TRUTH, ch.EVENTS, ch.LOOP)]
    sel = select(topics, ["sensors/*", "events,status/loop"])
    assert {c.suffix for c in sel.channels.values()} == {
        "sensors/hall", "sensors/laser", "events", "status/loop"}
    with pytest.raises(ReplayError, match=r"sensorz/\* matches no channel .*sensors/hall"):
        select(topics, ["sensorz/*"])


def test_as_source_plays_the_sources_channels_and_the_calibration() -> None:
    topics = [topic(c) for c in ch.CHANNELS]
    sel = select(topics, as_source=True)
    assert {c.suffix for c in sel.channels.values()} == {
        "sensors/hall", "sensors/laser", "truth/pose", "events", "calibration"}
    with pytest.raises(ReplayError, match="--allow-commands"):
        select(topics, as_source=True, allow_commands=True)


def test_a_recording_of_two_rigs_or_of_none_is_refused() -> None:
    with pytest.raises(ReplayError, match="rigs a, b"):
        select([topic(ch.HALL, "a"), topic(ch.HALL, "b")])
    with pytest.raises(ReplayError, match="no channels under positioner"):
        select(["/foreign/topic"])


def test_as_source_leaves_out_the_other_nodes_events(run: Run) -> None:
    path, _ = run
    clock = FakeClock()
    with Recording(path) as rec, MemoryBus() as bus:
        sub = bus.subscribe(ch.EVENTS, capacity=100)
        stats = replay(rec, bus, select(rec.topics(), as_source=True), speed=None,
                       as_source=True, clock=clock.now, sleep=clock.sleep)
        evs = [json.loads(m.payload) for m in received(sub)]
    assert [(e["node"], e["type"]) for e in evs] == [
        ("source", events.Kind.EXPERIMENT_START), ("source", events.Kind.RUN_END)]
    assert stats.filtered == 1 and stats.counts["events"] == 2


# -------------------------------------------------------------------------- truncation


def test_a_truncated_recording_replays_up_to_its_last_complete_chunk(
        run: Run, tmp_path: Path) -> None:
    path, written = run
    cut = tmp_path / "cut.mcap.part"
    data = path.read_bytes()
    cut.write_bytes(data[:len(data) * 2 // 3])  # a file cut short in the middle of a chunk
    clock = FakeClock()
    with Recording(cut) as rec, MemoryBus() as bus:
        assert rec.truncated
        sub = bus.subscribe(ch.HALL, capacity=10_000)
        stats = replay(rec, bus, select(rec.topics()), speed=None, clock=clock.now,
                       sleep=clock.sleep)
        complete = rec.counts()[topic(ch.HALL)]
        hall = [m.payload for m in received(sub)]
    assert 0 < len(hall) == complete < 300
    assert hall == [d for t, _, d in written if t.endswith("/hall")][:len(hall)]
    assert stats.truncated
    assert f"truncated: replayed up to {stats.recorded_s:.2f} s" in stats.summary()


def test_a_file_that_is_not_mcap_is_refused_before_anything_is_sent(tmp_path: Path) -> None:
    bad = tmp_path / "notes.mcap"
    bad.write_text("not a recording\n")
    with pytest.raises(ValueError, match="not an MCAP file"):
        Recording(bad)


# ------------------------------------------------------------------------------ pacing


def test_speed_one_sends_each_message_at_its_recorded_time(run: Run) -> None:
    path, written = run
    clock = FakeClock()
    start = clock.t
    with Recording(path) as rec, TimedBus(clock) as bus:
        stats = replay(rec, bus, select(rec.topics()), speed=1.0, clock=clock.now,
                       sleep=clock.sleep, spin_ns=0)
    want = [log - written[0][1] for t, log, _ in written if "/command/" not in t]
    assert [t - start for t, _, _ in bus.sent] == want
    assert stats.timing.max_ns == 0
    assert stats.wall_s == pytest.approx(0.3)


def test_speed_two_takes_half_the_recorded_time(run: Run) -> None:
    path, _ = run
    clock = FakeClock()
    start = clock.t
    with Recording(path) as rec, TimedBus(clock) as bus:
        replay(rec, bus, select(rec.topics(), ["sensors/hall"]), speed=2.0, clock=clock.now,
               sleep=clock.sleep, spin_ns=0)
    sent = [t - start for t, _, _ in bus.sent]
    assert sent == [k * MS // 2 for k in range(300)]


def test_after_a_stall_the_replay_catches_up_and_keeps_its_length(run: Run) -> None:
    """A 30 ms whole-VM stall (DESIGN.md section 9) delays the messages due meanwhile, not
    every later one: the schedule is absolute."""
    path, _ = run
    clock = FakeClock()
    start = clock.t

    with Recording(path) as rec, TimedBus(clock) as bus:

        def stall() -> None:
            if len(bus.sent) == 100:
                clock.t += 30 * MS

        bus.after_put = stall
        stats = replay(rec, bus, select(rec.topics(), ["sensors/hall"]), speed=1.0,
                       clock=clock.now, sleep=clock.sleep, spin_ns=0)
    sent = [t - start for t, _, _ in bus.sent]
    assert sent[100] == 99 * MS + 30 * MS  # due at 100 ms: late by the stall's remainder
    assert sent[130:] == [k * MS for k in range(130, 300)]  # back on schedule
    # on time to within the histogram's first 10 us bin
    assert stats.timing.max_ns == 29 * MS and stats.timing.quantile_ns(0.5) == 10_000


def test_max_sends_without_sleeping(run: Run) -> None:
    path, _ = run
    clock = FakeClock()
    start = clock.t
    with Recording(path) as rec, TimedBus(clock) as bus:
        stats = replay(rec, bus, select(rec.topics()), speed=None, clock=clock.now,
                       sleep=clock.sleep)
    assert clock.t == start and stats.messages == 604
    assert "messages/s" in stats.summary() and "timing error" not in stats.summary()


@pytest.mark.parametrize("speed", [0.0, -1.0])
def test_a_speed_that_is_not_positive_is_refused(run: Run, speed: float) -> None:
    path, _ = run
    with Recording(path) as rec, MemoryBus() as bus:
        sub = bus.subscribe("**")
        with pytest.raises(ReplayError, match="must be > 0"):
            replay(rec, bus, select(rec.topics()), speed=speed)
        assert received(sub) == []


def test_stop_ends_the_replay_between_messages(run: Run) -> None:
    path, _ = run
    clock = FakeClock()
    with Recording(path) as rec, TimedBus(clock) as bus:
        stats = replay(rec, bus, select(rec.topics()), speed=None, clock=clock.now,
                       sleep=clock.sleep, stop=lambda: len(bus.sent) >= 10)
    assert stats.stopped and stats.messages == 10 and "stopped at" in stats.summary()


def test_timing_quantiles_come_from_the_histogram() -> None:
    t = TimingErrors()
    for late_us in [0] * 98 + [500, 3000]:
        t.add(late_us * 1000)
    assert t.quantile_ns(0.5) == 10_000  # the first bin's upper edge, 10 us
    assert t.quantile_ns(0.99) == 510_000
    assert t.max_ns == 3_000_000 and t.quantile_ns(1.0) == 3_000_000


# ------------------------------------------------------------------- around the replay


def _opt(**kw: object) -> ReplayOptions:
    return ReplayOptions(**{"speed": None, "settle_s": 0.0, "flush_s": 0.0, **kw})  # type: ignore[arg-type]


def test_run_replay_waits_for_nodes_and_holds_the_replay_token(run: Run) -> None:
    path, _ = run
    hub = MemoryHub()
    with Recording(path) as rec, MemoryBus(RIG, hub) as bus, MemoryBus(RIG, hub) as logger:
        with pytest.raises(BusError, match="logger did not come up"):
            run_replay(rec, bus, select(rec.topics()), _opt(wait_for=("logger",),
                                                             wait_timeout_s=0.05))
        sub = logger.subscribe("**", capacity=10_000)
        assert received(sub) == [], "nothing may go out before the awaited node is up"
        token = logger.token("logger")
        alive: list[set[str]] = []
        stats = run_replay(rec, bus, select(rec.topics()), _opt(wait_for=("logger",)),
                           progress=lambda *_: alive.append(logger.alive_nodes()))
        token.close()
        assert len(received(sub)) == stats.messages == 604
        assert alive and all("replay" in a for a in alive)
        assert "replay" not in logger.alive_nodes()


def test_run_replay_lingers_for_the_awaited_nodes_to_finish(run: Run) -> None:
    """With its own router replay must not go before a logger has written what it got: it
    waits for the --wait-for nodes to leave, and says so when one does not."""
    path, _ = run
    hub = MemoryHub()
    notes: list[str] = []
    with Recording(path) as rec, MemoryBus(RIG, hub) as bus, MemoryBus(RIG, hub) as other:
        tokens = {"logger": other.token("logger"), "monitor": other.token("monitor")}
        sel = select(rec.topics())
        t0 = time.monotonic()
        run_replay(rec, bus, sel, _opt(wait_for=("logger",), linger_s=0.2),
                   progress=lambda *_: tokens["logger"].close())
        assert time.monotonic() - t0 < 0.2 and notes == []  # the logger left: no wait
        run_replay(rec, bus, sel, _opt(wait_for=("monitor",), linger_s=0.2), note=notes.append)
        assert time.monotonic() - t0 >= 0.2
        assert notes == ["monitor still running 0.2 s after the last message; closing anyway"]


def test_as_source_answers_calibration_queries_with_the_recorded_record(run: Run) -> None:
    path, _ = run
    hub = MemoryHub()
    with Recording(path) as rec, MemoryBus(RIG, hub) as bus, MemoryBus(RIG, hub) as ctl:
        answers: list[bytes | None] = []
        run_replay(rec, bus, select(rec.topics(), as_source=True), _opt(as_source=True),
                   progress=lambda *_: answers.append(ctl.query(ch.CALIBRATION)))
        assert answers and answers[0] == _record(0)
        assert ctl.query(ch.CALIBRATION) is None, "still served after the replay ended"


def test_as_source_under_another_rig_does_not_serve_a_record_of_the_recorded_rig(
        run: Run) -> None:
    path, _ = run
    notes: list[str] = []
    hub = MemoryHub()
    with Recording(path) as rec, MemoryBus("rig2", hub) as bus, MemoryBus("rig2", hub) as ctl:
        records = ctl.subscribe(ch.CALIBRATION)
        answers: list[bytes | None] = []
        stats = run_replay(rec, bus, select(rec.topics(), as_source=True), _opt(as_source=True),
                           progress=lambda *_: answers.append(ctl.query(ch.CALIBRATION)),
                           note=notes.append)
        assert received(records) == [] and "calibration" not in stats.counts
    assert answers and answers[0] is None
    assert notes and "for rig 'sim0', not 'rig2'" in notes[0]


def test_golden_recording_replays_in_order(tmp_path: Path) -> None:
    """The committed golden file (tests/data) replays to the messages it holds, time-ordered."""
    golden = Path(__file__).parents[2] / "data" / "golden-small.mcap"
    copy = tmp_path / "golden.mcap"
    shutil.copy(golden, copy)
    clock = FakeClock()
    with Recording(copy) as rec, MemoryBus(select(rec.topics()).rig) as bus:
        sub = bus.subscribe("**", capacity=10_000)
        sel = select(rec.topics(), allow_commands=True)
        replay(rec, bus, sel, speed=None, clock=clock.now, sleep=clock.sleep)
        want = sorted(((log, i, t, d) for i, (t, log, d) in enumerate(rec.messages())
                       if t in sel.channels), key=lambda r: (r[0], r[1]))
        assert [(m.key, m.payload) for m in received(sub)] == [(t, d) for _, _, t, d in want]
