"""What a realtime node measures of its machine before sample 0 (nodes/realtime.py)."""

from __future__ import annotations

import time

from positioner.nodes import realtime as rt


def test_wakeup_overshoot_is_ordered_and_each_sleep_is_at_least_asked_for() -> None:
    t0 = time.monotonic_ns()
    w = rt.wakeup_overshoot(n=40, sleep_ns=200_000)
    wall = time.monotonic_ns() - t0
    assert w["wakeup_sleeps"] == 40
    assert 0 <= w["wakeup_p50_ns"] <= w["wakeup_p99_ns"] <= w["wakeup_max_ns"]
    # a sleep never returns early (time.sleep), so the n sleeps took at least n times each
    assert wall >= 40 * 200_000
    assert w["wakeup_max_ns"] <= wall


def test_wakeup_warning_only_past_what_the_1_khz_loop_can_take() -> None:
    ok = {"wakeup_p50_ns": 30_000, "wakeup_p99_ns": rt.WAKEUP_WARN_NS, "wakeup_max_ns": 900_000,
          "wakeup_sleeps": 400}
    assert rt.wakeup_warning(ok) is None
    slow = ok | {"wakeup_p99_ns": 1_762_324, "wakeup_max_ns": 3_984_034}
    text = rt.wakeup_warning(slow)
    assert text is not None and "\n" not in text
    assert "1762 us late at p99" in text and "max 4.0 ms" in text and "400 sleeps" in text
    # the controller's realtime event, or an older recording's, says nothing of it
    assert rt.wakeup_warning({"granted": "pinned to CPU 0"}) is None
    assert rt.wakeup_warning(slow | {"wakeup_p99_ns": "fast"}) is None
