"""How a worker process of a local pool (or a Dask worker) is set up, importing nothing heavy here.

:func:`prepare_process` is a local pool's initializer: one OpenCV thread, Ctrl-C left to the
sweep, an exit as soon as the sweep's process is gone, and large arrays kept on the heap
(:func:`keep_large_allocations`). The module imports the standard library only, so the
process that opens a pool (:func:`microservo.cosim.batch.executor.open_pool`) can start its
workers before it imports numpy, OpenCV and the rest itself: both start at once.
:func:`preload` is a task that imports modules in a worker (what it will run, while the
submitting process is busy elsewhere).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import importlib
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading

#: glibc's mallopt parameters (malloc.h) and the values a worker sets: arrays below
#: MMAP_THRESHOLD_BYTES come from the heap, and up to TRIM_THRESHOLD_BYTES of free heap is kept.
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_BYTES = 256 << 20
TRIM_THRESHOLD_BYTES = 1 << 30


def limit_threads() -> None:
    """One OpenCV thread: a sweep runs one process per core, so a run's own threads would only compete."""
    import cv2

    cv2.setNumThreads(1)


def keep_large_allocations() -> bool:
    """Serve arrays up to :data:`MMAP_THRESHOLD_BYTES` from the heap and keep up to
    :data:`TRIM_THRESHOLD_BYTES` of it when freed (glibc's ``mallopt``; False and nothing changed
    elsewhere). glibc maps each allocation above its (at most 32 MiB) threshold afresh, so a worker
    that makes the same large arrays task after task (a focal stack's frames, its measures) pays a
    page fault per 4 KiB of them every time; from the heap, they are faulted in once. Speed only:
    no number changes. The cost: a worker holds its largest task's memory until it exits."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))


def _exit_with_parent(sentinel) -> None:
    multiprocessing.connection.wait([sentinel])
    os._exit(1)


def prepare_process() -> None:
    """Initializer of a local pool's worker process: one OpenCV thread, Ctrl-C left to the sweep (which
    stops cleanly), large arrays kept on the heap, and an exit as soon as the sweep's process is gone
    (even by SIGKILL), so no worker outlives its sweep."""
    keep_large_allocations()
    limit_threads()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = multiprocessing.parent_process()
    if parent is not None:
        threading.Thread(target=_exit_with_parent, args=(parent.sentinel,), daemon=True,
                         name="exit-with-sweep").start()


def preload(*modules: str) -> None:
    """A task that imports ``modules`` (dotted names) in the worker that runs it, and does nothing else."""
    for name in modules:
        importlib.import_module(name)
