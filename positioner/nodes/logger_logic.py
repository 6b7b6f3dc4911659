"""Logic of the logger node: every message it receives goes into the run's MCAP file.

The topic is the key; the log time is the run's epoch plus the message's own ``stamp_ns``
(the source clock), so a lockstep run's timeline is the simulated one; the publish time is
when the logger received it. ``seq`` goes into the MCAP sequence field and the writer counts
gaps per channel. Chunks are flushed at least once a second (``RunWriter``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from positioner.catalog.finish import finish
from positioner.datasets import channels as ch
from positioner.datasets.codec import fixed_batch, stamp_seq, unpack_batch
from positioner.datasets.mcap_io import RunWriter
from positioner.datasets.seq_stats import SeqCounts

if TYPE_CHECKING:
    from positioner.analysis.report import Report

_I64 = 1 << 63


class LoggerLogic:
    name = "logger"

    def __init__(self, path: str | Path, epoch_ns: int, metadata: dict[str, dict[str, str]],
                 flush_interval_s: float = 1.0) -> None:
        self.writer = RunWriter(path, flush_interval_s=flush_interval_s)
        self.epoch_ns = int(epoch_ns)
        for name, data in metadata.items():
            self.writer.metadata(name, data)
        self._ids: dict[str, tuple[int, bool]] = {}
        self.received = 0
        self.skipped = 0
        self.last_stamp_ns = 0  # the newest source stamp written
        self.report_to: Path | None = None  # where close() leaves the report, if anywhere
        self.report: Report | None = None  # the finalised recording's, once closed
        self.catalog = True  # close() enters the recording in the catalog beside it

    def _entry(self, key: str) -> tuple[int, bool] | None:
        """The file's channel id of ``key`` and whether it is JSON (None: not a channel)."""
        entry = self._ids.get(key)
        if entry is None:
            channel = ch.channel_of(key)
            if channel is None:
                return None
            entry = self._ids[key] = (self.writer.channel(key, channel.message),
                                      channel.message.startswith("json:"))
        return entry

    def on_message(self, key: str, payload: bytes, recv_ns: int | None = None) -> None:
        entry = self._entry(key)
        if entry is None:
            self.skipped += 1
            return
        cid, is_json = entry
        if is_json:
            try:
                stamp = int(json.loads(payload).get("stamp_ns", 0))
            except (ValueError, AttributeError, TypeError):
                stamp = 0
            seq = 0
        else:
            try:
                stamp, seq = stamp_seq(payload)
            except ValueError:  # recorded as it came (the reader decodes or skips it)
                stamp, seq = 0, 0
        self.received += 1
        self.last_stamp_ns = max(self.last_stamp_ns, stamp)
        recv = time.time_ns() if recv_ns is None else recv_ns
        self.writer.write(cid, payload, self.epoch_ns + stamp, recv, seq)

    def on_batch(self, batch_key: str, payload: bytes, recv_ns: int | None = None) -> None:
        """A batch from the bus (``<channel key>/batch``), recorded as the messages in it, as
        they would have come one by one (no recording holds a batch): a batch of one fixed
        layout without unpacking it message by message (``codec.fixed_batch``: 1.8x less CPU
        than ``on_message`` of each), anything else through ``on_message``; a payload that
        is not a batch is skipped, as a subscriber that unpacks drops it."""
        key = ch.batched(batch_key)
        entry = self._entry(key) if key is not None else None
        if key is None or entry is None:
            self.skipped += 1
            return
        recv = time.time_ns() if recv_ns is None else recv_ns
        cid, is_json = entry
        messages = None if is_json else fixed_batch(payload)
        if messages is None:
            try:
                parts = unpack_batch(payload)
            except ValueError:
                self.skipped += 1
                return
            for part in parts:
                self.on_message(key, part, recv)
            return
        write, epoch = self.writer.write, self.epoch_ns
        for stamp, seq, data in messages:
            write(cid, data, epoch + stamp, recv, seq)
        self.received += len(messages)
        self.last_stamp_ns = max(self.last_stamp_ns, messages[-1][0], messages[0][0])

    def on_rows(self, key: str, rows: np.ndarray, stamps: np.ndarray, seqs: np.ndarray,
                recv_ns: int | None = None) -> None:
        """Many messages of one sample channel at once (the in-process runner's blocks)."""
        entry = self._entry(key)
        if entry is None:
            self.skipped += len(rows)
            return
        self.received += len(rows)
        if len(stamps):
            self.last_stamp_ns = max(self.last_stamp_ns, int(np.max(stamps)))
        recv = time.time_ns() if recv_ns is None else recv_ns
        self.writer.write_rows(entry[0], rows, self.epoch_ns + np.asarray(stamps), recv, seqs)

    def tick(self) -> None:
        self.writer.tick()

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.writer.metadata(name, data)

    def close(self) -> dict[str, SeqCounts]:
        """Finalise the recording (``catalog.finish``: measured into its metadata,
        catalogued); its report is then ``report`` (and in ``report_to``, if set)."""
        stats = self.writer.stats()
        self.writer.metadata("logger_stats", {t: json.dumps(s) for t, s in stats.items()})
        _, self.report = finish(self.writer, self.report_to, catalog=self.catalog)
        return stats
