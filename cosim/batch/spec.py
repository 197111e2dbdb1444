"""Sweep files: a scenario TOML plus a ``[sweep]`` table; read, checked (every problem at once) and enumerated into runs.

The file is a scenario (the base: every key as in a scenario file) with a ``[sweep]`` table::

    [sweep]
    repeats = 5            # seeds run.seed + 0 .. run.seed + repeats - 1 for every point and sample
    combine = "product"    # or "zip": the grid lists taken side by side (all of one length)
    accept = ["settling_time_s.p95 <= 0.133", "status.ok_fraction >= 1"]
    [sweep.grid]
    "optics.objective" = ["20X", "100X"]
    "stage.params.x.F_coulomb" = [2.5, 5.0]
    [sweep.sample]
    method = "sobol"       # or "lhs"
    count = 64
    seed = 7
    [sweep.sample.axes]
    "camera.read_noise_grey" = { uniform = [1.0, 3.0] }
    "stage.params.x.counts_per_mm" = { normal = [8000, 200] }

A *point* is one combination of the grid; its runs are the samples x the repeats, and the
acceptance statistics (:mod:`microservo.cosim.batch.accept`) are taken over them. The samples
(:mod:`microservo.cosim.batch.sampling`) are the same for every point (common random numbers).
Sampled values of integer keys are rounded. Every grid value and both ends of every sampled
range (the drawn extremes of a normal axis) are checked by building the scenario, and then
every run is built: each problem is reported under its sweep key path, all in one
:class:`~microservo.errors.ScenarioError`.

Enumeration is deterministic: points in grid order (the last key varies fastest), then samples,
then repeats; each run gets the id of :func:`microservo.cosim.batch.ids.run_id`.
"""
from __future__ import annotations

import dataclasses
import difflib
import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from microservo.cosim import scenario as scenario_mod
from microservo.cosim.batch import columns, keys, sampling
from microservo.cosim.batch.accept import Criterion, parse_criterion
from microservo.cosim.batch.ids import run_id
from microservo.cosim.scenario import Scenario
from microservo.errors import ScenarioError

SWEEP_KEYS = ("repeats", "combine", "accept", "grid", "sample")
SAMPLE_KEYS = ("method", "count", "seed", "axes")
COMBINES = ("product", "zip")
#: At most this many problems of single runs are listed (then how many more there are).
MAX_LISTED_RUN_PROBLEMS = 20
MAX_REPEATS = 100_000


@dataclass(frozen=True)
class GridAxis:
    """One ``[sweep.grid]`` entry: a key path and its values, as given."""

    key: str
    values: tuple


@dataclass(frozen=True)
class SampledAxis:
    """One ``[sweep.sample.axes]`` entry: ``uniform = [a, b]`` or ``normal = [a (mean), b (sd)]``."""

    key: str
    distribution: str
    a: float
    b: float
    integer: bool


@dataclass(frozen=True)
class Sampling:
    """``[sweep.sample]``: ``count`` points of ``method`` seeded by ``seed`` over ``axes``."""

    method: str
    count: int
    seed: int
    axes: tuple


@dataclass(frozen=True)
class RunTask:
    """One run of a sweep, everything a worker needs: the resolved scenario as plain data and where
    its relative paths start, and the row keys (id, point, sample, repeat, swept values, seed)."""

    id: str
    point: int
    sample: int
    repeat: int
    seed: int
    params: dict
    scenario: dict
    base_dir: str


@dataclass(frozen=True)
class Sweep:
    """A checked sweep file and its runs (module docstring)."""

    source: str
    base_dir: str
    text: str
    base: Scenario
    repeats: int
    combine: str
    grid: tuple
    sampling: Sampling | None
    accept: tuple
    points: tuple
    samples: tuple
    runs: tuple

    @property
    def grid_keys(self) -> list[str]:
        return [a.key for a in self.grid]

    @property
    def parameter_columns(self) -> list[str]:
        """The swept key paths, grid first, in file order: one result column each."""
        return self.grid_keys + ([a.key for a in self.sampling.axes] if self.sampling else [])

    @property
    def json_columns(self) -> list[str]:
        """Parameter columns holding a list or table value (stored as JSON text)."""
        return [a.key for a in self.grid if any(isinstance(v, (list, dict)) for v in a.values)]

    @property
    def metrics(self) -> tuple[str, ...]:
        """The metric columns of the sweep's rows (:mod:`microservo.cosim.batch.columns`): a step's or a task's."""
        return columns.metric_columns(self.base)

    @property
    def runs_per_point(self) -> int:
        return len(self.samples) * self.repeats

    def table(self) -> dict:
        """The ``[sweep]`` table as checked (plain data, every key given)."""
        out = {"repeats": self.repeats, "combine": self.combine, "accept": [c.text for c in self.accept],
               "grid": {a.key: list(a.values) for a in self.grid}}
        if self.sampling is not None:
            s = self.sampling
            out["sample"] = {"method": s.method, "count": s.count, "seed": s.seed,
                             "axes": {a.key: {a.distribution: [a.a, a.b]} for a in s.axes}}
        return out

    def fingerprint(self) -> str:
        """SHA-256 (hex) of the runs' (id, point, sample, repeat): equal for two sweeps of the same runs."""
        data = json.dumps([[t.id, t.point, t.sample, t.repeat] for t in self.runs], separators=(",", ":"))
        return hashlib.sha256(data.encode("ascii")).hexdigest()


