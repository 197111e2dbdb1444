"""Run a sweep: its runs submitted to one executor, collected as they finish, each row committed as it arrives.

:func:`run_sweep` opens ``DIR/results.sqlite`` (:mod:`microservo.cosim.batch.results`): a new
one, or with ``resume`` the one there, whose completed ids are skipped. A folder that already
holds results is refused unless ``resume`` (finish it; the sweep must be the same runs) or
``force`` (delete the results and start over). The runs left are submitted to the pool of
:func:`microservo.cosim.batch.executor.open_pool`, a bounded number at a time, and every row
is written in its own transaction when it arrives, so a sweep stopped at any instant keeps
every run that arrived and ``resume`` runs exactly the others. Runs are submitted seed by seed
(every point of one repeat and sample, then the next), in batches of one seed's runs
(:func:`batches`: at most :data:`MAX_BATCH_RUNS` runs and :data:`MAX_BATCH_SIMULATED_S` of
simulated time, whose rows arrive together when the batch ends), so that the worker that makes a
seed's set-up (:mod:`microservo.cosim.loop.setup_memo`) runs that seed's other points. The progress bar shows runs done of those left, failed (status
"error"), and runs/s and the time left over the last half minute
(:class:`~microservo.cosim.batch.rate.RateWindow`).
"""
from __future__ import annotations

import math
import time
from concurrent.futures import FIRST_COMPLETED, BrokenExecutor, wait
from contextlib import nullcontext
from dataclasses import dataclass, fields
from pathlib import Path

from microservo import __version__
from microservo.cosim.batch import columns, files
from microservo.cosim.batch import results as results_mod
from microservo.cosim.batch.accept import METRICS
from microservo.cosim.batch.executor import IN_FLIGHT_PER_WORKER, Pool, open_pool
from microservo.cosim.batch.rate import RateWindow
from microservo.cosim.batch.results import RESULTS_FILE, Results
from microservo.cosim.batch.spec import Sweep
from microservo.cosim.batch.summary import HEATMAP_GLOB, PARQUET_FILE, SUMMARY_FILE
from microservo.cosim.batch.worker import error_text, run_tasks
from microservo.cosim.output.files import prepare_out_dir
from microservo.cosim.output.terminal import OWN_RATE_FORMAT
from microservo.cosim.output.terminal import progress as progress_bar
from microservo.cosim.scenario import RunSection
from microservo.errors import InputError
from microservo.fmus.build import fmu_file
from microservo.fmus.stage import StageFMU

RUNS_DIR = "runs"
#: Times a run is resubmitted after its worker lacked a file (the files shipped again before each).
MAX_RESHIPS = 3
#: A batch (:func:`batches`) holds at most this many runs, and at most this many seconds of simulated time.
MAX_BATCH_RUNS, MAX_BATCH_SIMULATED_S = 16, 16.0
DEFAULT_DURATION_S = RunSection.__dataclass_fields__["duration_s"].default


@dataclass(frozen=True)
class SweepRun:
    """What :func:`run_sweep` did: runs in the sweep, found done, run now, of those raised, wall time (s), the
    pool, and how many files were sent to a cluster's workers (:mod:`microservo.cosim.batch.files`)."""

    out_dir: Path
    total: int
    skipped: int
    ran: int
    failed: int
    wall_s: float
    pool: str
    files_sent: int = 0


def sweep_meta(sweep: Sweep) -> dict:
    """What ``meta`` records of a sweep (everything ``sweep-report`` needs, without the sweep file's folder)."""
    return {
        "sweep_file": sweep.source, "sweep_text": sweep.text, "sweep": sweep.table(),
        "base_scenario": sweep.base.to_dict(), "parameter_columns": sweep.parameter_columns,
        "json_columns": sweep.json_columns, "grid_keys": sweep.grid_keys, "points": list(sweep.points),
        "runs_per_point": sweep.runs_per_point, "total_runs": len(sweep.runs), "fingerprint": sweep.fingerprint(),
        "version": __version__,
        **({columns.META_KEY: list(sweep.metrics)} if columns.is_task(sweep.metrics) else {}),
    }


