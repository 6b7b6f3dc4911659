"""Replay: a recording's channels back onto the bus at the recorded timing (DESIGN.md section 1).

One piece past 400 lines: the selection, the read-ahead, the pacing and their statistics
serve one loop (``replay``) and its node (``run_replay``); each part says why it is so below.

A controller, calibrator, monitor or logger then runs on recorded data as it would on a live
rig. What replay does, and why:

- Messages go out in log-time order (``Recording.records_by_time``: a chunk window at a time,
  since an in-process run writes a block of samples per channel and its chunks overlap in
  time), each at ``first + (log_time - first_log_time) / speed`` on the monotonic clock. The
  schedule is absolute: after a stall (whole-VM stalls of ~30 ms happen here) the late
  messages go at once and the replay is back on time, so its length stays the recording's.
  ``speed=None`` sends as fast as the bus takes them; every publisher is BLOCK (lossless), so
  a logger behind it loses nothing and the replay slows to its pace instead.
- ``command/**`` is skipped unless asked for: a replayed command would move a real stage that
  listens on the same rig.
- ``as_source`` plays the source node only (its sensors, truth and events, plus the
  calibration a controller decodes with, also answered as a queryable the way the calibrator
  does), so a live controller -- ``positioner node controller --experiment E --duration D``
  with the recorded run's experiment, since it finds a sample's trajectory from its stamp and
  its own schedule -- answers every replayed sample with ``command/currents`` and stops at
  the recorded ``run_end``. The loop is open: the recorded samples are what the stage did
  under the recorded controller's commands, so the new commands cannot change them (closing
  the loop needs the simulator; ``positioner run``), and the recorded source's watchdog and
  safe states are the recorded controller's, not the live one's.

The pacing takes its clock and sleep as arguments, so tests run it on the in-memory bus with
a fake clock; ``run_replay`` adds what a process around it needs (a liveliness token, waiting
for the nodes that must see the first message, waiting for them to finish at the end).
"""

from __future__ import annotations

import dataclasses
import fnmatch
import gc
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

from positioner.bus.liveliness import Liveliness
from positioner.bus.protocol import Bus
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.reader import Recording

COMMAND_GROUP = "command/"
# what the source node publishes, with the calibrator's record: a live controller needs these
AS_SOURCE = (ch.HALL, ch.LASER, ch.TRUTH, ch.EVENTS, ch.CALIBRATION)
SOURCE_NODE = "source"
_HIST_BIN_NS = 10_000  # timing error histogram: 10 us bins up to 1 s, then one overflow bin
_HIST_BINS = 100_000
_PROGRESS_EVERY_NS = 100_000_000
_READ_BATCH = 256  # records handed from the reading thread to the pacing one at a time
_READ_AHEAD = 64  # batches read ahead at most (~16 k records)
# No spin before a message by default (DESIGN.md section 9: block, don't spin, on two cores).
# Spinning the last 100 us took the send time's p50 from ~70 to 20-30 us on the in-memory
# bus, but over Zenoh with a subscriber (bench_replay.py, alternate runs, load ~2) the
# subscriber's p99 was 2.1-2.5 ms with it and 1.3-3.7 ms without: no gain for 10 % of a core.
_SPIN_NS = 0


class ReplayError(ValueError):
    """A replay that cannot start as asked (bad selection, rig, speed); nothing was sent."""


@dataclass(frozen=True)
class Selection:
    """What of a recording gets replayed: recorded topic -> channel, and what is left out."""

    rig: str  # the recording's rig
    channels: dict[str, ch.Channel]
    skipped_commands: tuple[str, ...] = ()  # suffixes of command channels left out
    unknown: tuple[str, ...] = ()  # topics outside the key space's table: never replayed


def recorded_rig(topics: Iterable[str]) -> str:
    """The one rig whose keys a recording holds (``positioner/<rig>/...`` topics)."""
    rigs = set()
    for t in topics:
        try:
            rigs.add(ch.split_key(t)[0])
        except ValueError:
            continue
    if not rigs:
        raise ReplayError("the recording holds no channels under positioner/<rig>/")
    if len(rigs) > 1:
        raise ReplayError(f"the recording holds channels of rigs {', '.join(sorted(rigs))}; "
                          "replay takes recordings of one rig")
    return rigs.pop()


def split_patterns(patterns: Iterable[str]) -> tuple[str, ...]:
    """``--topics`` values: repeatable, each a comma-separated list of patterns."""
    return tuple(p.strip().strip("/") for v in patterns for p in v.split(",") if p.strip())