def label(values: dict) -> str:
    """A point's grid values as ``key=value, ...`` ("all runs" without a grid)."""
    if not values:
        return "all runs"
    return ", ".join(f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in values.items())


def _where(key: str, part: str = "grid") -> str:
    return f'sweep.{part}."{key}"' if part != "sample" else f'sweep.sample.axes."{key}"'


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _unknown(where: str, key, known) -> str:
    close = difflib.get_close_matches(str(key), list(known), n=3)
    hint = f"did you mean {', '.join(close)}?" if close else f"known: {', '.join(known)}"
    return f"{where}.{key}: unknown key; {hint}"


def _dotted(table: dict, is_leaf, prefix: str = "") -> dict:
    """``{optics = {objective = [...]}}`` (what TOML makes of an unquoted ``optics.objective = [...]``)
    -> ``{"optics.objective": [...]}``; a table for which ``is_leaf`` holds is a value, not a level."""
    out = {}
    for key, value in table.items():
        if isinstance(value, dict) and value and not is_leaf(value):
            out.update(_dotted(value, is_leaf, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _check_grid(grid, combine: str, problems: list) -> list[tuple[keys.KeyPath, tuple]]:
    axes = []
    if not isinstance(grid, dict):
        problems.append(f"sweep.grid = {grid!r}: must be a table of key path = [values]")
        return axes
    for text, values in _dotted(grid, lambda v: False).items():
        key = keys.parse_key(text)
        if isinstance(key, str):
            problems.append(f"{_where(text)}: {key}")
            continue
        if not isinstance(values, list) or not values:
            problems.append(f"{_where(text)} = {values!r}: must be a non-empty list of values")
            continue
        axes.append((key, tuple(values)))
    if combine == "zip" and len({len(v) for _, v in axes}) > 1:
        lengths = ", ".join(f'"{k.text}" has {len(v)}' for k, v in axes)
        problems.append(f"sweep.combine = 'zip': every grid list must have the same length ({lengths})")
    return axes


def _check_axis(text, spec, problems: list) -> SampledAxis | None:
    key = keys.parse_key(text)
    if isinstance(key, str):
        problems.append(f"{_where(text, 'sample')}: {key}")
        return None
    kind = keys.numeric_kind(key)
    if kind is None:
        problems.append(f"{_where(text, 'sample')}: only a number can be sampled; give this key's values in "
                        "[sweep.grid]")
        return None
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in sampling.DISTRIBUTIONS:
        problems.append(f"{_where(text, 'sample')} = {spec!r}: must be {{ uniform = [lo, hi] }} or "
                        "{ normal = [mean, sd] }")
        return None
    dist, ab = next(iter(spec.items()))
    if not (isinstance(ab, list) and len(ab) == 2 and all(_is_number(v) for v in ab)):
        problems.append(f"{_where(text, 'sample')} = {spec!r}: {dist} takes two finite numbers, "
                        f"[{'lo, hi' if dist == 'uniform' else 'mean, sd'}]")
        return None
    a, b = float(ab[0]), float(ab[1])
    if dist == "uniform" and not a < b:
        problems.append(f"{_where(text, 'sample')} = {spec!r}: uniform = [lo, hi] needs lo < hi")
        return None
    if dist == "normal" and not b > 0:
        problems.append(f"{_where(text, 'sample')} = {spec!r}: normal = [mean, sd] needs sd > 0")
        return None
    return SampledAxis(key.text, dist, a, b, kind == "int")


def _check_sample(sample, grid_keys, problems: list) -> Sampling | None:
    if not isinstance(sample, dict):
        problems.append(f"sweep.sample = {sample!r}: must be a table (method, count, seed, axes)")
        return None
    n0 = len(problems)
    problems += [_unknown("sweep.sample", k, SAMPLE_KEYS) for k in sample if k not in SAMPLE_KEYS]
    method = sample.get("method", "sobol")
    if method not in sampling.METHODS:
        problems.append(f"sweep.sample.method = {method!r}: must be one of {', '.join(map(repr, sampling.METHODS))}")
    count = sample.get("count")
    if not _is_int(count) or count < 1:
        problems.append(f"sweep.sample.count = {count!r}: must be an integer >= 1 (the number of samples)")
    elif method == "sobol" and count & (count - 1):
        problems.append(f"sweep.sample.count = {count!r}: with method = 'sobol' it must be a power of 2 (Sobol' "
                        "points are balanced only then; 'lhs' takes any count)")
    seed = sample.get("seed", 0)
    if not _is_int(seed) or seed < 0:
        problems.append(f"sweep.sample.seed = {seed!r}: must be an integer >= 0")
    axes_in = sample.get("axes")
    axes = []
    if not isinstance(axes_in, dict) or not axes_in:
        problems.append(f"sweep.sample.axes = {axes_in!r}: must be a non-empty table of key path = "
                        "{ uniform = [lo, hi] } or { normal = [mean, sd] }")
    else:
        for text, spec in _dotted(axes_in, lambda v: any(k in sampling.DISTRIBUTIONS for k in v)).items():
            if text in grid_keys:
                problems.append(f"{_where(text, 'sample')}: also in [sweep.grid]; a key is either a grid or a "
                                "sampled axis")
                continue
            axis = _check_axis(text, spec, problems)
            if axis is not None:
                axes.append(axis)
    if len(problems) > n0:
        return None
    return Sampling(method, count, seed, tuple(axes))


def draw_samples(s: Sampling | None) -> tuple[dict, ...]:
    """The samples: per sample, sampled key path -> value (rounded for integer keys); one empty sample without axes."""
    if s is None:
        return ({},)
    u = sampling.unit_points(s.method, s.count, len(s.axes), s.seed)
    cols = [sampling.from_unit(u[:, j], a.distribution, a.a, a.b) for j, a in enumerate(s.axes)]
    out = []
    for i in range(s.count):
        out.append({a.key: int(round(float(c[i]))) if a.integer else float(c[i]) for a, c in zip(s.axes, cols)})
    return tuple(out)


def _scenario_problems(data: dict, source: str, base_dir) -> list[str]:
    try:
        scenario_mod.from_dict(data, source=source, base_dir=base_dir)
    except ScenarioError as exc:
        return exc.problems
    return []


def _value_problems(base: dict, grid, samp: Sampling | None, samples, source: str, base_dir) -> list[str]:
    """Every grid value, and every sampled axis at both ends (uniform) or its drawn extremes (normal),
    set alone on the base scenario and built."""
    out = []
    for key, values in grid:
        for i, v in enumerate(values):
            for p in _scenario_problems(keys.with_values(base, {key: v}), source, base_dir):
                out.append(f"{_where(key.text)}[{i}] = {v!r}: {p}")
    for axis in samp.axes if samp else ():
        drawn = [s[axis.key] for s in samples]
        uniform = axis.distribution == "uniform"
        for end in (axis.a, axis.b) if uniform else (min(drawn), max(drawn)):
            value = int(round(end)) if axis.integer else float(end)
            for p in _scenario_problems(keys.with_values(base, {keys.parse_key(axis.key): value}), source, base_dir):
                out.append(f"{_where(axis.key, 'sample')} = {{ {axis.distribution} = [{axis.a:g}, {axis.b:g}] }}, "
                           f"at its {'end' if uniform else 'drawn extreme'} {value!r}: {p}")
    return out


def from_dict(data: dict, source: str = "sweep", base_dir: str | Path = ".", text: str = "") -> Sweep:
    """Check a sweep file's plain data (as read from TOML) and enumerate its runs; all problems at once."""
    if not isinstance(data, dict):
        raise ScenarioError(["a sweep file must be a table of sections"], source)
    problems: list[str] = []
    table = data.get("sweep")
    base = {k: v for k, v in data.items() if k != "sweep"}
    base_scenario = None
    try:
        base_scenario = scenario_mod.from_dict(base, source=source, base_dir=base_dir)
    except ScenarioError as exc:
        problems += exc.problems
    if table is None:
        problems.append("sweep: missing; a sweep file is a scenario plus a [sweep] table naming what to vary "
                        "([sweep.grid], [sweep.sample], repeats, accept)")
        raise ScenarioError(problems, source)
    if not isinstance(table, dict):
        problems.append(f"sweep = {table!r}: must be a table [sweep]")
        raise ScenarioError(problems, source)
    problems += [_unknown("sweep", k, SWEEP_KEYS) for k in table if k not in SWEEP_KEYS]
    repeats = table.get("repeats", 1)
    if not _is_int(repeats) or not 1 <= repeats <= MAX_REPEATS:
        problems.append(f"sweep.repeats = {repeats!r}: must be an integer in 1..{MAX_REPEATS} (seeds run.seed + 0 "
                        "... run.seed + repeats - 1)")
    combine = table.get("combine", "product")
    if combine not in COMBINES:
        problems.append(f"sweep.combine = {combine!r}: must be one of {', '.join(map(repr, COMBINES))}")
    accept_in = table.get("accept", [])
    # the metric names are checked against the base's columns (not when the base itself has problems)
    metrics = columns.metric_columns(base_scenario) if base_scenario is not None else None
    criteria: list[Criterion] = []
    if not isinstance(accept_in, list):
        problems.append(f"sweep.accept = {accept_in!r}: must be a list of criteria such as "
                        "[\"settling_time_s.p95 <= 0.133\"]")
    else:
        for i, c in enumerate(accept_in):
            parsed = parse_criterion(c, metrics)
            if isinstance(parsed, str):
                problems.append(f"sweep.accept[{i}] = {c!r}: {parsed}")
            else:
                criteria.append(parsed)
    grid = _check_grid(table.get("grid", {}), combine, problems)
    samp = _check_sample(table["sample"], {k.text for k, _ in grid}, problems) if "sample" in table else None
    samples = draw_samples(samp) if "sample" not in table or samp is not None else ()
    if base_scenario is not None:
        problems += _value_problems(base, grid, samp, samples, source, base_dir)
    if problems:
        raise ScenarioError(problems, source)

    key_of = {k.text: k for k, _ in grid}
    key_of.update({a.key: keys.parse_key(a.key) for a in (samp.axes if samp else ())})
    if combine == "zip" and grid:
        combos = list(zip(*(v for _, v in grid)))
    else:
        combos = list(itertools.product(*(v for _, v in grid)))
    points = tuple({k.text: v for (k, _), v in zip(grid, combo)} for combo in combos)
    runs, run_problems, seen = [], [], {}
    task_dir = str(Path(base_dir).resolve())  # a worker may start elsewhere
    for p, pv in enumerate(points):
        for s, sv in enumerate(samples):
            values = {**pv, **sv}
            data_ps = keys.with_values(base, {key_of[k]: v for k, v in values.items()})
            try:
                sc = scenario_mod.from_dict(data_ps, source=source, base_dir=base_dir)
            except ScenarioError as exc:
                run_problems.append(f"sweep point {p} ({label(pv)}), sample {s}: " + "; ".join(exc.problems))
                continue
            for r in range(repeats):
                sc_r = dataclasses.replace(sc, run=dataclasses.replace(sc.run, seed=sc.run.seed + r))
                rid = run_id(sc_r)
                if rid in seen:
                    run_problems.append(f"sweep point {p} ({label(pv)}), sample {s}, repeat {r} is the same run as "
                                        f"{seen[rid]} (id {rid}): two grid values resolve to one scenario")
                    continue
                seen[rid] = f"point {p}, sample {s}, repeat {r}"
                runs.append(RunTask(rid, p, s, r, sc_r.run.seed, dict(values), sc_r.to_dict(resolve_q=False),
                                    task_dir))
    if run_problems:
        more = len(run_problems) - MAX_LISTED_RUN_PROBLEMS
        problems += run_problems[:MAX_LISTED_RUN_PROBLEMS]
        if more > 0:
            problems.append(f"... and {more} more run(s) with problems")
        raise ScenarioError(problems, source)
    return Sweep(source, str(base_dir), text, base_scenario, repeats, combine,
                 tuple(GridAxis(k.text, v) for k, v in grid), samp, tuple(criteria), points, samples, tuple(runs))


def load(path: str | Path) -> Sweep:
    """Read and check a sweep file (relative paths in it start at its folder)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError([f"file not found: {p}"], str(p)) from None
    except OSError as exc:
        raise ScenarioError([f"cannot read {p}: {exc.strerror}"], str(p)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError([f"not valid TOML: {exc}"], str(p)) from None
    return from_dict(data, source=str(p), base_dir=p.parent, text=text)