def open_results(out: Path, sweep: Sweep, resume: bool, force: bool) -> Results:
    """The results database for this sweep in ``out`` (module docstring: new, resumed, or refused)."""
    if resume and force:
        raise InputError("--resume and --force: choose one (--resume finishes the sweep in DIR, --force deletes its "
                         "results and starts over)")
    path = out / RESULTS_FILE
    meta = sweep_meta(sweep)
    if path.exists() and force:
        derived = [out / PARQUET_FILE, out / SUMMARY_FILE, *out.glob(HEATMAP_GLOB)]  # what the report wrote
        for p in results_mod.sidecar_files(path) + derived:
            p.unlink(missing_ok=True)
    if path.exists():
        db = Results.open(path)
        old = db.meta()
        if not resume:
            n = db.count()
            db.close()
            raise InputError(f"--out {out}: holds the results of a sweep ({n} of {old.get('total_runs', '?')} runs); "
                             "--resume finishes it, --force deletes them and starts over")
        if old.get("fingerprint") != meta["fingerprint"]:
            db.close()
            raise InputError(f"--resume: {path} holds a different sweep (from {old.get('sweep_file')!r}: other runs "
                             f"or another order); use a new --out, or --force to start over")
        db.set_meta({k: meta[k] for k in ("sweep_file", "sweep_text", "sweep", "version")})
        return db
    return Results.create(path, meta)


