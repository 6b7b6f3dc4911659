"""The fast read path: message records of one fixed layout gathered into columns (DESIGN.md
section 3).

Given the record offsets of a channel's messages in a chunk's records (from its message
indexes), ``gather`` copies each record (header and payload) with numpy fancy indexing into an
(N, record size) byte matrix and reads its columns through one structured dtype straight into
rows of arrays the caller allocated at the channel's length -- no Python work per message;
payloads off the fixed layout go through ``Codec.decode_rows``.
"""

from __future__ import annotations

from functools import cache

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from positioner.datasets.codec import Codec
from positioner.datasets.mcap_records import MESSAGE_PREFIX, Opcode

# A message record: opcode, length, channel, sequence, log time, publish time, then the data.
MESSAGE_DTYPE = np.dtype([("op", "u1"), ("len", "<u8"), ("channel", "<u2"), ("seq", "<u4"),
                          ("log", "<u8"), ("pub", "<u8")])
assert MESSAGE_DTYPE.itemsize == MESSAGE_PREFIX


@cache
def record_dtype(cdc: Codec) -> np.dtype[np.void]:
    """A whole message record of ``cdc``'s fixed layout: the header fields (``_op``,
    ``_len``, ``_channel``, ``_seq``, ``_log``, ``_pub``) and then the payload's fields."""
    fields = {f"_{n}": (dt, off) for n, (dt, off, *_) in (MESSAGE_DTYPE.fields or {}).items()}
    fields.update({n: (dt, MESSAGE_PREFIX + off) for n, (dt, off, *_) in
                   (cdc.dtype.fields or {}).items()})
    return np.dtype({"names": list(fields), "formats": [f[0] for f in fields.values()],
                     "offsets": [f[1] for f in fields.values()],
                     "itemsize": MESSAGE_PREFIX + cdc.size})


def gather(raw: np.ndarray, offsets: np.ndarray, ids: set[int], cdc: Codec, where: str,
           names: tuple[str, ...], out: dict[str, np.ndarray], log: np.ndarray) -> list[int]:
    """Decode the message records at ``offsets`` of ``raw`` (a block's records as uint8) into
    the rows ``out`` (fields ``names``) and ``log`` (log times); returns the indices of
    payloads that do not decode (their rows are left as they are). Records that are not
    messages of the channels ``ids`` are a ValueError that begins with ``where``."""
    if offsets.max() + MESSAGE_PREFIX > len(raw):
        raise ValueError(f"{where}: message index points past the chunk")
    # records at arbitrary offsets: index the first axis of a sliding-window view, so numpy
    # copies N x width bytes without building an N x width index array. Header and
    # payload in one such copy where the chunk holds a whole payload after every record
    # start (so always but for a short last one), read through one structured dtype.
    width = MESSAGE_PREFIX + cdc.size
    whole = bool(offsets.max() + width <= len(raw))
    if whole:
        block = sliding_window_view(raw, width)[offsets]
        heads = block.reshape(-1).view(record_dtype(cdc))
        op, channel, length, times = (heads["_op"], heads["_channel"], heads["_len"],
                                      heads["_log"])
    else:
        heads = sliding_window_view(raw, MESSAGE_PREFIX)[offsets].reshape(-1).view(
            MESSAGE_DTYPE)
        op, channel, length, times = heads["op"], heads["channel"], heads["len"], heads["log"]
    ours = (channel == next(iter(ids))).all() if len(ids) == 1 else \
        np.isin(channel, list(ids)).all()
    if (op != Opcode.MESSAGE).any() or not ours:
        raise ValueError(f"{where}: message index does not match its records")
    sizes = length.astype(np.int64) - (MESSAGE_PREFIX - 9)
    if (offsets + MESSAGE_PREFIX + sizes > len(raw)).any():
        raise ValueError(f"{where}: message record overruns the chunk")
    log[:] = times
    bad: list[int] = []
    if whole and (sizes == cdc.size).all():  # (not whole: the last payload is short)
        rows = block[:, MESSAGE_PREFIX:]
        for name in names:
            out[name][:] = heads[name]
        # rows off the fixed layout (another serializer's encoding): decoded in full
        off = np.flatnonzero(cdc.off_layout(rows))
        if len(off):
            sub_bad: list[int] = []
            sub = cdc.decode_rows(rows[off], sub_bad)
            for name in names:
                out[name][off] = sub[name]
            bad.extend(int(off[j]) for j in sub_bad)
    else:
        dec = cdc.decode_many([raw[o + MESSAGE_PREFIX:o + MESSAGE_PREFIX + n].tobytes()
                               for o, n in zip(offsets.tolist(), sizes.tolist(), strict=True)],
                              bad)
        for name in names:
            out[name][:] = dec[name]
    return bad


__all__ = ["MESSAGE_DTYPE", "gather", "record_dtype"]
