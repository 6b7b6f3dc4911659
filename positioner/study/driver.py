"""A study's runs on Dask distributed (DESIGN.md section 10): a ``LocalCluster`` of worker
processes on this machine (one per core by default), or an existing cluster's scheduler.

A task is a whole run (``run_task``), or the calibration of a rig that the runs on it share
(``calibration_task``: a gain sweep calibrates each rig once, not once per value): the
scheduler hands each to a worker, and a worker that dies takes nothing with it, since the
scheduler gives its tasks to another one (and makes again a calibration it held).
The client writes each row as its run completes (``results.ResultsTable``), keyed by the run's
identity, so a run done twice is counted once and a study that stopped resumes where it did.
Runs are seeded: the same spec gives the same rows wherever they ran.

This module and the CLI are the only ones that import Dask.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from .columns import Row
from .heap import glibc_heap_as_usual
from .results import ResultsTable
from .spec import CalibrationInputs, RunInputs, StudySpec

if TYPE_CHECKING:
    from dask.distributed import Client

    from .task import Calibrated

SCHEDULER_TIMEOUT_S = 10.0  # connecting to an existing scheduler

# The local cluster's housekeeping cut down, for a batch of whole runs seconds long on the
# cores the runs need (its nannies and scheduler live in this process, beside the client).
# Measured by alternating 6-run studies with and without it, 2026-12-20 07:50 (3 pairs
# each, medians; work stealing was off too then): a run in a worker 3.34 -> 3.04 s on 1
# worker and 3.99 -> 3.49 s on 2, this process's CPU during the runs 1.0-1.3 s -> 0.28 s.
# The worker's statistical profiler samples the running task's stack every 10 ms; the
# active memory manager, the 20 ms event-loop tick, the 500 ms system monitor and the 100 ms
# memory monitors serve long-lived interactive clusters. Memory limits still hold (checked
# each second). Work stealing stays on: the calibrations are placed on workers as they are
# submitted, and without it one worker of two ran four of six while the other sat idle for
# the last 4.3 s of a 9.7 s study (a timeline of the tasks, 08:50).
LOCAL_CLUSTER_CONFIG: dict[str, object] = {
    "distributed.worker.profile.enabled": False,
    "distributed.scheduler.active-memory-manager.start": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",  # the workers' and the nannies'
}


class StudyError(RuntimeError):
    """A study that could not start (no scheduler there, a cluster that would not start);
    the message is one line."""


@dataclass
class StudyOutcome:
    table: Path
    rows: list[Row]  # the spec's rows, in the spec's order
    skipped: int  # done already (resumed)
    ran: int  # completed by this call
    failed: int  # of the spec's rows, those whose run did not complete (``ok`` False)
    lost: list[str] = field(default_factory=list)  # runs Dask gave up on (not written)
    where: str = ""  # the cluster


def calibration_task(cal: CalibrationInputs, decoders: tuple[str, ...]) -> Calibrated:
    """The task of one rig's calibration, shared by the runs on that rig (``run_task``)."""
    from .task import calibrate_rig

    glibc_heap_as_usual()
    return calibrate_rig(cal, decoders)


def run_task(inputs: RunInputs, calibrated: Calibrated | None = None) -> Row:
    """The task of one run, as a worker runs it: the run's modules (the simulator, the
    compiled kernels) are loaded there, never in the client. ``calibrated``: the result of
    its rig's ``calibration_task`` (made in the run when None)."""
    from .task import run_study_task

    glibc_heap_as_usual()
    return run_study_task(inputs, calibrated)



def load_task_modules() -> None:
    """What a run needs, imported (scipy's optimize and signal too, which the fit and the
    metrics import where they are used), and the compiled kernels loaded from the cache
    (numba loads a kernel at its first call, not at import), so a worker's first run is
    timed like the others. With the task module alone a fresh worker's first run took
    1.1-1.7 s longer than its second, a cost each worker paid inside the study's runs; with
    this, 0.1 s shorter to 0.4 s longer (2026-12-20, 3 fresh workers each)."""
    import scipy.optimize  # the calibration fit's, imported where it fits
    import scipy.signal  # noqa: F401 - the step metrics', imported where they measure

    from positioner.nodes.warmup import warm_kernels

    from . import task  # noqa: F401

    warm_kernels()


