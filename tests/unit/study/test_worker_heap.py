"""A Dask nanny starts its workers with ``MALLOC_TRIM_THRESHOLD_=65536``; ``run_task`` undoes
what that costs a run (study.heap.glibc_heap_as_usual): counted in page faults, not timed."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

PROBE = """
import resource, sys
import numpy as np
from positioner.study.heap import glibc_heap_as_usual
if sys.argv[1] == "fix":
    assert glibc_heap_as_usual()
np.ones(1 << 17).sum()  # warm
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(300):
    np.ones(1 << 17).sum()  # 1 MiB, allocated and freed
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc: Linux only")
def test_a_run_in_a_dask_worker_does_not_fault_its_arrays_in_afresh() -> None:
    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": "65536"}  # as distributed's nanny sets

    def faults(mode: str) -> int:
        out = subprocess.run([sys.executable, "-c", PROBE, mode], env=env, capture_output=True,
                             text=True, timeout=60, check=True)
        return int(out.stdout.strip())

    worker, fixed = faults("as-is"), faults("fix")
    # as the nanny leaves it, each 1 MiB array is mapped afresh: 256 pages faulted in, 300 times
    assert worker > 300 * 200, worker
    assert fixed < worker / 20, (fixed, worker)
