"""What a worker runs for one run of a sweep: the scenario built from the task, run, and its result row returned.

:func:`run_task` is the one function every executor calls (a local process pool and a Dask
cluster alike), through :func:`run_tasks` for a batch of runs. It never raises for a run's own
failure: a run that raised returns a row with status "error", NaN metrics and the message, so a
failure is a row, never a missing one.
Each process (each thread, on a Dask worker with several) keeps a
:class:`~microservo.cosim.batch.cache.WorkerCache`: the stage FMU loaded once per distinct
stage and reset between runs, the scene's rasters once per scene and objective, and the
set-up runs share (noise banks, frame 0 with its features, laws). A task scenario (``[[task]]``) runs
through :func:`microservo.cosim.output.task_files.run_task_and_write` with its own positioners (loaded
for the run: little beside the task's frames), and its row carries the task's metric columns
(:mod:`microservo.cosim.batch.columns`).
:func:`microservo.cosim.batch.process.prepare_process` sets up a local pool's worker process.
"""
from __future__ import annotations

import math
import threading
import time
import traceback
from pathlib import Path

from microservo.cosim import scenario as scenario_mod
from microservo.cosim.batch import columns, files
from microservo.cosim.batch.accept import METRICS
from microservo.cosim.batch.cache import WorkerCache
from microservo.cosim.output.run import run_and_write
from microservo.cosim.output.task_files import run_task_and_write, task_summary
from microservo.errors import MicroservoError

_local = threading.local()


def worker_cache() -> WorkerCache:
    """This thread's cache (made on first use)."""
    cache = getattr(_local, "cache", None)
    if cache is None:
        cache = _local.cache = WorkerCache()
    return cache


def error_text(exc: BaseException) -> str:
    """The message of a run that raised: the user's mistake as it reads, anything else with its type and place."""
    if isinstance(exc, MicroservoError):
        return str(exc)
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno} in {tb[-1].name})" if tb else ""
    return f"{type(exc).__name__}: {exc}{where}"


def run_tasks(tasks: list[dict]) -> list[dict]:
    """:func:`run_task` of each of ``tasks`` in turn (a batch of one seed's runs,
    :func:`microservo.cosim.batch.sweep.batches`): their rows, in the same order."""
    return [run_task(task) for task in tasks]


def run_task(task: dict) -> dict:
    """Run one task (:class:`microservo.cosim.batch.spec.RunTask` as a dict, plus ``out_dir`` (None: write
    nothing), ``plots``, for a task sweep ``metrics`` (its metric columns) and, on a cluster, ``files``: its
    files by hash in this worker's store, :func:`microservo.cosim.batch.files.localize`); return its result row
    (:mod:`microservo.cosim.batch.results`)."""
    start = time.perf_counter()
    row = {"id": task["id"], "point": task["point"], "sample": task["sample"], "repeat": task["repeat"],
           **task["params"], "seed": task["seed"], "error": None}
    cache = worker_cache()
    sc = None
    try:
        data = files.localize(task["scenario"], task["files"]) if task.get("files") else task["scenario"]
        sc = scenario_mod.from_dict(data, source=f"sweep run {task['id']}", base_dir=task["base_dir"])
        if sc.task:
            summary = task_summary(run_task_and_write(sc, task.get("out_dir"), plots=task.get("plots", True)))
            row["status"], row["message"] = summary["status"], summary["message"] or None
            row.update(columns.task_values(sc, summary))
            row["wall_s"] = time.perf_counter() - start
            return row
        summary = run_and_write(sc, task.get("out_dir"), plots=task.get("plots", True),
                                stage=cache.stage(sc), scene=cache.scene(sc), memo=cache.setup).summary
        row["status"] = summary["status"]
        for m in METRICS:
            v = summary[m]
            row[m] = math.nan if v is None else float(v)
        if math.isnan(row["settling_time_s"]) and summary["step_px"] > 0 and summary["frames"] >= 3:
            row["settling_time_s"] = math.inf  # a step that did not settle (no step: no settling time, NaN)
    except Exception as exc:
        if sc is not None:
            cache.drop_stage(sc)
        row["status"] = "error"
        row.update({m: math.nan for m in task.get("metrics") or METRICS})
        row["error"] = error_text(exc)
    row["wall_s"] = time.perf_counter() - start
    return row