def run_sweep(sweep: Sweep, out_dir: str | Path, *, workers: int | None = None, scheduler: str | None = None,
              resume: bool = False, force: bool = False, keep_runs: bool = False, progress: bool = False,
              pool: Pool | None = None) -> SweepRun:
    """Run ``sweep`` into ``out_dir`` (module docstring).

    ``workers``, ``scheduler``: :func:`microservo.cosim.batch.executor.open_pool`; or ``pool``, one
    already open (several sweeps then share its started, warmed-up workers). ``keep_runs``:
    every run also writes its own files (as ``microservo run`` does) into ``out_dir/runs/<id>/``.

    Raises
    ------
    InputError
        The folder holds results and neither ``resume`` nor ``force``; ``resume`` on another sweep's results.
    concurrent.futures.BrokenExecutor
        A worker process died (the rows written so far stay; ``resume`` continues).
    """
    start = time.perf_counter()
    out = prepare_out_dir(out_dir)
    db = open_results(out, sweep, resume, force)
    try:
        done = db.completed_ids()
        # seed by seed: every point of one repeat and sample, then the next, so that a worker's set-up memo
        # (noise bank, frame 0, features: microservo.cosim.loop.setup_memo) serves a seed's other points
        todo = sorted((t for t in sweep.runs if t.id not in done), key=lambda t: (t.repeat, t.sample, t.point))
        failed = sent = 0
        pool_name = "none (nothing left to run)"
        if todo:
            if any(not t.scenario["stage"]["fmu"] for t in todo):
                # built (or found) and unpacked once here, so that workers starting side by side only load it
                StageFMU().close()
            for folder in {Path(t.base_dir) / t.scenario["manipulator"]["fmu"] for t in todo
                           if t.scenario["manipulator"]["fmu"]}:
                fmu_file(folder)  # a task's manipulator: an FMU source folder built once here (a .fmu: itself)
            with nullcontext(pool) if pool is not None else open_pool(scheduler, workers) as pool:
                pool_name = pool.description
                hashes: dict = {}  # path -> hash of every file the runs name, when they are sent by content
                ships = pool.client is not None
                if ships:  # every file read and hashed once, and sent to the workers that lack it
                    task_files = {t.id: files.task_files(t.scenario, t.base_dir, hashes) for t in todo}
                    sent = files.ship(pool.client, files.wanted_files(hashes))
                bar = progress_bar(len(todo), "sweep", "run", enabled=progress, bar_format=OWN_RATE_FORMAT)
                pace = RateWindow(len(todo))
                bar.set_postfix_str(f"failed 0, {pace.text()}")
                queue = iter(batches(todo, max(1, pool.in_flight // IN_FLIGHT_PER_WORKER)))
                pending: dict = {}
                finished_now = 0
                resent: dict = {}  # run id -> times its files were shipped again (a worker that joined late)

                def payload(task) -> dict:
                    # the task's fields as they are (pickled on the way to the worker: no deep copy here)
                    got = {**{f.name: getattr(task, f.name) for f in fields(task)}, "plots": True,
                           "out_dir": str(out / RUNS_DIR / task.id) if keep_runs else None}
                    if columns.is_task(db.metrics):
                        got["metrics"] = list(db.metrics)
                    if ships:
                        got["files"] = task_files[task.id]
                    return got

                def submit(batch: list) -> None:
                    pending[pool.executor.submit(run_tasks, [payload(task) for task in batch])] = batch

                def submit_next() -> None:
                    batch = next(queue, None)
                    if batch is not None:
                        submit(batch)

                for _ in range(pool.in_flight):
                    submit_next()
                try:
                    while pending:
                        finished, _ = wait(list(pending), return_when=FIRST_COMPLETED)
                        for fut in finished:
                            batch = pending.pop(fut)
                            try:
                                rows = fut.result()
                            except BrokenExecutor:
                                raise
                            except Exception as exc:  # the worker itself failed (e.g. a Dask worker lost)
                                rows = [failed_row(task, f"the worker failed: {error_text(exc)}", db.metrics) for task in batch]
                            for task, row in zip(batch, rows):
                                if (ships and row["status"] == "error" and (row["error"] or "").startswith(files.MISSING)
                                        and resent.get(task.id, 0) < MAX_RESHIPS):
                                    resent[task.id] = resent.get(task.id, 0) + 1
                                    sent += files.ship(pool.client, files.wanted_files(hashes))
                                    submit([task])
                                    continue
                                db.insert(row)
                                failed += row["status"] == "error"
                                finished_now += 1
                                pace.update(finished_now)
                                bar.update(1)
                                bar.set_postfix_str(f"failed {failed}, {pace.text()}", refresh=False)
                            submit_next()
                finally:
                    bar.close()
        return SweepRun(out, len(sweep.runs), len(sweep.runs) - len(todo), len(todo), failed,
                        time.perf_counter() - start, pool_name, sent)
    finally:
        db.close()


def batches(todo: list, workers: int) -> list[list]:
    """The runs of ``todo`` (sorted seed by seed, as :func:`run_sweep` sorts them) as the batches it submits.

    A batch is runs of one repeat and sample (one seed: the worker that runs them makes their set-up once,
    :mod:`microservo.cosim.loop.setup_memo`, where runs sent one by one would each find a worker that may not
    have it), at most :data:`MAX_BATCH_RUNS` runs and :data:`MAX_BATCH_SIMULATED_S` of ``run.duration_s``
    (a batch's rows arrive when it ends), and, with fewer seeds than ``workers``, each seed split in parts so
    that every worker has work."""
    groups: list[list] = []
    for task in todo:
        if groups and (groups[-1][0].repeat, groups[-1][0].sample) == (task.repeat, task.sample):
            groups[-1].append(task)
        else:
            groups.append([task])
    parts = max(1, math.ceil(workers / len(groups))) if groups else 1
    out = []
    for group in groups:
        size = math.ceil(len(group) / parts)
        for i in range(0, len(group), size):
            batch: list = []
            simulated = 0.0
            for task in group[i:i + size]:
                d = float(task.scenario.get("run", {}).get("duration_s", DEFAULT_DURATION_S))
                if batch and (len(batch) >= MAX_BATCH_RUNS or simulated + d > MAX_BATCH_SIMULATED_S):
                    out.append(batch)
                    batch, simulated = [], 0.0
                batch.append(task)
                simulated += d
            out.append(batch)
    return out


def failed_row(task, message: str, metrics=METRICS) -> dict:
    """The row of a run whose worker failed before it could return one (``metrics``: the sweep's metric columns)."""
    return {"id": task.id, "point": task.point, "sample": task.sample, "repeat": task.repeat, **task.params,
            "seed": task.seed, "status": "error", **{m: math.nan for m in metrics}, "wall_s": math.nan,
            "error": message}
