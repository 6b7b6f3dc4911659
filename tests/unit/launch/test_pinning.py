"""The launcher takes the CPU the loop does not use while a run lasts, and gives its process
its CPUs back after (a caller's other work, e.g. a test session or a benchmark, keeps them)."""

from __future__ import annotations

import os

import pytest

from positioner.launch.launcher import _other_cpu
from positioner.nodes import realtime as rt

TWO_CPUS = hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) >= 2 \
    and rt.OTHER_CPU in os.sched_getaffinity(0)


@pytest.mark.skipif(not TWO_CPUS, reason="needs CPUs 0 and 1 and sched_setaffinity")
def test_the_launcher_takes_the_other_cpu_and_gives_it_back() -> None:
    had = os.sched_getaffinity(0)
    with _other_cpu(True):
        assert os.sched_getaffinity(0) == {rt.OTHER_CPU}
    assert os.sched_getaffinity(0) == had
    with pytest.raises(RuntimeError), _other_cpu(True):
        raise RuntimeError("a run that fails")
    assert os.sched_getaffinity(0) == had  # also when the run raised
    with _other_cpu(False):
        assert os.sched_getaffinity(0) == had  # launch.pin = false: left as it is
