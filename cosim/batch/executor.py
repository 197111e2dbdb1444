"""Where a sweep's runs execute: one ``concurrent.futures.Executor`` interface, a local process pool or a Dask cluster.

* no scheduler: a ``ProcessPoolExecutor`` of ``workers`` processes (default: the machine's
  cores, ``os.cpu_count()``) started by "spawn" (fresh interpreters: no FMU or OpenCV state
  copied from the sweep's process), each prepared by
  :func:`microservo.cosim.batch.process.prepare_process`. Standard library only (this module
  and that one: a command can start its workers before it imports numpy and OpenCV itself).
* ``"local"``: a ``dask.distributed.LocalCluster`` of ``workers`` processes with one thread each,
  on loopback (127.0.0.1), no dashboard.
* ``"tcp://HOST:PORT"``: the Dask scheduler of an existing cluster (its workers need microservo
  installed; the files a scenario names are sent to them by content,
  :mod:`microservo.cosim.batch.files`).

A Dask client's ``get_executor()`` is a ``concurrent.futures.Executor`` whose futures are
``concurrent.futures.Future``, so the sweep submits and collects through the same code
either way. Dask is imported only for a scheduler; without it the message says what to
install.
"""
from __future__ import annotations

import logging
import multiprocessing
import os
import re
from collections.abc import Iterator
from concurrent.futures import Executor, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass

from microservo.cosim.batch import process
from microservo.errors import InputError, SetupError

LOCAL_SCHEDULER = "local"
_TCP = re.compile(r"^tcp://[^\s:/]+:(\d{1,5})$")
#: Tasks (a sweep's are batches of runs, :func:`microservo.cosim.batch.sweep.batches`) kept in flight per
#: worker thread: enough that no worker waits for the next task, few enough that a huge sweep is not all
#: queued at once.
IN_FLIGHT_PER_WORKER = 2
CONNECT_TIMEOUT_S = 10


@dataclass(frozen=True)
class Pool:
    """An executor, how many tasks to keep in flight on it, what it is (for messages) and, on a Dask cluster, its
    ``distributed.Client`` (the files a sweep names are sent to the workers through it:
    :mod:`microservo.cosim.batch.files`)."""

    executor: Executor
    in_flight: int
    description: str
    client: object | None = None


def default_workers() -> int:
    """The machine's cores."""
    return os.cpu_count() or 1


def check_scheduler(scheduler: str | None, workers: int | None) -> None:
    """``--scheduler`` and ``--workers`` as allowed (module docstring); raises :class:`InputError`."""
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise InputError(f"--workers {workers!r}: must be an integer >= 1")
    if scheduler is None or scheduler == LOCAL_SCHEDULER:
        return
    m = _TCP.match(scheduler)
    if not m or not 0 < int(m.group(1)) < 65536:
        raise InputError(f"--scheduler {scheduler!r}: must be 'local' (a Dask LocalCluster on this machine) or "
                         "tcp://HOST:PORT (the scheduler of a running Dask cluster)")
    if workers is not None:
        raise InputError(f"--workers {workers}: a cluster at {scheduler} has the workers it has; --workers applies "
                         "to the local pool and to --scheduler local")


def _dask():
    try:
        from dask import distributed
    except ImportError:
        raise SetupError("--scheduler needs Dask distributed, which is not installed: "
                         "pip install 'microservo[dask]'") from None
    return distributed


@contextmanager
def open_pool(scheduler: str | None = None, workers: int | None = None) -> Iterator[Pool]:
    """The executor of ``scheduler`` (module docstring), shut down (and a cluster it started closed) on exit."""
    check_scheduler(scheduler, workers)
    if scheduler is None:
        n = workers or default_workers()
        ex = ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=process.prepare_process)
        try:
            yield Pool(ex, IN_FLIGHT_PER_WORKER * n, f"{n} local process(es)")
        finally:
            ex.shutdown(wait=True, cancel_futures=True)
        return
    distributed = _dask()
    cluster = None
    try:
        if scheduler == LOCAL_SCHEDULER:
            n = workers or default_workers()
            cluster = distributed.LocalCluster(n_workers=n, processes=True, threads_per_worker=1,
                                               host="127.0.0.1", dashboard_address=None, silence_logs=logging.ERROR)
            client = distributed.Client(cluster)
            where = f"a Dask LocalCluster of {n} process(es) at {cluster.scheduler_address}"
        else:
            try:
                client = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT_S)
            except OSError as exc:
                raise InputError(f"--scheduler {scheduler}: no Dask scheduler answered ({exc})") from None
            where = f"the Dask cluster at {scheduler}"
        try:
            client.run(process.limit_threads)
            threads = sum(client.nthreads().values()) or 1
            ex = client.get_executor(pure=False)  # a run submitted again (its worker lacked a file) runs again
            try:
                yield Pool(ex, IN_FLIGHT_PER_WORKER * threads, f"{where} ({threads} thread(s))", client)
            finally:
                ex.shutdown(wait=True)
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()