def _env() -> dict[str, str]:
    """What a local worker process must share with this one: the compile cache (so no task
    recompiles the kernels) and the import path."""
    keep = ("NUMBA_CACHE_DIR", "PYTHONPATH")
    return {k: os.environ[k] for k in keep if k in os.environ}


def run_study(spec: StudySpec, table: ResultsTable, *, workers: int | None = None,
              scheduler: str | None = None,
              progress: Callable[[int, int, Row | None], None] | None = None,
              status: Callable[[str], None] | None = None) -> StudyOutcome:
    """Run the spec's runs not in ``table`` yet, each row written to it as it completes.
    ``progress(done, total, row)`` hears of each (``row`` None at the start)."""
    todo = [r for r in spec.runs if r.run_id not in table]
    skipped = len(spec.runs) - len(todo)
    done, total = skipped, len(spec.runs)
    if progress is not None:
        progress(done, total, None)
    lost: list[str] = []
    where = "no cluster (every run was done before)"
    if todo:
        from dask.distributed import as_completed

        with _cluster(workers, scheduler, status) as (client, where):
            if status:
                status(f"loading the runs' modules on {where}")
            client.run(load_task_modules)  # the workers there now; one that joins later does
            if status:  # it on its first run
                status(f"{len(todo)} runs on {where}")
            # a rig is calibrated once for the runs on it (a gain sweep's), a task of its
            # own; Dask hands its result to those runs, and makes it again if its worker dies
            rigs: dict[str, tuple[CalibrationInputs, list[str]]] = {}
            for r in todo:
                cal = r.calibration()
                rigs.setdefault(cal.key, (cal, []))[1].append(r.params.decoder)
            calibrations = {k: client.submit(calibration_task, cal, tuple(dict.fromkeys(decs)),
                                             key=f"positioner-calibration-{k}", pure=False)
                            for k, (cal, decs) in rigs.items()}
            futures = [client.submit(run_task, r, calibrations[r.calibration().key],
                                     key=f"positioner-study-{r.run_id}", pure=False)
                       for r in todo]
            names = {f.key: r.run_id for f, r in zip(futures, todo)}
            for fut in as_completed(futures):
                try:
                    row = fut.result()
                except Exception as e:  # noqa: BLE001 - Dask gave up on it (KilledWorker)
                    lost.append(f"{names[fut.key]}: {type(e).__name__}: "
                                f"{' '.join(str(e).split())}"[:300])
                    continue
                finally:
                    fut.release()
                if table.add(row):  # False: a row of this run is in already
                    done += 1
                if progress is not None:
                    progress(done, total, row)
            for f in calibrations.values():
                f.release()
    order = [r.run_id for r in spec.runs]
    rows = table.rows_of(order)
    table.write(order=order)
    return StudyOutcome(table.path, rows, skipped, done - skipped,
                        sum(1 for r in rows if not r["ok"]), lost, where)


@contextmanager
def _cluster(workers: int | None, scheduler: str | None,
             status: Callable[[str], None] | None) -> Iterator[tuple[Client, str]]:
    """A client of the scheduler at ``scheduler``, or of a local cluster of ``workers``
    processes (one per core by default), closed after."""
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        if status:
            status(f"connecting to the scheduler at {scheduler}")
        try:
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
        except (OSError, TimeoutError) as e:
            raise StudyError(f"no Dask scheduler at {scheduler} "
                             f"({' '.join(str(e).split()) or type(e).__name__})") from None
        with client:
            yield client, f"the cluster at {scheduler}"
        return
    n = workers or os.cpu_count() or 1
    where = f"a local cluster of {n} worker process{'es' if n > 1 else ''}"
    if status:
        status(f"starting {where}")
    logging.getLogger("distributed").setLevel(logging.ERROR)
    import dask

    with dask.config.set(LOCAL_CLUSTER_CONFIG), \
            LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                         dashboard_address=None, silence_logs=logging.ERROR,
                         env=_env()) as cluster, \
            Client(cluster) as client:
        yield client, where
