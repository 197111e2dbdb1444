"""A sweep's results judged and summarized: per point the statistics and the accept verdict, heat maps, the Parquet export.

:func:`summarize` reads ``DIR/results.sqlite`` (it needs nothing else: the sweep's points,
grid and criteria are in its ``meta`` table) and judges every point
(:func:`microservo.cosim.batch.accept.judge`). :func:`write_outputs` writes into DIR:

* ``sweep_summary.json``: per point its grid values, runs, statuses, the statistics
  :data:`~microservo.cosim.batch.accept.SUMMARY_STATISTICS` of every metric column (a step's, or
  a task's: :mod:`microservo.cosim.batch.columns`), each criterion's value and the verdict; the
  sweep passes when every point does;
* ``heatmap_<metric>_<statistic>.png``: one statistic of one metric over two grid axes
  (default: the median settling time, a task sweep's median placement error, over
  ``controller.q`` x ``controller.latency_frames`` when both are swept, else the first two grid
  keys), one panel per combination of the other grid axes
  (:func:`microservo.cosim.output.plots.plot_sweep_heatmap`);
* ``results.parquet``: the results table for pandas, polars or duckdb (needs pyarrow:
  ``pip install 'microservo[parquet]'``), with the ``meta`` table as JSON in the schema's metadata.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microservo.cosim.batch import accept, columns
from microservo.cosim.batch.results import RESULTS_FILE, Results, tail
from microservo.cosim.batch.spec import label
from microservo.cosim.output.files import atomic_write_with, write_json
from microservo.cosim.output.plots import plot_sweep_heatmap
from microservo.cosim.output.terminal import format_table
from microservo.errors import InputError, SetupError

DEFAULT_METRIC = "settling_time_s.median"
#: A task sweep's default heat-map quantity.
DEFAULT_TASK_METRIC = "placement_error_um.median"
DEFAULT_AXES = ("controller.q", "controller.latency_frames")
TASK_HEATMAP_NOTE = "'-': no value (a phase not reached, a run that raised)"
SUMMARY_FILE, PARQUET_FILE, HEATMAP_GLOB = "sweep_summary.json", "results.parquet", "heatmap_*.png"


@dataclass(frozen=True)
class HeatmapChoice:
    """What a heat map shows: ``metric.statistic`` over grid keys ``x`` and ``y`` (None: not two grid axes)."""

    metric: str
    statistic: str
    x: str | None
    y: str | None

    @property
    def quantity(self) -> str:
        return f"{self.metric}.{self.statistic}"

    @property
    def file_name(self) -> str:
        return f"heatmap_{self.metric}_{self.statistic}.png"


def heatmap_choice(grid_keys: list[str], x: str | None = None, y: str | None = None,
                   metric: str | None = None, metrics=accept.METRICS) -> HeatmapChoice:
    """The heat map's quantity and axes (module docstring for the defaults; a task sweep, whose metric columns
    ``metrics`` are a task's, shows :data:`DEFAULT_TASK_METRIC`); :class:`InputError` naming the option."""
    default = DEFAULT_TASK_METRIC if columns.is_task(metrics) else DEFAULT_METRIC
    text = metric or default
    m, _, stat = text.partition(".")
    stat = stat or "median"
    problem = accept.quantity_problem(m, stat, metrics)
    if problem:
        raise InputError(f"--metric {text!r}: {problem} (written metric.statistic, e.g. {default})")
    for opt, key in (("--x", x), ("--y", y)):
        if key is not None and key not in grid_keys:
            raise InputError(f"--{opt[2:]} {key!r}: not a grid key of this sweep; grid keys: "
                             f"{', '.join(grid_keys) or '(none)'}")
    if x is not None and x == y:
        raise InputError(f"--x and --y are both {x!r}: a heat map needs two different grid keys")
    if x is None or y is None:
        preferred = list(DEFAULT_AXES) if all(k in grid_keys for k in DEFAULT_AXES) else []
        free = [k for k in preferred + [k for k in grid_keys if k not in preferred] if k not in (x, y)]
        if x is None and free:
            x = free.pop(0)
        if y is None and free:
            y = free.pop(0)
    if x is None or y is None:
        x = y = None
    return HeatmapChoice(m, stat, x, y)


