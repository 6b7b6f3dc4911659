"""A run's fit uses one BLAS thread, its first in a process included: ``threadpool_limits``
limits only the libraries loaded when it is entered, and scipy's own OpenBLAS is loaded by
the first ``import scipy.linalg``. Before the task loaded it up front, a worker's first
calibration ran on one BLAS thread per core and gave other last bits (found by the Dask
system test's bit-for-bit comparison, 2026-12-20)."""

from __future__ import annotations

import json
import subprocess
import sys

PROBE = """
import json
from positioner.study import task
from threadpoolctl import threadpool_info
with task._one_blas_thread():
    import scipy.linalg, scipy.optimize  # what a fit imports, loaded or not
    print(json.dumps([(i["filepath"], i["num_threads"]) for i in threadpool_info()
                      if i["user_api"] == "blas"]))
"""


def test_every_blas_of_a_fresh_process_runs_one_thread_in_a_run() -> None:
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                         check=True, timeout=120).stdout
    libs = json.loads(out.splitlines()[-1])
    assert len(libs) >= 2, libs  # numpy's and scipy's OpenBLAS both seen
    assert all(n == 1 for _, n in libs), libs
