"""Plain-assert regression tests of your own designs, for pytest (or any test runner).

::

    from microservo.testing import assert_settles, assert_matches_baseline

    def test_my_rig_settles():
        assert_settles("rigs/my_rig.toml", within_s=0.15, overshoot_pct=5.0)

    def test_my_rig_matches_its_baseline():
        assert_matches_baseline("rigs/my_rig.toml", "rigs/baseline.toml")

Each runs the scenario (a scenario file, a built-in scenario's name, or a loaded
:class:`~microservo.cosim.scenario.Scenario`) and raises :class:`ScenarioAssertionError` (an
``AssertionError``) whose message names the metric, the measured value, the limit and the folder the
run's files (CSV, plots) were written to. The ``microservo_run`` fixture (the pytest plugin
:mod:`microservo.testing.plugin`, registered on install) runs a scenario into the test's own temporary
folder.
"""
from __future__ import annotations

import math
import tempfile
from pathlib import Path

from microservo.analysis import check as _check

__all__ = ["RunOutcome", "ScenarioAssertionError", "assert_matches_baseline", "assert_settles", "run"]


class ScenarioAssertionError(AssertionError):
    """A scenario's run missed a limit or its baseline; the message says which, by how much, and where the run's
    files are."""


class RunOutcome:
    """A finished run: ``metrics`` (the check's), ``summary`` (summary.json's), ``out_dir`` (its files),
    ``curves`` (the recorded signals, :mod:`microservo.analysis.signals`) and ``t_s`` (their frame times)."""

    def __init__(self, measurement: _check.Measurement):
        self._m = measurement
        self.name = measurement.name
        self.metrics = dict(measurement.metrics)
        self.summary = dict(measurement.summary)
        self.out_dir = Path(measurement.out_dir) if measurement.out_dir else None
        self.curves = dict(measurement.curves)
        self.t_s = measurement.t_s

    @property
    def status(self) -> str:
        return self.summary["status"]

    def __repr__(self) -> str:
        return f"RunOutcome({self.name!r}, status={self.status!r}, metrics={self.metrics}, out_dir={self.out_dir})"


def _source(scenario, name: str | None = None) -> _check.Source:
    from microservo.cosim.scenario import Scenario

    if isinstance(scenario, _check.Source):
        return scenario
    if isinstance(scenario, Scenario):
        return _LoadedSource(name or "scenario", scenario)
    text = str(scenario)
    if text in _check.BUILTIN_SCENARIOS:
        return _check.builtin_source(text)
    path = Path(text)
    if not path.is_file():
        raise FileNotFoundError(2, "no such scenario file (nor a built-in scenario's name)", text)
    return _check.Source(name or path.stem, path=str(path))


class _LoadedSource(_check.Source):
    def __init__(self, name, scenario):
        super().__init__(name)
        object.__setattr__(self, "_scenario", scenario)

    def load(self):
        return self._scenario


def run(scenario, out_dir: str | Path | None = None, *, name: str | None = None,
        signals=("error_norm_px",)) -> RunOutcome:
    """Run ``scenario`` with its files in ``out_dir`` (a new temporary folder when None): :class:`RunOutcome`."""
    src = _source(scenario, name)
    out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix=f"microservo-{src.name}-"))
    return RunOutcome(_check.measure(src, out, signals, keep_run=False))


def _outcome(scenario, out_dir, name) -> RunOutcome:
    return scenario if isinstance(scenario, RunOutcome) else run(scenario, out_dir, name=name)


def assert_settles(scenario, within_s: float | None = None, overshoot_pct: float | None = None,
                   steady_state_error_um: float | None = None, *, out_dir: str | Path | None = None,
                   name: str | None = None) -> RunOutcome:
    """Run ``scenario`` (or take a :class:`RunOutcome`) and assert that it ran to the end and settled: within
    ``within_s`` seconds, with at most ``overshoot_pct`` % overshoot and ``steady_state_error_um`` µm of
    steady-state error, each where given. Returns the outcome."""
    res = _outcome(scenario, out_dir, name)
    where = f"run files in {res.out_dir}" if res.out_dir else "run files not kept"
    if res.status != "ok":
        raise ScenarioAssertionError(f"{res.name}: the run stopped ({res.status}: {res.summary.get('message')}); {where}")
    problems = []
    for metric, limit in (("settling_time_s", within_s), ("overshoot_pct", overshoot_pct),
                          ("steady_state_error_um", steady_state_error_um)):
        if limit is None:
            continue
        value = res.metrics.get(metric, math.nan)
        if not (value <= limit):
            shown = "nan (did not settle)" if math.isnan(value) else f"{value:.6g}"
            problems.append(f"{metric} = {shown}, limit {limit:g}")
    if problems:
        raise ScenarioAssertionError(f"{res.name}: " + "; ".join(problems) + f"; {where}")
    return res


def assert_matches_baseline(scenario, baseline: str | Path, *, name: str | None = None,
                            out_dir: str | Path | None = None, tolerance_s: float | None = None) -> RunOutcome:
    """Run ``scenario`` and compare it with its record in ``baseline`` (written by ``microservo check
    --update``): every metric within its tolerance and every tube held, as ``microservo check`` judges them.
    The scenario is looked up in the baseline by ``name`` (default: the file's stem, or the built-in's name).
    Returns the outcome."""
    src = _source(scenario, name)
    out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix=f"microservo-{src.name}-"))
    base = _check.load_baseline(baseline)
    if src.name not in base.scenarios:
        raise ScenarioAssertionError(f"{src.name}: not in baseline {baseline} (it holds {', '.join(base.scenarios)}); "
                                     "add it with `microservo check --update`")
    signals = base.scenarios[src.name]["signals"] or ("error_norm_px",)
    meas = _check.measure(src, out, signals, keep_run=False)
    res = _check.run_check(baseline, [src.name], tolerance_s, measurements={src.name: meas},
                           sources=[src] if src.path else None)
    if res.failures:
        notes = "".join(f"\n  note: {n}" for n in res.notes)
        raise ScenarioAssertionError("\n  ".join([f"{src.name} does not match baseline {baseline} (run files in {out}):",
                                                  *res.failures]) + notes)
    return RunOutcome(meas)