@dataclass(frozen=True)
class SweepSummary:
    """Every point judged (module docstring), the rows behind it and the sweep's meta table."""

    out_dir: Path
    meta: dict
    rows: list
    points: list
    heatmap: HeatmapChoice

    @property
    def criteria(self) -> list[str]:
        return list(self.meta["sweep"]["accept"])

    @property
    def passed(self) -> bool:
        return all(p["passed"] for p in self.points)

    @property
    def failed_points(self) -> list[dict]:
        return [p for p in self.points if not p["passed"]]

    @property
    def metrics(self) -> tuple[str, ...]:
        """The metric columns of the sweep's rows (:mod:`microservo.cosim.batch.columns`)."""
        return columns.of_meta(self.meta)

    @property
    def missing_runs(self) -> int:
        return self.meta["total_runs"] - len(self.rows)

    def as_dict(self) -> dict:
        """The JSON of ``sweep_summary.json``."""
        task = {columns.META_KEY: list(self.metrics)} if columns.is_task(self.metrics) else {}
        return {"sweep_file": self.meta["sweep_file"], "version": self.meta["version"], "sweep": self.meta["sweep"],
                "parameter_columns": self.meta["parameter_columns"], "total_runs": self.meta["total_runs"],
                "runs_in_table": len(self.rows), "passed": self.passed,
                "failed_points": [p["point"] for p in self.failed_points],
                "statistics": {"percentile": "numpy's linear definition; +inf kept (not settled)",
                               "std": "population (ddof = 0)"},
                "heatmap": {"quantity": self.heatmap.quantity, "x": self.heatmap.x, "y": self.heatmap.y},
                "points": self.points, **task}


def _why(p: dict) -> str:
    reasons = []
    if p["runs"] < p["expected_runs"]:
        reasons.append(f"{p['expected_runs'] - p['runs']} of {p['expected_runs']} runs missing")
    if p["errors"]:
        reasons.append(f"{p['errors']} run(s) raised")
    reasons += [f"{c} ({_num(p['criteria'][c])})" for c in p["failed"] if not (p["errors"] or p["runs"] < p["expected_runs"])]
    return "; ".join(reasons)


def _num(v) -> str:
    if isinstance(v, float):
        return "inf" if math.isinf(v) else "nan" if math.isnan(v) else f"{v:.4g}"
    return str(v)


def summarize(out_dir: str | Path, *, x: str | None = None, y: str | None = None,
              metric: str | None = None) -> SweepSummary:
    """Judge the sweep in ``out_dir`` (module docstring); ``x``, ``y``, ``metric``: :func:`heatmap_choice`."""
    out = Path(out_dir)
    path = out / RESULTS_FILE
    if not path.is_file():
        raise InputError(f"{out}: no sweep results here ({RESULTS_FILE} is missing); run `microservo sweep "
                         f"SWEEP.toml --out {out}` first")
    with Results.open(path) as db:
        meta, rows = db.meta(), db.rows()
    metrics = columns.of_meta(meta)
    choice = heatmap_choice(meta["grid_keys"], x, y, metric, metrics)
    criteria = [accept.parse_criterion(c, metrics) for c in meta["sweep"]["accept"]]
    by_point: dict[int, list] = {}
    for r in rows:
        by_point.setdefault(r["point"], []).append(r)
    points = []
    for i, values in enumerate(meta["points"]):
        pr = by_point.get(i, [])
        v = accept.judge(i, pr, criteria, meta["runs_per_point"])
        stats = {m: {s: accept.statistic([r[m] for r in pr], s) for s in accept.SUMMARY_STATISTICS}
                 for m in metrics}
        statuses = {s: sum(r["status"] == s for r in pr) for s in columns.statuses(metrics)}
        points.append({"point": i, "label": label(values), "values": values, "runs": v.runs,
                       "expected_runs": v.expected_runs, "errors": v.errors, "statuses": statuses,
                       "ok_fraction": accept.quantity_value(pr, accept.STATUS_METRIC, accept.STATUS_STATISTIC),
                       "statistics": stats, "criteria": v.values, "failed": list(v.failed),
                       "heatmap_value": accept.quantity_value(pr, choice.metric, choice.statistic),
                       "errors_text": sorted({r["error"] for r in pr if r["error"]})[:3],
                       **({"failures_text": sorted({r["message"] for r in pr if r.get("message")})[:3]}
                          if columns.is_task(metrics) else {}),
                       "passed": v.passed})
        points[-1]["why"] = "" if v.passed else _why(points[-1])
    return SweepSummary(out, meta, rows, points, choice)