def select(topics: Iterable[str], patterns: Iterable[str] = (), *, allow_commands: bool = False,
           as_source: bool = False) -> Selection:
    """The channels to replay: those of the recording matching any fnmatch ``patterns`` on
    their suffix (all when none), without ``command/**`` unless ``allow_commands``.

    An explicit selection that matches nothing, or only commands that are not allowed, is an
    error: replaying nothing is never what was meant.
    """
    topics = sorted(topics)
    pats = split_patterns(patterns)
    rig = recorded_rig(topics)
    if as_source and allow_commands:
        raise ReplayError("--as-source replays the source's channels; the commands come from "
                          "the live controller (drop --allow-commands)")
    known: dict[str, ch.Channel] = {}
    unknown = []
    for t in topics:
        try:
            t_rig, suffix = ch.split_key(t)
        except ValueError:
            unknown.append(t)
            continue
        channel = ch.BY_SUFFIX.get(suffix)
        if channel is None or t_rig != rig:
            unknown.append(t)
        else:
            known[t] = channel
    if as_source:
        known = {t: c for t, c in known.items() if c in AS_SOURCE}
    if pats:
        picked = {t: c for t, c in known.items()
                  if any(fnmatch.fnmatchcase(c.suffix, p) for p in pats)}
        if not picked:
            have = ", ".join(sorted(c.suffix for c in known.values())) or "none"
            raise ReplayError(f"--topics {','.join(pats)} matches no channel of the recording "
                              f"(channels{' a source publishes' if as_source else ''}: {have})")
    else:
        picked = known
    chosen = {t: c for t, c in picked.items()
              if allow_commands or not c.suffix.startswith(COMMAND_GROUP)}
    skipped = tuple(sorted(c.suffix for t, c in picked.items() if t not in chosen))
    if not chosen:
        what = f"--topics {','.join(pats)} selects" if pats else "the recording holds"
        raise ReplayError(f"{what} only command channels ({', '.join(skipped)}); replaying "
                          "commands needs --allow-commands")
    return Selection(rig, chosen, skipped, tuple(unknown))


class TimingErrors:
    """How late each message went out against its schedule, as a histogram (10 us bins): a
    long replay's figures without keeping one number per message."""

    def __init__(self) -> None:
        self.counts = [0] * (_HIST_BINS + 1)
        self.n = 0
        self.max_ns = 0

    def add(self, late_ns: int) -> None:
        late_ns = max(0, late_ns)
        self.counts[min(late_ns // _HIST_BIN_NS, _HIST_BINS)] += 1
        self.n += 1
        self.max_ns = max(self.max_ns, late_ns)

    def quantile_ns(self, q: float) -> int:
        """Upper edge of the bin holding quantile ``q`` (0 when nothing was timed)."""
        if not self.n:
            return 0
        want, seen = q * self.n, 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen >= want and c:
                return min((i + 1) * _HIST_BIN_NS, self.max_ns)
        return self.max_ns


@dataclass
class ReplayStats:
    """What a replay did: messages per channel suffix, recorded and wall spans, timing."""

    counts: dict[str, int] = field(default_factory=dict)
    first_log_ns: int | None = None
    last_log_ns: int | None = None
    wall_s: float = 0.0
    speed: float | None = 1.0
    timing: TimingErrors = field(default_factory=TimingErrors)
    truncated: bool = False  # the recording ended before its end (replayed up to there)
    stopped: bool = False  # stopped before the end (signal)
    filtered: int = 0  # events left out as not the source's (as_source)

    @property
    def messages(self) -> int:
        return sum(self.counts.values())

    @property
    def recorded_s(self) -> float:
        if self.first_log_ns is None or self.last_log_ns is None:
            return 0.0
        return (self.last_log_ns - self.first_log_ns) * 1e-9

    def summary(self) -> str:
        """The one line a user reads at the end."""
        per = ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items()))
        pace = "as fast as possible" if self.speed is None else f"speed {self.speed:g}"
        head = (f"replayed {self.messages} messages ({per or 'none'}) in {self.wall_s:.2f} s "
                f"(recorded {self.recorded_s:.2f} s, {pace})")
        if self.speed is None:
            rate = self.messages / self.wall_s if self.wall_s > 0 else 0.0
            head += f"; {rate:,.0f} messages/s"
        else:
            t = self.timing
            head += (f"; timing error p50 {t.quantile_ns(0.5) / 1e6:.2f} ms, p99 "
                     f"{t.quantile_ns(0.99) / 1e6:.2f} ms, max {t.max_ns / 1e6:.2f} ms")
        if self.truncated:
            head += (f"; the recording is truncated: replayed up to {self.recorded_s:.2f} s, "
                     "its last complete chunk")
        if self.stopped:
            head += f"; stopped at {self.recorded_s:.2f} s of the recording"
        return head


Progress = Callable[[int, int, float], None]  # (messages sent, messages in all, recorded s)


