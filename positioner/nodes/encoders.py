"""One encoder table for the sample channels: per channel its message type and, per field,
which array of a sample its values come from (DESIGN.md section 3).

A sample's arrays are the source's readings (``hall`` 6 V, ``laser`` 3 m), the simulator's
truth (``pose``, ``twist``) and the controller's output (``control``, the layout of
``control.controller``: O_EST, O_SET, ...). Every sample message begins with stamp_ns and seq;
the table says where the rest comes from. ``Encoder.pack`` encodes one sample (the Zenoh
nodes), ``Encoder.rows`` a block of them from arrays of one row per sample (the in-process
runner): both read the same table, so they give the same bytes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from positioner.control.controller import O_CUR, O_DEC, O_EST, O_SET, O_WRENCH
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec
from positioner.datasets.schema import Field
from positioner.stage.limits import AXES

__all__ = ["ENCODERS", "SOURCE_CHANNELS", "Encoder", "From", "encoder"]


@dataclass(frozen=True)
class From:
    """Where a field's values are: ``array[start]`` for one value, ``array[start:start +
    count]`` for a doubles field of ``count`` values."""

    array: str
    start: int = 0


# the decoder's output inside the controller's (sensing.common: pose 6, section x, section y,
# pitch x, pitch y, residual)
_SECTION_X = O_DEC + 6

TABLE: dict[ch.Channel, dict[str, From]] = {
    ch.HALL: {"volts": From("hall")},
    ch.LASER: {"distances": From("laser")},
    ch.TRUTH: {**{a: From("pose", i) for i, a in enumerate(AXES)}, "twist": From("twist")},
    ch.CURRENTS: {"currents": From("control", O_CUR)},
    ch.ESTIMATE: {**{a: From("control", O_EST + i) for i, a in enumerate(AXES)},
                  "section_x": From("control", _SECTION_X),
                  "section_y": From("control", _SECTION_X + 1),
                  "pitch_x": From("control", _SECTION_X + 2),
                  "pitch_y": From("control", _SECTION_X + 3),
                  "residual": From("control", _SECTION_X + 4)},
    ch.SETPOINT: {a: From("control", O_SET + i) for i, a in enumerate(AXES)},
    ch.WRENCH: {"values": From("control", O_WRENCH)},
}
SOURCE_CHANNELS = (ch.HALL, ch.LASER, ch.TRUTH)  # the rest are the controller's


class Encoder:
    """The encoder of one channel (its row of ``TABLE``). ``arrays``: the arrays it reads, in
    the order ``pack(stamp_ns, seq, *arrays)`` takes them (one sample's: lists or 1-D
    arrays)."""

    def __init__(self, channel: ch.Channel) -> None:
        self.channel = channel
        self.codec = codec(channel.message)
        table = TABLE[channel]
        fields = [f for f in self.codec.spec.fields if f.name not in ("stamp_ns", "seq")]
        if [f.name for f in fields] != list(table):
            raise ValueError(f"encoder table of {channel.suffix}: fields {list(table)}, "
                             f"message {[f.name for f in fields]}")
        self.arrays = tuple(dict.fromkeys(src.array for src in table.values()))
        self.pack: Callable[..., bytes] = self._build_pack(table, fields)

    def _build_pack(self, table: dict[str, From], fields: list[Field]) -> Callable[..., bytes]:
        # Generated source, as the codec's own pack (codec.py): the message's values picked
        # by constant indices in one call cost about what a hand-written call does; a loop
        # over the fields cost ~1.5 us more per message.
        names = [f"a{i}" for i in range(len(self.arrays))]
        args = []
        for f in fields:
            src = table[f.name]
            a = names[self.arrays.index(src.array)]
            if f.kind == "doubles":
                args.append(f"{a}[{src.start}:{src.start + f.count}]")
            elif f.kind == "sfixed32":
                args.append(f"int({a}[{src.start}])")
            else:
                args.append(f"{a}[{src.start}]")
        code = (f"def pack(stamp_ns, seq, {', '.join(names)}):\n"
                f"    return _pack(stamp_ns, seq, {', '.join(args)})\n")
        env: dict[str, object] = {"_pack": self.codec.pack}
        exec(compile(code, f"<encoder {self.channel.suffix}>", "exec"), env)  # noqa: S102
        pack = env["pack"]
        assert callable(pack)
        pack.__doc__ = (f"One {self.codec.name} from one sample's arrays "
                        f"({', '.join(self.arrays)}; Python lists index fastest).")
        return pack

    def columns(self, stamp_ns: np.ndarray, seq: np.ndarray,
                arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The field columns of a block: ``arrays`` of one row per sample."""
        table = TABLE[self.channel]
        out: dict[str, np.ndarray] = {"stamp_ns": stamp_ns, "seq": seq}
        for f in self.codec.spec.fields:
            src = table.get(f.name)
            if src is None:
                continue
            a = arrays[src.array]
            out[f.name] = (a[:, src.start:src.start + f.count] if f.kind == "doubles"
                           else a[:, src.start])
        return out

    def rows(self, stamp_ns: np.ndarray, seq: np.ndarray,
             arrays: Mapping[str, np.ndarray]) -> np.ndarray:
        """A block's messages, (N, size) bytes: row i is ``pack`` of sample i."""
        return self.codec.pack_rows(self.columns(stamp_ns, seq, arrays))


ENCODERS: dict[ch.Channel, Encoder] = {c: Encoder(c) for c in TABLE}


def encoder(channel: ch.Channel) -> Encoder:
    return ENCODERS[channel]
