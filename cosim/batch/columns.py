"""A sweep's metric columns: the step metrics, or a task's metrics when the base scenario is a task.

A step sweep's rows carry :data:`~microservo.cosim.batch.accept.METRICS`. A sweep whose base
scenario holds ``[[task]]`` phases carries, instead, :data:`TASK_METRICS` and one
``phase_<name>_time_s`` per phase of the base task (:func:`phase_column`), from the run's
``task.json`` (:func:`microservo.cosim.output.task_files.task_figures`):

* ``task_time_s``: the task's total simulated time (s), up to its end or the phase that failed;
* ``placement_error_um``: the part's final lateral error against its place, hypot(x, y) (µm);
* ``placement_height_error_um``: |the lower face's height above the target - the gap asked| (µm);
* ``phase_<name>_time_s``: the phase's duration (s); NaN for a phase the task did not reach.

A task's status is "ok" (every phase met its end condition), "failed" (a phase did not: the
task stopped there) or "error" (the run raised). Every sweep's phases are the base's (``[[task]]``
cannot be swept), so the columns are the same for every run.
"""
from __future__ import annotations

from microservo.cosim.batch.accept import METRICS, TASK_METRICS
from microservo.cosim.output.task_files import task_figures

STEP_STATUSES = ("ok", "lost", "diverged", "error")
TASK_STATUSES = ("ok", "failed", "error")
#: The ``meta`` key of a task sweep's results table naming its metric columns (absent: a step sweep).
META_KEY = "metric_columns"


def phase_column(name: str) -> str:
    """The column of a phase's time: ``phase_<name>_time_s``."""
    return f"phase_{name}_time_s"


def metric_columns(scenario) -> tuple[str, ...]:
    """The metric columns of a sweep of ``scenario`` (module docstring)."""
    if not scenario.task:
        return METRICS
    return (*TASK_METRICS, *(phase_column(p.name) for p in scenario.task))


def of_meta(meta: dict) -> tuple[str, ...]:
    """The metric columns a results table records in ``meta`` (a table without them is a step sweep's)."""
    return tuple(meta.get(META_KEY, METRICS))


def is_task(metrics) -> bool:
    """Whether ``metrics`` (:func:`metric_columns`) are a task sweep's."""
    return tuple(metrics) != METRICS


def statuses(metrics) -> tuple[str, ...]:
    """The statuses a run of a sweep with these metric columns may end with."""
    return TASK_STATUSES if is_task(metrics) else STEP_STATUSES


def task_values(scenario, summary: dict) -> dict:
    """A task run's metric columns from its ``task.json`` (``summary``), as floats."""
    fig = task_figures(summary, [p.name for p in scenario.task])
    out = {m: fig[m] for m in TASK_METRICS}
    out.update({phase_column(name): t for name, t in fig["phase_time_s"].items()})
    return out