def replay(rec: Recording, bus: Bus, selection: Selection, *, speed: float | None = 1.0,
           as_source: bool = False, clock: Callable[[], int] = time.monotonic_ns,
           sleep: Callable[[float], None] = time.sleep, spin_ns: int = _SPIN_NS,
           progress: Progress | None = None, stop: Callable[[], bool] | None = None,
           on_calibration: Callable[[bytes], None] | None = None) -> ReplayStats:
    """Publish the selected channels of ``rec`` on ``bus`` (under ``bus.rig``), paced.

    ``clock`` is in ns; ``sleep`` in s. A wait sleeps until the message's time, or until
    ``spin_ns`` before it and spins through the rest (see ``_SPIN_NS``); tests on a fake
    clock keep ``spin_ns=0``.
    ``stop`` is looked at between messages; ``on_calibration`` sees every calibration
    payload as it goes out (``run_replay`` answers queries with the newest).
    """
    if speed is not None and not speed > 0:
        raise ReplayError(f"--speed {speed:g}: must be > 0")
    by_id = {cid: c for cid, c in rec.channels.items() if c.topic in selection.channels}
    pubs = {cid: bus.publisher(selection.channels[c.topic], block=True)
            for cid, c in by_id.items()}
    suffix = {cid: selection.channels[c.topic].suffix for cid, c in by_id.items()}
    events_ids = {cid for cid, s in suffix.items() if s == ch.EVENTS.suffix}
    calibration_ids = {cid for cid, s in suffix.items() if s == ch.CALIBRATION.suffix}
    counts = rec.counts()
    total = sum(counts.get(t, 0) for t in selection.channels)
    stats = ReplayStats(counts={s: 0 for s in suffix.values()}, speed=speed,
                        truncated=rec.truncated)
    sent = dict.fromkeys(pubs, 0)
    timing = stats.timing
    scale = 0.0 if speed is None else 1.0 / speed
    wall0 = log0 = 0
    next_progress = 0
    n = 0
    log = 0
    # Reading a chunk (decompress, index, sort: ~7 ms for 4 MiB) happens in a thread of its
    # own, and the cyclic GC is off meanwhile (a generation-2 collection over a chunk's
    # records took 28 ms here; a replay's objects hold no cycles): either stalled the pacing.
    reader = _ReadAhead(rec.records_by_time(list(selection.channels)))
    gc_was_on = gc.isenabled()
    gc.disable()
    try:
        for cid, _seq, log, _pub, data in reader:
            if stop is not None and stop():
                stats.stopped = True
                break
            if cid in events_ids and as_source and _node_of(data) != SOURCE_NODE:
                stats.filtered += 1
                continue
            if n == 0:
                wall0, log0 = clock(), log
                stats.first_log_ns = log
            elif speed is not None:
                target = wall0 + int((log - log0) * scale)
                now = clock()
                if now < target:
                    _wait_until(target, now, clock, sleep, spin_ns)
                    now = clock()
                timing.add(now - target)
            pubs[cid].put(data)
            if cid in calibration_ids and on_calibration is not None:
                on_calibration(data)
            sent[cid] += 1
            n += 1
            stats.last_log_ns = log
            if progress is not None and (n & 255) == 0:
                now = clock()
                if now >= next_progress:
                    next_progress = now + _PROGRESS_EVERY_NS
                    progress(n, total, (log - log0) * 1e-9)
    finally:
        reader.close()
        if gc_was_on:
            gc.enable()
        stats.wall_s = (clock() - wall0) * 1e-9 if n else 0.0
        for cid, k in sent.items():
            stats.counts[suffix[cid]] += k
    if progress is not None and n:
        progress(n, total, (log - log0) * 1e-9)
    return stats


_Record = tuple[int, int, int, int, bytes]  # what Recording.records_by_time yields


class _ReadAhead:
    """Records of an iterator read ahead in a daemon thread, in batches through a bounded
    queue; iterating re-raises the reader's error. ``close`` stops the reader."""

    def __init__(self, records: Iterator[tuple[int, int, int, int, bytes]]) -> None:
        self._q: queue.Queue[list[_Record] | BaseException | None] = queue.Queue(_READ_AHEAD)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, args=(records,), daemon=True,
                                        name="replay-read")
        self._thread.start()

    def _read(self, records: Iterator[tuple[int, int, int, int, bytes]]) -> None:
        try:
            batch: list[_Record] = []
            for r in records:
                batch.append(r)
                if len(batch) >= _READ_BATCH:
                    if not self._put(batch):
                        return
                    batch = []
            if batch:
                self._put(batch)
            self._put(None)
        except BaseException as e:  # noqa: BLE001 - handed to the consumer, raised there
            self._put(e)

    def _put(self, item: list[_Record] | BaseException | None) -> bool:
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def __iter__(self) -> Iterator[tuple[int, int, int, int, bytes]]:
        while True:
            item = self._q.get()
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            yield from item

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