def task_table(summary: SweepSummary) -> tuple[list[str], list[list]]:
    """A task sweep's per-point columns (headers, rows): runs, ok fraction, the task's time (median, max), the
    placement error (median, P95, max), the largest height error and each phase's P95 time, each criterion's
    value and the verdict (the point's grid values first)."""
    keys = summary.meta["grid_keys"]
    phases = [m for m in summary.metrics if m not in accept.TASK_METRICS]
    headers = ["point", *keys, "runs", "ok", "time p50 s", "time max s", "place p50 µm", "place p95 µm",
               "place max µm", "height max µm", *(f"{m[len('phase_'):-len('_time_s')]} p95 s" for m in phases),
               *summary.criteria, "verdict"]
    rows = []
    for p in summary.points:
        st = p["statistics"]
        rows.append([p["point"], *(_value(p["values"][k]) for k in keys), f"{p['runs']}/{p['expected_runs']}",
                     p["ok_fraction"], *(_num(st[m][s]) for m, s in (
                         ("task_time_s", "median"), ("task_time_s", "max"), ("placement_error_um", "median"),
                         ("placement_error_um", "p95"), ("placement_error_um", "max"),
                         ("placement_height_error_um", "max"))),
                     *(_num(st[m]["p95"]) for m in phases), *(_num(p["criteria"][c]) for c in summary.criteria),
                     "pass" if p["passed"] else "FAIL"])
    return headers, rows


def _value(v) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def table(summary: SweepSummary) -> str:
    """The per-point percentile table with the verdicts, for the terminal."""
    if columns.is_task(summary.metrics):
        return format_table(*task_table(summary))
    keys = summary.meta["grid_keys"]
    crit = [c for c in summary.criteria]
    headers = ["point", *keys, "runs", "ok", "settle p50 s", "settle p95 s", "settle max s", "overshoot max %",
               "sse p95 µm", *crit, "verdict"]
    rows = []
    for p in summary.points:
        st = p["statistics"]
        rows.append([p["point"], *(p["values"][k] if isinstance(p["values"][k], str) else json.dumps(p["values"][k])
                                   for k in keys),
                     f"{p['runs']}/{p['expected_runs']}", p["ok_fraction"], _num(st["settling_time_s"]["median"]),
                     _num(st["settling_time_s"]["p95"]), _num(st["settling_time_s"]["max"]),
                     st["overshoot_pct"]["max"], st["steady_state_error_um"]["p95"],
                     *(_num(p["criteria"][c]) for c in crit), "pass" if p["passed"] else "FAIL"])
    return format_table(headers, rows)


def verdict_lines(summary: SweepSummary) -> list[str]:
    """One line per failing point (naming it and why), then the sweep's verdict."""
    out = [f"point {p['point']} ({p['label']}) fails: {p['why']}" for p in summary.failed_points]
    for p in summary.failed_points:
        for e in p["errors_text"]:
            out.append(f"  point {p['point']}: a run raised: {e}")
        for e in p.get("failures_text", ()):
            out.append(f"  point {p['point']}: a task failed: {e}")
    n, k = len(summary.points), len(summary.failed_points)
    crit = "; ".join(summary.criteria) or "no accept criteria (a point fails only by runs that raised or are missing)"
    out.append(f"accept [{crit}]: {n - k} of {n} point(s) pass" + ("" if k else ": the sweep passes"))
    if summary.missing_runs:
        out.append(f"{summary.missing_runs} of {summary.meta['total_runs']} runs are missing from the table: "
                   f"`microservo sweep {summary.meta['sweep_file']} --out {summary.out_dir} --resume` runs them")
    return out


