"""The logger takes a batch from the bus whole and writes its block in one go
(``LoggerLogic.on_batch``): the recording holds what the same messages one by one would have
made, message for message (DESIGN.md section 3: no recording ever holds a batch)."""

from __future__ import annotations

from pathlib import Path

from positioner.datasets import channels as ch
from positioner.datasets.codec import codec, encode_json, pack_batch
from positioner.datasets.reader import Recording
from positioner.nodes.logger_logic import LoggerLogic

HALL, LASER = ch.key("sim0", ch.HALL), ch.key("sim0", ch.LASER)


def _hall(i: int) -> bytes:
    return codec("HallSample").pack(1_000_000 * i, i, [0.1 * i] * 6)


def _laser(i: int) -> bytes:
    return codec("LaserSample").pack(1_000_000 * i, i, [1e-3 * i] * 3)


def _records(path: Path) -> list[tuple[str, int, int, bytes]]:
    with Recording(path) as rec:
        return [(rec.channels[cid].topic, seq, log, data)
                for cid, seq, log, _pub, data in rec.records()]


def _write(path: Path, batched: bool) -> LoggerLogic:
    log = LoggerLogic(path, 5_000, {})
    for first in range(0, 40, 10):
        hall = [_hall(i) for i in range(first, first + 10)]
        laser = [_laser(i) for i in range(first, first + 10)]
        if batched:
            log.on_batch(HALL + "/batch", pack_batch(hall), recv_ns=7)
            log.on_batch(LASER + "/batch", pack_batch(laser), recv_ns=7)
        else:
            for m in hall:
                log.on_message(HALL, m, recv_ns=7)
            for m in laser:
                log.on_message(LASER, m, recv_ns=7)
    log.writer.close()
    return log


def test_a_batch_is_recorded_as_its_messages_one_by_one_would_be(tmp_path: Path) -> None:
    one = _write(tmp_path / "one.mcap", batched=False)
    block = _write(tmp_path / "block.mcap", batched=True)
    a, b = _records(tmp_path / "one.mcap"), _records(tmp_path / "block.mcap")
    assert len(a) == 80 and a == b  # topic, seq, log time (epoch + stamp), payload
    assert a[0][2] == 5_000 and a[-1][2] == 5_000 + 39_000_000
    assert one.received == block.received == 80
    assert one.last_stamp_ns == block.last_stamp_ns == 39_000_000
    assert one.writer.stats() == block.writer.stats()


def test_a_batch_of_mixed_or_unknown_layout_goes_message_by_message(tmp_path: Path) -> None:
    log = LoggerLogic(tmp_path / "x.mcap", 0, {})
    odd = [_hall(0), _hall(1), b"\x01\x02"]  # not of the layout: recorded as it came
    log.on_batch(HALL + "/batch", pack_batch(odd))
    log.on_batch(HALL + "/batch", b"\x0b\x00")  # not a batch: dropped
    log.on_batch(ch.key("sim0", "nowhere/x") + "/batch", pack_batch([_hall(2)]))
    log.on_batch(ch.key("sim0", ch.EVENTS) + "/batch", pack_batch([encode_json({"a": 1})]))
    log.writer.close()
    got = _records(tmp_path / "x.mcap")
    assert [d for t, *_, d in got if t == HALL] == odd
    assert [t for t, *_ in got].count(ch.key("sim0", ch.EVENTS)) == 1
    assert log.skipped == 2
