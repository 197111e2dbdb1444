"""Acceptance of a sweep's points: statistics over the runs of a point, and criteria on them.

A criterion is ``<metric>.<statistic> <op> <number>``, e.g. ``settling_time_s.p95 <= 0.133``:

* metrics: the sweep's metric columns (units in their names): a step sweep's :data:`METRICS`, a
  task sweep's those of :mod:`microservo.cosim.batch.columns`; and ``status`` with the one
  statistic ``ok_fraction`` (the fraction of the point's runs whose status is "ok");
* statistics over the point's runs (samples x repeats): ``min``, ``max``, ``mean``, ``median``,
  ``std`` (population, ddof = 0) and ``pNN`` for a percentile NN in 0..100 (``p95``, ``p99.9``);
* ``op``: ``<=``, ``<``, ``>=``, ``>``.

Percentiles use numpy's default (linear) definition: for n sorted values x_0..x_{n-1}, the
p-th percentile is at h = (n - 1) p / 100, x_floor(h) + (h - floor(h)) (x_ceil(h) - x_floor(h)).
A run that did not settle has settling_time_s = +inf; a percentile whose interpolation
touches +inf with a weight > 0 is +inf (numpy would give NaN for two infinite neighbours).
A statistic over values that include NaN is NaN, and NaN fails every comparison. A run that
raised has NaN metrics and fails every criterion of its point; so does a point with runs
missing from the table.
"""
from __future__ import annotations

import difflib
import math
import operator
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

METRICS = ("settling_time_s", "rise_time_s", "overshoot_pct", "steady_state_error_um", "final_error_px")
#: A task sweep's metrics besides its phases' times (:mod:`microservo.cosim.batch.columns`).
TASK_METRICS = ("task_time_s", "placement_error_um", "placement_height_error_um")
STATUS_METRIC, STATUS_STATISTIC = "status", "ok_fraction"
NAMED_STATISTICS = ("min", "max", "mean", "median", "std")
#: The statistics every summary lists for every metric (criteria may ask for any other percentile).
SUMMARY_STATISTICS = ("min", "median", "mean", "p95", "max", "std")
OPERATORS = {"<=": operator.le, "<": operator.lt, ">=": operator.ge, ">": operator.gt}
_CRITERION = re.compile(r"^\s*([A-Za-z_][\w]*)\.([A-Za-z0-9_.]+)\s*(<=|>=|<|>)\s*(\S+)\s*$")
_PERCENTILE = re.compile(r"^p(\d+(?:\.\d+)?)$")
_PHASE_TIME = re.compile(r"^phase_\w+_time_s$")


@dataclass(frozen=True)
class Criterion:
    """One acceptance criterion (module docstring), as written."""

    text: str
    metric: str
    statistic: str
    op: str
    threshold: float

    @property
    def quantity(self) -> str:
        """``metric.statistic``."""
        return f"{self.metric}.{self.statistic}"

    def holds(self, value: float) -> bool:
        """The criterion on ``value``; NaN never passes."""
        return not math.isnan(value) and OPERATORS[self.op](value, self.threshold)


def quantity_problem(metric: str, statistic: str, metrics: Sequence[str] | None = METRICS) -> str | None:
    """What is wrong with ``metric.statistic`` in a sweep whose metric columns are ``metrics`` (None: any
    metric name), or None."""
    if metric == STATUS_METRIC:
        return None if statistic == STATUS_STATISTIC else f"the status has one statistic, {STATUS_STATISTIC}"
    if metrics is not None and metric not in metrics:
        allowed = f"allowed: {', '.join(metrics)}, {STATUS_METRIC}.{STATUS_STATISTIC}"
        if tuple(metrics) == METRICS:
            task_like = metric in TASK_METRICS or _PHASE_TIME.match(metric)
            hint = " (a task's metric: this sweep's base scenario has no [[task]] phases)" if task_like else ""
            return f"unknown metric {metric!r}{hint}; {allowed}"
        close = difflib.get_close_matches(metric, list(metrics), n=1)
        hint = (" (a step's metric: this sweep's base scenario is a task)" if metric in METRICS
                else f" (did you mean {close[0]}?)" if close else "")
        return f"unknown metric {metric!r} in this task sweep{hint}; {allowed}"
    if statistic in NAMED_STATISTICS:
        return None
    m = _PERCENTILE.match(statistic)
    if m and 0.0 <= float(m.group(1)) <= 100.0:
        return None
    return f"unknown statistic {statistic!r}; allowed: {', '.join(NAMED_STATISTICS)}, pNN (percentile 0..100, e.g. p95)"