def _wait_until(target: int, now: int, clock: Callable[[], int],
                sleep: Callable[[float], None], spin_ns: int) -> None:
    if target - now > spin_ns:
        sleep((target - now - spin_ns) * 1e-9)
    if spin_ns <= 0:
        return
    while clock() < target:
        sleep(0)  # releases the GIL each turn: zenoh's Python-side threads may run


def _node_of(event_payload: bytes) -> str | None:
    node = events.kind_of(event_payload)[1]
    return node or None


@dataclass(frozen=True)
class ReplayOptions:
    """How ``run_replay`` goes about it (what it replays is the ``Selection``)."""

    speed: float | None = 1.0  # None: as fast as possible
    as_source: bool = False
    wait_for: tuple[str, ...] = ()
    wait_timeout_s: float = 30.0
    # after the nodes are up: their subscriptions' routes reach this session (cf. the 0.3 s
    # the logger's system test waits after its token)
    settle_s: float = 0.3
    # after the last message: let the BLOCK queues empty before the session closes ...
    flush_s: float = 0.3
    # ... and wait this long at most for the --wait-for nodes to finish (a logger closes its
    # file 0.3 s after run_end, a controller stops at run_end); 0: do not wait
    linger_s: float = 0.0
    spin_ns: int = _SPIN_NS


def first_calibration(rec: Recording, selection: Selection) -> bytes | None:
    """The recording's first calibration payload (what the run's controller started with)."""
    topic = next((t for t, c in selection.channels.items() if c is ch.CALIBRATION), None)
    if topic is None:
        return None
    for _, _, data in rec.messages([topic]):
        return data
    return None


def record_rig(payload: bytes) -> object:
    """The ``rig`` a calibration payload names (None: none, or no JSON object)."""
    e = events.decode(payload)
    return None if e is None else e.get("rig")


class _NewestRecord:
    """The newest calibration record replayed so far, answered to queries as the calibrator
    would (a controller asks once, at its start)."""

    def __init__(self, payload: bytes, rig: str) -> None:
        self.payload, self.rig = payload, rig

    def get(self) -> bytes | None:
        return self.payload

    def offer(self, payload: bytes) -> None:
        if record_rig(payload) == self.rig:
            self.payload = payload


def run_replay(rec: Recording, bus: Bus, selection: Selection, opt: ReplayOptions, *,
               progress: Progress | None = None, stop: Callable[[], bool] | None = None,
               note: Callable[[str], None] | None = None) -> ReplayStats:
    """A whole replay on ``bus``: token ``replay``, the calibration queryable when playing
    the source, wait for ``opt.wait_for``, the paced replay, then the end waits."""
    say = note or (lambda _text: None)
    token = bus.token("replay")
    serving = None
    watch = Liveliness(bus) if opt.wait_for else None
    on_calibration: Callable[[bytes], None] | None = None
    try:
        if opt.as_source:
            first = first_calibration(rec, selection)
            if first is not None and record_rig(first) != bus.rig:
                # a controller on this rig would refuse it (calibration_received: rejected)
                say(f"not replaying the calibration nor answering queries for it: the "
                    f"recorded record is for rig {record_rig(first)!r}, not {bus.rig!r}")
                selection = dataclasses.replace(selection, channels={
                    t: c for t, c in selection.channels.items() if c is not ch.CALIBRATION})
            elif first is not None:
                held = _NewestRecord(first, bus.rig)
                serving = bus.serve(ch.CALIBRATION, held.get)
                on_calibration = held.offer
        if watch is not None:
            watch.wait_up(set(opt.wait_for), opt.wait_timeout_s, stop=stop, what=" (--wait-for)")
            if opt.settle_s > 0:
                time.sleep(opt.settle_s)
        stats = replay(rec, bus, selection, speed=opt.speed, as_source=opt.as_source,
                       spin_ns=opt.spin_ns, progress=progress, stop=stop,
                       on_calibration=on_calibration)
        if opt.flush_s > 0:
            time.sleep(opt.flush_s)
        if watch is not None and opt.linger_s > 0 and not stats.stopped \
                and not watch.wait_gone(set(opt.wait_for), opt.linger_s, stop=stop) \
                and not (stop is not None and stop()):
            say(f"{', '.join(sorted(set(opt.wait_for) & watch.alive))} still running "
                f"{opt.linger_s:g} s after the last message; closing anyway")
        return stats
    finally:
        if watch is not None:
            watch.close()
        if serving is not None:
            serving.close()
        token.close()