def heatmap_panels(summary: SweepSummary) -> tuple[list, list, list]:
    """(x values, y values, panels): a panel per combination of the other grid axes, each
    ``(title, values)`` with values[i_y][i_x] the heat map quantity of that point (NaN where none)."""
    hm = summary.heatmap
    grid = summary.meta["sweep"]["grid"]
    xs, ys = list(grid[hm.x]), list(grid[hm.y])
    others = [k for k in summary.meta["grid_keys"] if k not in (hm.x, hm.y)]
    panels: dict = {}
    for p in summary.points:
        vals = p["values"]
        title = label({k: vals[k] for k in others}) if others else ""
        arr = panels.setdefault(title, np.full((len(ys), len(xs)), np.nan))
        ix = next(i for i, v in enumerate(xs) if v == vals[hm.x])
        iy = next(i for i, v in enumerate(ys) if v == vals[hm.y])
        arr[iy, ix] = p["heatmap_value"]
    return xs, ys, list(panels.items())


def write_heatmap(summary: SweepSummary, path: str | Path) -> Path | None:
    """The heat map of ``summary.heatmap`` into ``path``; None when the sweep has fewer than two grid axes."""
    hm = summary.heatmap
    if hm.x is None:
        return None
    xs, ys, panels = heatmap_panels(summary)
    if columns.is_task(summary.metrics):  # a phase not reached, or a run that raised, has no value
        return plot_sweep_heatmap(hm.x, xs, hm.y, ys, panels, hm.quantity, Path(path), note=TASK_HEATMAP_NOTE)
    return plot_sweep_heatmap(hm.x, xs, hm.y, ys, panels, hm.quantity, Path(path))


def _arrow_values(values: list, as_json: bool) -> list:
    """A parameter column's values in one Arrow type: as they are when all are str, all int or all bool;
    floats when numbers mix; JSON text otherwise (and for list or table values)."""
    kinds = {"bool" if isinstance(v, bool) else "int" if isinstance(v, int) else "float" if isinstance(v, float)
             else "str" if isinstance(v, str) else "other" for v in values}
    if as_json or "other" in kinds or len(kinds - {"int", "float"}) > (0 if kinds & {"int", "float"} else 1):
        return [json.dumps(v) for v in values]
    if kinds == {"int", "float"}:
        return [float(v) for v in values]
    return values


def parquet_table(summary: SweepSummary):
    """The results as a ``pyarrow.Table`` (parameter columns typed by their values; lists as JSON text)."""
    try:
        import pyarrow as pa
    except ImportError:
        raise SetupError("the Parquet export needs pyarrow: pip install 'microservo[parquet]'") from None
    meta = summary.meta
    names = [*("id", "point", "sample", "repeat"), *meta["parameter_columns"], *tail(summary.metrics)]
    data = {c: [r[c] for r in summary.rows] for c in names}
    for c in meta["parameter_columns"]:
        data[c] = _arrow_values(data[c], c in meta["json_columns"])
    table_ = pa.table(data)
    return table_.replace_schema_metadata({"microservo.sweep": json.dumps(meta)})


def write_parquet(summary: SweepSummary, path: str | Path) -> Path:
    """``results.parquet`` (atomically)."""
    import pyarrow.parquet as pq

    t = parquet_table(summary)
    return atomic_write_with(path, lambda tmp: pq.write_table(t, tmp))


def write_outputs(summary: SweepSummary) -> dict:
    """``sweep_summary.json``, the heat map and ``results.parquet`` into the sweep's folder; returns
    {what: path or a note why it is not there}."""
    out = summary.out_dir
    written = {"summary": write_json(out / SUMMARY_FILE, summary.as_dict())}
    hm = write_heatmap(summary, out / summary.heatmap.file_name)
    written["heatmap"] = hm if hm is not None else "no heat map: the sweep has fewer than two grid keys"
    try:
        written["parquet"] = write_parquet(summary, out / PARQUET_FILE)
    except SetupError as exc:
        written["parquet"] = f"no {PARQUET_FILE}: {exc}"
    return written