def parse_criterion(text, metrics: Sequence[str] | None = METRICS) -> Criterion | str:
    """The criterion written as ``text`` in a sweep whose metric columns are ``metrics`` (None: any metric
    name), or the problem with it."""
    if not isinstance(text, str):
        return "must be a string such as \"settling_time_s.p95 <= 0.133\""
    m = _CRITERION.match(text)
    if not m:
        return "must read <metric>.<statistic> <op> <number>, e.g. \"settling_time_s.p95 <= 0.133\" (op: <=, <, >=, >)"
    metric, statistic, op, number = m.groups()
    problem = quantity_problem(metric, statistic, metrics)
    if problem:
        return problem
    try:
        threshold = float(number)
    except ValueError:
        return f"the threshold {number!r} is not a number"
    if math.isnan(threshold):
        return "the threshold must be a number, not nan"
    return Criterion(text.strip(), metric, statistic, op, threshold)


def percentile(values: Sequence[float], p: float) -> float:
    """The ``p``-th percentile (0..100) by numpy's linear definition, +inf kept (module docstring)."""
    x = np.sort(np.asarray(values, dtype=float))
    if x.size == 0 or np.isnan(x).any():
        return float("nan")
    h = (x.size - 1) * p / 100.0
    lo = int(math.floor(h))
    hi = min(lo + 1, x.size - 1)
    w = h - lo
    a, b = float(x[lo]), float(x[hi])
    if w == 0.0 or a == b:
        return a
    if math.isinf(b) or math.isinf(a):
        return b if math.isinf(b) else a
    return a + w * (b - a)


def statistic(values: Sequence[float], name: str) -> float:
    """One statistic (module docstring) of ``values``; NaN when they are empty or include NaN."""
    x = np.asarray(values, dtype=float)
    if x.size == 0 or np.isnan(x).any():
        return float("nan")
    if name == "min":
        return float(x.min())
    if name == "max":
        return float(x.max())
    if name == "mean":
        return float(x.mean())
    if name == "median":
        return percentile(x, 50.0)
    if name == "std":
        return float(x.std()) if np.isfinite(x).all() else float("nan")
    return percentile(x, float(name[1:]))


def quantity_value(rows: Sequence[dict], metric: str, stat: str) -> float:
    """``metric.stat`` over ``rows`` (result rows of one point)."""
    if metric == STATUS_METRIC:
        return sum(r["status"] == "ok" for r in rows) / len(rows) if rows else float("nan")
    return statistic([r[metric] for r in rows], stat)


@dataclass(frozen=True)
class Verdict:
    """One point judged: its criteria's values, those that failed, and why."""

    point: int
    runs: int
    expected_runs: int
    errors: int
    values: dict = field(default_factory=dict)
    failed: tuple = ()

    @property
    def complete(self) -> bool:
        return self.runs == self.expected_runs

    @property
    def passed(self) -> bool:
        """Every criterion holds, no run raised and no run is missing."""
        return not self.failed and self.errors == 0 and self.complete


def judge(point: int, rows: Sequence[dict], criteria: Sequence[Criterion], expected_runs: int) -> Verdict:
    """The verdict on one point from its result rows (module docstring: errors and missing runs fail it)."""
    errors = sum(r["status"] == "error" for r in rows)
    values = {c.text: quantity_value(rows, c.metric, c.statistic) for c in criteria}
    spoiled = errors > 0 or len(rows) != expected_runs
    failed = tuple(c.text for c in criteria if spoiled or not c.holds(values[c.text]))
    return Verdict(point, len(rows), expected_runs, errors, values, failed)
