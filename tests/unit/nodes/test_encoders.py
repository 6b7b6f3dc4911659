"""One encoder table for the sample channels (``nodes.encoders``, issue 15): a sample's
message packed alone (the Zenoh nodes) and a block's rows packed from arrays (the in-process
runner) are the same bytes, read from the same table."""

from __future__ import annotations

import numpy as np
import pytest

from positioner.control.controller import CONTROL_OUT, O_DEC
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec
from positioner.nodes.encoders import ENCODERS, SOURCE_CHANNELS, TABLE, Encoder, From

WIDTH = {"hall": 6, "laser": 3, "pose": 6, "twist": 6, "control": CONTROL_OUT}


def _block(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    arrays = {a: rng.normal(size=(n, w)) for a, w in WIDTH.items()}
    # the decoder's section and pitch counts: whole numbers, as the controller gives them
    arrays["control"][:, O_DEC + 6:O_DEC + 10] = rng.integers(-3, 8, size=(n, 4))
    return arrays


@pytest.mark.parametrize("channel", list(TABLE), ids=lambda c: c.suffix)
def test_a_samples_message_equals_its_row_of_the_block(channel: ch.Channel) -> None:
    enc = ENCODERS[channel]
    n = 64
    arrays = _block(n, 7)
    stamp = np.arange(n, dtype=np.int64) * 1_000_000 + 5
    seq = np.arange(n, dtype=np.int64) + 11
    rows = enc.rows(stamp, seq, arrays)
    assert rows.shape == (n, codec(channel.message).size)
    for i in range(n):
        as_arrays = enc.pack(int(stamp[i]), int(seq[i]), *(arrays[a][i] for a in enc.arrays))
        as_lists = enc.pack(int(stamp[i]), int(seq[i]),
                            *(arrays[a][i].tolist() for a in enc.arrays))
        assert as_arrays == as_lists == rows[i].tobytes()
    decoded = codec(channel.message).decode_rows(rows)
    np.testing.assert_array_equal(decoded["seq"], seq)
    for name, src in TABLE[channel].items():  # every field from where the table says
        values = decoded[name]
        width = values.shape[1] if values.ndim == 2 else None
        want = arrays[src.array][:, src.start:src.start + (width or 1)]
        np.testing.assert_array_equal(values.reshape(n, -1), want, err_msg=name)


def test_the_table_covers_every_sample_message_and_is_checked_against_it() -> None:
    assert set(TABLE) == {ch.HALL, ch.LASER, ch.TRUTH, ch.ESTIMATE, ch.SETPOINT, ch.WRENCH,
                          ch.CURRENTS}
    assert set(SOURCE_CHANNELS) < set(TABLE)
    assert ENCODERS[ch.TRUTH].arrays == ("pose", "twist")
    assert ENCODERS[ch.ESTIMATE].arrays == ("control",)
    bad = dict(TABLE[ch.HALL])
    TABLE[ch.HALL] = {"voltages": From("hall")}
    try:
        with pytest.raises(ValueError, match="encoder table of sensors/hall"):
            Encoder(ch.HALL)
    finally:
        TABLE[ch.HALL] = bad
