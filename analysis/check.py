"""Regression checks of settling time and the step response: scenarios run against a baseline the user owns.

A baseline (TOML; the committed ``analysis/data/baseline.toml`` for the built-in scenarios) records, per
scenario, where it comes from (the override list of a built-in scenario, or the path of the user's
scenario file relative to the baseline), the resolved scenario (every key, ``scenario.dumps``) with its
SHA-256, the SHA-256 of its stage FMU file, the measured metrics, and the reference curves of the signals
it tubes (:mod:`microservo.analysis.signals`), stored as CSV beside the baseline
(``<baseline>.curves/<scenario>.csv``). ``[tolerances.<metric>]`` give each metric's absolute
``value`` and ``relative`` part with the reason for them, ``[tubes.<signal>]`` each tube's ``value``
(the signal's unit) and ``time_s``; a scenario may override either in its own ``tolerances`` and
``tubes`` tables.

:func:`run_check` runs the scenarios and compares: a metric passes when ``|measured - baseline| <=
value + relative |baseline|`` (NaN, did not settle, agrees only with NaN); a tube when every sample
lies in the reference's tube (:mod:`microservo.analysis.tubes`).

A built-in scenario whose overrides or resolved keys differ from the baseline's is refused (a default
changed: the error names the keys; keys added to the schema since are accepted with a note). A user's
scenario whose resolved content or FMU file changed since its baseline is compared all the same and
reported as changed (the keys, or the FMU's hashes), so a deliberate change of the rig shows both what
changed and what it did to the metrics.

The built-in scenarios (:data:`BUILTIN_SCENARIOS`) are override lists on the defaults, so they exist
in the installed package; ``microservo report`` uses the same dict. The thermal hold of
``examples/thermal_hold.toml`` runs 90 s simulated; the check runs it shortened to 20 s
(``thermal_hold_20s``): one time constant, 63 % of the growth, already many pixels of encoder-only
drift at 500X against the servo's 1 px hold.
"""
from __future__ import annotations

import csv
import hashlib
import io
import math
import os
import time
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import tomli_w

from microservo.analysis import signals as signals_mod
from microservo.analysis.tubes import TubeResult, tube_check
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.output.files import atomic_write_text
from microservo.cosim.output.run import run_and_write
from microservo.cosim.output.task_files import task_figures
from microservo.cosim.output.terminal import format_table
from microservo.cosim.output.terminal import progress as progress_bar
from microservo.errors import InputError
from microservo.fmus.build import fmu_file as built_fmu

#: Named scenarios as overrides of the defaults (the paper's 100X step): the paper's four
#: objectives and the thermal hold of examples/thermal_hold.toml (full and shortened).
_THERMAL = ("optics.objective=500X", "step.px=0.0", "thermal.dT_K=2.0", "thermal.tau_s=20.0")
BUILTIN_SCENARIOS: dict[str, tuple[str, ...]] = {
    "paper_20x": ("optics.objective=20X",),
    "paper_100x": ("optics.objective=100X",),
    "paper_200x": ("optics.objective=200X",),
    "paper_500x": ("optics.objective=500X",),
    "thermal_hold": (*_THERMAL, "run.duration_s=90.0"),
    "thermal_hold_20s": (*_THERMAL, "run.duration_s=20.0"),
}
#: What ``microservo check --update`` writes when no scenario is named.
DEFAULT_CHECK_SCENARIOS = ("paper_20x", "paper_100x", "paper_200x", "paper_500x", "thermal_hold_20s")

#: Metrics a baseline may hold: unit and meaning. Step scenarios get the first three,
#: thermal ones the steady-state error and the last two.
METRICS: dict[str, str] = {
    "settling_time_s": "s, first frame from which the step stays within max(2 %, deadband) (microservo.cosim.metrics)",
    "overshoot_pct": "%, beyond the target along the step",
    "steady_state_error_um": "µm, true feature error over the last frames (microservo.cosim.output.run.summarize)",
    "visual_servo_max_error_px": "px, the servo's largest true error while holding against thermal growth",
    "encoder_only_drift_um": "µm, true drift of encoder-only positioning over the run (microservo.cosim.loop.thermal)",
    "task_time_s": "s, a task's simulated time, its phases end to end (microservo.cosim.task)",
    "placement_error_um": "µm, the part's final lateral distance from its place (true)",
    "placement_height_error_um": "µm, the part's height against the asked gap when it was released (true; nan: "
                                 "never released)",
    "phase_time_s": "s, per phase (phase.<name>.time_s): how long it took",
    "phase_error_um": "µm, per servo or verify phase (phase.<name>.error_um): its measured error when it ended",
}
STEP_METRICS = ("settling_time_s", "overshoot_pct", "steady_state_error_um")
#: The metric kinds a task's metrics are named after: one per phase, ``phase.<name>.<quantity>``.
PHASE_METRICS = {"time_s": "phase_time_s", "error_um": "phase_error_um"}
THERMAL_METRICS = ("steady_state_error_um", "visual_servo_max_error_px", "encoder_only_drift_um")

#: Default tolerances and why; ``--update`` keeps a baseline's own when it has them.
DEFAULT_TOLERANCES: dict[str, tuple[float, str]] = {
    "settling_time_s": (0.0334, "one vision frame (1/30 s, rounded up): settling is read on the 30 Hz frame grid, "
                                "so a change shows as whole frames; seeded runs repeat exactly on one machine and one "
                                "frame absorbs a band crossing moved by floating-point differences between platforms; "
                                "two frames (2/3 of the paper's 0.1 s) is a regression"),
    "overshoot_pct": (1.0, "%-points: half the settling band (the 1 px deadband is 2 % of the 50 px step); the paper's "
                           "response is critically damped, and one more %-point is half a pixel past the target"),
    "steady_state_error_um": (0.1, "the deadband lets the stage stop anywhere within 1 px (4.375 µm at 20X, 0.175 µm "
                                   "at 500X); 0.1 µm is under one encoder count (0.125 µm) and under a 500X deadband, "
                                   "so a moved stopping point shows at every objective"),
    "visual_servo_max_error_px": (0.25, "a quarter of the 1 px deadband: the hold's worst error is the deadband plus "
                                        "tracking noise (~0.05 px rms) and one frame of drift"),
    "encoder_only_drift_um": (0.05, "the drift is the FMU's closed form alpha L dT(t) (~3 µm after 20 s); 0.05 µm is "
                                    "under half an encoder count and under 2 % of it"),
    "task_time_s": (0.0667, "two vision frames: each servo phase ends on the 30 Hz frame grid, and one phase "
                            "ending a frame later on another platform moves the task's end by one frame"),
    "placement_error_um": (0.1, "under one encoder count of the stage (0.125 µm) and a fifth of a 0.5 µm placement "
                                "tolerance: a placement that moved by more is a change"),
    "placement_height_error_um": (0.05, "a fiftieth of the 500X depth of field (2.2 µm): depth from focus repeats "
                                        "to a few nm on one seed"),
    "phase_time_s": (0.0334, "one vision frame, as the settling time"),
    "phase_error_um": (0.1, "the deadband lets a servo phase end anywhere within its tolerance; 0.1 µm is under "
                            "a 500X deadband"),
}

#: The baseline format this version writes; it reads these.
BASELINE_FORMAT = 2
READ_FORMATS = (1, 2)

#: Default tube tolerances by the signal's unit (its name's ending): (value, time_s, why).
DEFAULT_TUBE_TOLERANCES: dict[str, tuple[float, float, str]] = {
    "_px": (1.0, 0.0, "the 1 px deadband, at the same frame times (the vision loop runs on the same 30 Hz grid "
                      "every run): where inside the deadband the loop stops is decided by sub-pixel noise, which "
                      "floating-point differences between platforms may move; a response that rises or settles "
                      "differently leaves the tube by more"),
    "_um": (0.1, 0.0, "under one encoder count of the built-in stage (0.125 µm), at the same frame times"),
    "_mm_s": (0.01, 0.0, "10 µm/s: a hundredth of a typical step's command, at the same frame times"),
}


def default_baseline_path() -> Path:
    """The committed baseline shipped in the package (``analysis/data/baseline.toml``)."""
    return Path(str(resources.files("microservo.analysis") / "data" / "baseline.toml"))


# ---------------------------------------------------------------------------------------------- scenarios

@dataclass(frozen=True)
class Source:
    """Where a checked scenario comes from: a built-in's ``overrides``, or the user's scenario file ``path``."""

    name: str
    overrides: tuple | None = None
    path: str | None = None

    def load(self):
        """The validated scenario."""
        if self.path is not None:
            return scenario_mod.load(self.path)
        return scenario_mod.load(None, list(self.overrides))


def scenario_of(name: str):
    """The built-in scenario ``name`` (a validated ``microservo.cosim.scenario.Scenario``)."""
    if name not in BUILTIN_SCENARIOS:
        raise InputError(f"scenario {name!r}: unknown; built-in scenarios: {', '.join(BUILTIN_SCENARIOS)}")
    return scenario_mod.load(None, list(BUILTIN_SCENARIOS[name]))


def builtin_source(name: str) -> Source:
    if name not in BUILTIN_SCENARIOS:
        raise InputError(f"scenario {name!r}: unknown; built-in scenarios: {', '.join(BUILTIN_SCENARIOS)}, "
                         "or give a scenario file or a folder of them")
    return Source(name, overrides=tuple(BUILTIN_SCENARIOS[name]))


def discover(items: Sequence[str]) -> list[Source]:
    """The scenarios named on the command line: built-in names, scenario files, and folders (their ``*.toml``
    files that are scenarios, not sweeps, in name order). A file's scenario is named by its stem; two of one
    name are refused."""
    out: list[Source] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            files = [f for f in sorted(p.glob("*.toml")) if not _is_sweep(f)]
            if not files:
                raise InputError(f"{item}: a folder with no scenario files (*.toml) in it")
            out += [Source(f.stem, path=str(f)) for f in files]
        elif p.suffix == ".toml" or p.exists():
            if not p.is_file():
                raise InputError(f"{item}: no such scenario file")
            out.append(Source(p.stem, path=str(p)))
        else:
            out.append(builtin_source(item))
    seen: dict[str, Source] = {}
    for src in out:
        if src.name in seen:
            raise InputError(f"two scenarios are named {src.name!r} ({seen[src.name].path or 'built in'} and "
                             f"{src.path or 'built in'}); a baseline names each scenario once: rename a file")
        seen[src.name] = src
    return out


def _is_sweep(path: Path) -> bool:
    try:
        return "sweep" in tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False


def scenario_hash(scenario) -> str:
    """SHA-256 (hex) of the resolved scenario (:func:`resolved_of`, as TOML)."""
    return hashlib.sha256(tomli_w.dumps(resolved_of(scenario)).encode("utf-8")).hexdigest()


def resolved_of(scenario) -> dict:
    """The resolved scenario as plain TOML data (every key, defaults filled in). The stage FMU (or SSP) is named
    by its file name (its contents are :func:`fmu_hash`'s), so a checkout in another folder resolves the same."""
    data = tomllib.loads(scenario_mod.dumps(scenario))
    for key in ("fmu", "ssp"):
        path = data.get("stage", {}).get(key)
        if path:
            data["stage"][key] = Path(path).name
    return data


def fmu_file(scenario) -> Path | None:
    """The scenario's stage FMU (or SSP) file, or None for the built-in stage (an FMU named by its source
    folder: the .fmu built from it)."""
    stage = tomllib.loads(scenario_mod.dumps(scenario)).get("stage", {})
    path = stage.get("ssp") or stage.get("fmu")
    return built_fmu(Path(path)) if path else None


def fmu_hash(scenario) -> str | None:
    """SHA-256 (hex) of the scenario's stage FMU file, or None for the built-in stage."""
    path = fmu_file(scenario)
    if path is None:
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _flat(d: dict, prefix: str = "") -> dict:
    """``section.key`` (and ``section.table.key`` for a table inside a section, e.g. ``stage.params``) -> value."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def scenario_diff(recorded: dict, current: dict) -> tuple[list[str], list[str]]:
    """``(changed, added)``: ``section.key`` entries recorded with another value or no longer
    present (as ``"key: recorded -> now"``), and keys present now that the record lacks."""
    a, b = _flat(recorded), _flat(current)
    changed = [f"{k}: {a[k]!r} -> {b[k]!r}" if k in b else f"{k}: {a[k]!r} -> (no such key)"
               for k in a if k not in b or a[k] != b[k]]
    return changed, [k for k in b if k not in a]


def parse_names(text: str | None, known: Iterable[str] | None = None) -> list[str] | None:
    """A comma-separated list of scenario names, each checked against ``known`` (built-ins by default)."""
    if text is None:
        return None
    known = list(BUILTIN_SCENARIOS if known is None else known)
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise InputError(f"--scenarios {text!r}: unknown scenario(s) {', '.join(bad) or '(none given)'}; "
                         f"known: {', '.join(known)}")
    return names


def parse_signals(text: str | None) -> list[str] | None:
    """A comma-separated list of signal names (:data:`microservo.analysis.signals.SIGNALS`); ``none``: no curves."""
    if text is None:
        return None
    if text.strip() == "none":
        return []
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = signals_mod.unknown_signals(names)
    if bad or not names:
        raise InputError(f"--signals {text!r}: unknown signal(s) {', '.join(bad) or '(none given)'}; "
                         f"known: {', '.join(signals_mod.SIGNALS)}")
    return names


# -------------------------------------------------------------------------------------------- measurement

@dataclass(frozen=True)
class Measurement:
    """One scenario's run: the metrics the check compares (units in the metric names), its summary, the
    signals' curves (``t_s``, name -> values), the folder its files went to (or None), its wall time, and
    the scenario's identity (resolved data, its hash, the FMU's hash)."""
    name: str
    scenario: object
    metrics: dict
    summary: dict
    run: object = field(repr=False, default=None)
    t_s: np.ndarray = field(repr=False, default=None)
    curves: dict = field(repr=False, default_factory=dict)
    out_dir: str | None = None
    seconds: float = 0.0
    scenario_sha256: str = ""
    fmu_sha256: str | None = None
    source: Source | None = None


def metric_kind(metric: str) -> str | None:
    """The kind of ``metric`` (a key of :data:`METRICS`): itself, or for ``phase.<name>.<quantity>`` the phase
    metric of that quantity; None when it is neither."""
    if metric in METRICS:
        return metric
    if metric.startswith("phase."):
        return PHASE_METRICS.get(metric.rsplit(".", 1)[-1])
    return None


def task_metrics(scenario, summary: dict) -> dict:
    """A task's metrics (``task.json``, :func:`microservo.cosim.output.task_files.task_summary`): its time, the
    placement's errors, and per phase of the scenario its time and, for servo and verify phases, its error
    (nan for a phase the task did not reach)."""
    fig = task_figures(summary, [p.name for p in scenario.task])
    out = {k: fig[k] for k in ("task_time_s", "placement_error_um", "placement_height_error_um")}
    ran = {p["name"]: p for p in summary["phases"]}
    for phase in scenario.task:
        p = ran.get(phase.name)
        out[f"phase.{phase.name}.time_s"] = fig["phase_time_s"][phase.name]
        if phase.kind in ("servo", "verify"):
            out[f"phase.{phase.name}.error_um"] = math.nan if p is None else float(math.hypot(*p["error_um"]))
    return out


def metrics_of(summary: dict) -> dict:
    """The check's metrics from a run summary (``cmd_run``-style, with ``thermal`` when it ran)."""
    if "thermal" in summary:
        th = summary["thermal"]
        return {"steady_state_error_um": float(summary["steady_state_error_um"]),
                "visual_servo_max_error_px": float(th["visual_servo_max_error_px"]),
                "encoder_only_drift_um": float(th["encoder_only_drift_um"])}
    return {k: _num(summary[k]) for k in STEP_METRICS}


def _num(v) -> float:
    return math.nan if v is None else float(v)


def measure(source: Source | str, out_dir: str | Path | None = None, signals=signals_mod.DEFAULT_SIGNALS,
            keep_run: bool = True) -> Measurement:
    """Run one scenario (a :class:`Source`, or a built-in's name) and collect its metrics and the curves of
    ``signals``; its files go to ``out_dir`` when given."""
    src = builtin_source(source) if isinstance(source, str) else source
    sc = src.load()
    start = time.perf_counter()
    if sc.task:  # a task: its metrics per phase, no curves
        from microservo.cosim.output.task_files import run_task_and_write, task_summary

        summary = task_summary(run_task_and_write(sc, out_dir))
        return Measurement(src.name, sc, task_metrics(sc, summary), summary, None, np.empty(0), {},
                           None if out_dir is None else str(out_dir), time.perf_counter() - start, scenario_hash(sc),
                           fmu_hash(sc), src)
    res = run_and_write(sc, out_dir)
    seconds = time.perf_counter() - start
    t, curves = signals_mod.run_signals(res.run, list(signals))
    return Measurement(src.name, sc, metrics_of(res.summary), res.summary, res.run if keep_run else None, t, curves,
                       None if out_dir is None else str(out_dir), seconds, scenario_hash(sc), fmu_hash(sc), src)


def _measure_task(source: Source, out_dir, signals) -> Measurement:
    """:func:`measure` in a pool's worker (the run's record stays there)."""
    return measure(source, out_dir, signals, keep_run=False)


def measure_all(names: Sequence[Source | str], progress: bool = False, out_dir: str | Path | None = None,
                signals: dict | Sequence | None = None, workers: int | None = None,
                scheduler: str | None = None) -> dict[str, Measurement]:
    """:func:`measure` of each scenario (by name, in order), with a progress bar; ``workers`` > 1 runs them on a
    local process pool, ``scheduler`` on a Dask cluster (:func:`microservo.cosim.batch.executor.open_pool`).
    ``out_dir``: each run's files in ``out_dir/<name>``. ``signals``: the signals to record, one list for all
    or a dict by name (default :data:`signals.DEFAULT_SIGNALS`)."""
    sources = [builtin_source(n) if isinstance(n, str) else n for n in names]

    def sig(src):
        if isinstance(signals, dict):
            return tuple(signals.get(src.name, signals_mod.DEFAULT_SIGNALS))
        return tuple(signals_mod.DEFAULT_SIGNALS if signals is None else signals)

    def where(src):
        return None if out_dir is None else str(Path(out_dir) / src.name)

    out: dict[str, Measurement] = {}
    bar = progress_bar(len(sources), "check", "scenario", enabled=progress)
    if scheduler is not None or (workers is not None and workers > 1 and len(sources) > 1):
        from microservo.cosim.batch.executor import open_pool

        with open_pool(scheduler, workers) as pool:
            futures = {src.name: pool.executor.submit(_measure_task, src, where(src), sig(src)) for src in sources}
            for src in sources:
                out[src.name] = futures[src.name].result()
                bar.update(1)
    else:
        for src in sources:
            out[src.name] = measure(src, where(src), sig(src))
            bar.update(1)
    bar.close()
    return out


# ---------------------------------------------------------------------------------------------- baseline

@dataclass(frozen=True)
class Baseline:
    """A parsed baseline: tolerances (metric -> absolute value) with their relative parts and reasons, tube
    tolerances (signal -> (value, time_s, why)), and per-scenario records."""
    path: str
    tolerances: dict
    reasons: dict
    scenarios: dict     # name -> {"overrides" | "source", "scenario_sha256", "fmu_sha256", "metrics", ...}
    relative: dict = field(default_factory=dict)
    tubes: dict = field(default_factory=dict)

    @property
    def folder(self) -> Path:
        return Path(self.path).resolve().parent


def _number(where: str, v, minimum=0.0) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v >= minimum and math.isfinite(v)):
        raise InputError(f"{where} = {v!r}: must be a finite number >= {minimum:g}")
    return float(v)


def _tolerance(where: str, t) -> tuple[float, float, str]:
    """(absolute, relative, why) of a ``[tolerances.<metric>]`` table (or a bare number)."""
    if not isinstance(t, dict):
        return _number(f"{where}.value", t), 0.0, ""
    unknown = sorted(set(t) - {"value", "relative", "why"})
    if unknown:
        raise InputError(f"{where}: unknown key(s) {', '.join(unknown)}; a tolerance has value, relative and why")
    return (_number(f"{where}.value", t.get("value", 0.0)), _number(f"{where}.relative", t.get("relative", 0.0)),
            str(t.get("why", "")))


def _tube_tolerance(where: str, t) -> tuple[float, float, str]:
    if not isinstance(t, dict):
        raise InputError(f"{where}: must be a table with value (the signal's unit), time_s and why")
    unknown = sorted(set(t) - {"value", "time_s", "why"})
    if unknown:
        raise InputError(f"{where}: unknown key(s) {', '.join(unknown)}; a tube has value, time_s and why")
    return (_number(f"{where}.value", t.get("value", 0.0)), _number(f"{where}.time_s", t.get("time_s", 0.0)),
            str(t.get("why", "")))


def default_tube_tolerance(signal: str) -> tuple[float, float, str]:
    """The default tube of ``signal``, by its unit (:data:`DEFAULT_TUBE_TOLERANCES`)."""
    for suffix, tol in DEFAULT_TUBE_TOLERANCES.items():
        if signal.endswith(suffix):
            return tol
    raise InputError(f"signal {signal!r}: no default tube for its unit; give [tubes.{signal}] in the baseline")


def load_baseline(path: str | Path) -> Baseline:
    """Read and validate a baseline file; every problem raises :class:`InputError` naming it."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"baseline {p}: file not found (write one with `microservo check --update --baseline {p}`)") from None
    except IsADirectoryError:
        raise InputError(f"baseline {p}: is a folder, not a baseline file") from None
    except OSError as exc:
        raise InputError(f"baseline {p}: cannot read it: {exc.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"baseline {p}: not valid TOML: {exc}") from None
    except (ValueError, RecursionError):
        raise InputError(f"baseline {p}: not a baseline (a number of thousands of digits, or nested thousands "
                         "deep)") from None
    if data.get("format") not in READ_FORMATS:
        raise InputError(f"baseline {p}: format = {data.get('format')!r}; this version reads format "
                         f"{' or '.join(map(str, READ_FORMATS))}")
    tol_raw, scen_raw, tube_raw = data.get("tolerances"), data.get("scenarios"), data.get("tubes", {})
    if not isinstance(tol_raw, dict) or not tol_raw:
        raise InputError(f"baseline {p}: missing [tolerances] table (one [tolerances.<metric>] with value and why)")
    if not isinstance(scen_raw, dict) or not scen_raw:
        raise InputError(f"baseline {p}: missing [scenarios] table (one [scenarios.<name>] per scenario)")
    if not isinstance(tube_raw, dict):
        raise InputError(f"baseline {p}: tubes must be a table of [tubes.<signal>] tables")
    # a baseline written before a metric existed takes that metric's default tolerance
    tolerances = {m: v for m, (v, _) in DEFAULT_TOLERANCES.items() if m not in tol_raw}
    reasons = {m: w for m, (_, w) in DEFAULT_TOLERANCES.items() if m not in tol_raw}
    relative, tubes = {}, {}
    for metric, t in tol_raw.items():
        if metric not in METRICS:
            raise InputError(f"baseline {p}: tolerances.{metric}: unknown metric; known: {', '.join(METRICS)}")
        tolerances[metric], relative[metric], reasons[metric] = _tolerance(f"baseline {p}: tolerances.{metric}", t)
    for signal, t in tube_raw.items():
        if signal not in signals_mod.SIGNALS:
            raise InputError(f"baseline {p}: tubes.{signal}: unknown signal; known: {', '.join(signals_mod.SIGNALS)}")
        tubes[signal] = _tube_tolerance(f"baseline {p}: tubes.{signal}", t)
    scenarios = {name: _record(p, name, rec, tolerances) for name, rec in scen_raw.items()}
    return Baseline(str(p), tolerances, reasons, scenarios, relative, tubes)


def _record(p: Path, name: str, rec, tolerances: dict) -> dict:
    where = f"baseline {p}: scenarios.{name}"
    if not isinstance(rec, dict):
        raise InputError(f"{where}: must be a table with overrides (or source), scenario_sha256 and [metrics]")
    ov, src, h, metrics = rec.get("overrides"), rec.get("source"), rec.get("scenario_sha256"), rec.get("metrics")
    if src is None and ov is None:
        raise InputError(f"{where}: has neither overrides (a built-in scenario) nor source (a scenario file)")
    if src is not None and not isinstance(src, str):
        raise InputError(f"{where}.source = {src!r}: must be the scenario file's path, relative to the baseline")
    if ov is not None and (not isinstance(ov, list) or not all(isinstance(o, str) for o in ov)):
        raise InputError(f"{where}.overrides = {ov!r}: must be a list of \"section.key=value\" strings")
    if not isinstance(h, str) or len(h) != 64:
        raise InputError(f"{where}.scenario_sha256 = {h!r}: must be the 64-hex-digit hash of the resolved scenario")
    fh = rec.get("fmu_sha256")
    if fh is not None and (not isinstance(fh, str) or len(fh) != 64):
        raise InputError(f"{where}.fmu_sha256 = {fh!r}: must be the 64-hex-digit hash of the stage FMU file")
    if not isinstance(metrics, dict) or not metrics:
        raise InputError(f"{where}.metrics: missing or empty; give at least one of {', '.join(METRICS)}")
    own_raw = rec.get("tolerances", {})
    if not isinstance(own_raw, dict):
        raise InputError(f"{where}.tolerances: must be a table of [scenarios.{name}.tolerances.<metric>] tables")
    own = {}
    for m, t in own_raw.items():
        if metric_kind(m) is None:
            raise InputError(f"{where}.tolerances.{m}: unknown metric; known: {', '.join(METRICS)}, "
                             "phase.<name>.time_s, phase.<name>.error_um")
        own[m] = _tolerance(f"{where}.tolerances.{m}", t)
    for m, v in metrics.items():
        if metric_kind(m) is None:
            raise InputError(f"{where}.metrics.{m}: unknown metric; known: {', '.join(METRICS)}, "
                             "phase.<name>.time_s, phase.<name>.error_um")
        if metric_kind(m) not in tolerances and m not in own:
            raise InputError(f"{where}.metrics.{m}: no tolerance for it in [tolerances.{m}]")
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise InputError(f"{where}.metrics.{m} = {v!r}: must be a number (nan: did not settle)")
    resolved = rec.get("resolved")
    if resolved is not None and not isinstance(resolved, dict):
        raise InputError(f"{where}.resolved: must be a table of the resolved scenario's sections")
    curves = rec.get("curves")
    sig = rec.get("signals", [])
    if not isinstance(sig, list) or signals_mod.unknown_signals(sig) or not all(isinstance(s, str) for s in sig):
        raise InputError(f"{where}.signals = {sig!r}: must be a list of signal names; known: "
                         f"{', '.join(signals_mod.SIGNALS)}")
    if sig and (not isinstance(curves, dict) or not isinstance(curves.get("file"), str)
                or isinstance(curves.get("samples"), bool) or not isinstance(curves.get("samples"), int)
                or curves["samples"] < 1):
        raise InputError(f"{where}.curves = {curves!r}: must be a table with file (the reference curves' CSV, relative "
                         "to the baseline) and samples (their number of rows)")
    own_tubes_raw = rec.get("tubes", {})
    if not isinstance(own_tubes_raw, dict):
        raise InputError(f"{where}.tubes: must be a table of [scenarios.{name}.tubes.<signal>] tables")
    own_tubes = {s: _tube_tolerance(f"{where}.tubes.{s}", t) for s, t in own_tubes_raw.items()}
    return {"overrides": None if ov is None else list(ov), "source": src, "scenario_sha256": h, "fmu_sha256": fh,
            "resolved": resolved, "metrics": {m: float(v) for m, v in metrics.items()}, "tolerances": own,
            "signals": list(sig), "curves": curves if sig else None, "tubes": own_tubes}


def source_of(baseline: Baseline, name: str) -> Source:
    """The scenario ``name`` of ``baseline``: its built-in overrides, or its file (relative to the baseline)."""
    if name not in baseline.scenarios:
        raise InputError(f"scenario {name!r}: not in baseline {baseline.path}; it holds "
                         f"{', '.join(baseline.scenarios)} (add it with `microservo check --update`)")
    rec = baseline.scenarios[name]
    if rec["source"] is not None:
        path = Path(rec["source"])
        path = path if path.is_absolute() else baseline.folder / path
        if not path.is_file():
            raise InputError(f"baseline {baseline.path}: scenarios.{name}.source = {rec['source']!r}: no such file "
                             f"({path})")
        return Source(name, path=str(path))
    return Source(name, overrides=tuple(rec["overrides"]))


def read_curves(baseline: Baseline, name: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The reference curves of scenario ``name``: ``(t_s, {signal: values})``; InputError naming the file when it
    is missing, lacks a signal's column, has another number of rows than the baseline says, or holds a value
    that is not a number."""
    rec = baseline.scenarios[name]
    path = baseline.folder / rec["curves"]["file"]
    where = f"baseline {baseline.path}: scenarios.{name}.curves: {path}"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{where}: file not found (refresh the baseline with `microservo check --update`)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{where}: cannot read it ({exc})") from None
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise InputError(f"{where}: empty; a header row (t_s and the signals) is required")
    header, body = rows[0], rows[1:]
    missing = [c for c in ["t_s", *rec["signals"]] if c not in header]
    if missing:
        raise InputError(f"{where}: no column {', '.join(missing)} (it has {', '.join(header)})")
    if len(body) != rec["curves"]["samples"]:
        raise InputError(f"{where}: {len(body)} rows, but the baseline says samples = {rec['curves']['samples']}: the "
                         "file and the baseline were not written together")
    try:
        arr = np.array([[float(v) for v in r] for r in body], dtype=float).reshape(len(body), len(header))
    except ValueError:
        raise InputError(f"{where}: a value that is not a number, or a row of another length than the header") from None
    cols = {c: arr[:, i] for i, c in enumerate(header)}
    return cols["t_s"], {s: cols[s] for s in rec["signals"]}


# ------------------------------------------------------------------------------------------------ verify

def verify_scenarios(baseline: Baseline, names: Iterable[str], sources: dict | None = None) -> list[str]:
    """Refuse a built-in scenario the baseline was written for with other overrides or other resolved keys
    (keys added since are accepted, with a note); note each user scenario whose resolved content or FMU
    file changed since (it is compared all the same). ``sources``: the scenarios by name, where the command
    line named them. Returns the notes."""
    notes = []
    for name in names:
        if name not in baseline.scenarios:
            raise InputError(f"scenario {name!r}: not in baseline {baseline.path}; it holds "
                             f"{', '.join(baseline.scenarios)} (add it with `microservo check --update`)")
        rec = baseline.scenarios[name]
        src = (sources or {}).get(name) or source_of(baseline, name)
        if rec["overrides"] is not None and src.path is None:
            notes += _verify_builtin(baseline, name, rec)
        else:
            notes += changes_of(baseline, name, src.load())
    return notes


def _verify_builtin(baseline: Baseline, name: str, rec: dict) -> list[str]:
    if name not in BUILTIN_SCENARIOS:
        raise InputError(f"baseline {baseline.path}: scenario {name!r} is not a built-in scenario; "
                         f"known: {', '.join(BUILTIN_SCENARIOS)} (a scenario file of yours is recorded with source)")
    if list(BUILTIN_SCENARIOS[name]) != rec["overrides"]:
        raise InputError(f"baseline {baseline.path}: scenario {name!r} was written for overrides {rec['overrides']}, "
                         f"but the built-in {name!r} is {list(BUILTIN_SCENARIOS[name])}; "
                         f"refresh it with `microservo check --update`")
    sc = scenario_of(name)
    if scenario_hash(sc) == rec["scenario_sha256"]:
        return []
    if rec["resolved"] is None:
        raise InputError(f"baseline {baseline.path}: scenario {name!r} resolves differently from the one the "
                         f"baseline was written for (sha256 {scenario_hash(sc)[:12]}... vs "
                         f"{rec['scenario_sha256'][:12]}...): a scenario default changed; review the change, then "
                         f"`microservo check --update`")
    changed, added = scenario_diff(rec["resolved"], resolved_of(sc))
    if changed:
        raise InputError(f"baseline {baseline.path}: scenario {name!r} resolves differently from the one the "
                         f"baseline was written for: {'; '.join(changed)}; review the change, then "
                         f"`microservo check --update`")
    return [f"{name}: keys added since the baseline (compared by their metrics): {', '.join(added)}"] if added else []


def changes_of(baseline: Baseline, name: str, scenario) -> list[str]:
    """What changed in a user's scenario since the baseline: its resolved keys and its FMU file (notes)."""
    rec = baseline.scenarios[name]
    out = []
    if scenario_hash(scenario) != rec["scenario_sha256"]:
        if rec["resolved"] is not None:
            changed, added = scenario_diff(rec["resolved"], resolved_of(scenario))
            what = "; ".join(changed + [f"{k} (added)" for k in added]) or "its resolved form"
        else:
            what = "its resolved form (the baseline holds only its hash)"
        out.append(f"{name}: changed since the baseline: {what}")
    fh = fmu_hash(scenario)
    if fh != rec["fmu_sha256"]:
        out.append(f"{name}: changed since the baseline: the stage FMU "
                   f"{'(built-in)' if fh is None else fmu_file(scenario).name} has sha256 "
                   f"{(fh or '-')[:12]}..., the baseline's {(rec['fmu_sha256'] or '(built-in)')[:12]}...")
    return out


# ------------------------------------------------------------------------------------------------ compare

@dataclass(frozen=True)
class Row:
    """One comparison: a metric, or a tube (``metric`` is ``tube:<signal>``; ``detail`` says where it left)."""
    scenario: str
    metric: str
    baseline: float
    measured: float
    tolerance: float
    ok: bool
    relative: float = 0.0
    detail: str = ""
    unit: str = ""

    @property
    def is_tube(self) -> bool:
        return self.metric.startswith("tube:")

    @property
    def allowed(self) -> float:
        """The allowed difference: ``tolerance + relative |baseline|``."""
        return self.tolerance + self.relative * abs(self.baseline) if math.isfinite(self.baseline) else self.tolerance

    def tolerance_text(self) -> str:
        if self.is_tube:
            return self.detail.split(" | ")[0]
        return f"±{self.tolerance:g}" + (f" + {self.relative:g}×|baseline|" if self.relative else "")


def metric_tolerance(baseline: Baseline, name: str, metric: str, tolerance_s: float | None = None):
    """(absolute, relative) of ``metric`` for scenario ``name``: its own, else the baseline's; ``tolerance_s``
    replaces the settling time's absolute part."""
    own = baseline.scenarios[name]["tolerances"].get(metric)
    kind = metric_kind(metric)
    absolute, rel = (own[0], own[1]) if own else (baseline.tolerances[kind], baseline.relative.get(kind, 0.0))
    if metric == "settling_time_s" and tolerance_s is not None:
        absolute = tolerance_s
    return absolute, rel


def tube_tolerance(baseline: Baseline, name: str, signal: str) -> tuple[float, float, str]:
    """(value, time_s, why) of the tube of ``signal`` for scenario ``name``: its own, the baseline's, the default."""
    own = baseline.scenarios[name]["tubes"].get(signal)
    return own or baseline.tubes.get(signal) or default_tube_tolerance(signal)


def compare_metrics(baseline: Baseline, measured: dict[str, dict], tolerance_s: float | None = None) -> list[Row]:
    """One row per (scenario, metric) of the baseline; ``measured`` maps name -> metrics dict.

    ``tolerance_s`` replaces the settling-time tolerance. NaN (did not settle) agrees only with NaN.
    """
    rows = []
    for name, m in measured.items():
        for metric, base in baseline.scenarios[name]["metrics"].items():
            if metric not in m:
                raise InputError(f"baseline {baseline.path}: scenarios.{name}.metrics.{metric}: this scenario does "
                                 f"not measure it (it measures {', '.join(m)})")
            tol, rel = metric_tolerance(baseline, name, metric, tolerance_s)
            got = float(m[metric])
            if math.isnan(base) or math.isnan(got):
                ok = math.isnan(base) and math.isnan(got)
            else:
                ok = abs(got - base) <= tol + rel * abs(base) + 1e-12
            rows.append(Row(name, metric, base, got, tol, ok, rel, unit=metric.rsplit("_", 1)[-1]))
    return rows


def compare_tubes(baseline: Baseline, measurements: dict[str, Measurement]) -> list[Row]:
    """One row per (scenario, signal) the baseline tubes: the measured curve against the stored one."""
    rows = []
    for name, meas in measurements.items():
        rec = baseline.scenarios[name]
        if not rec["signals"]:
            continue
        t_ref, ref = read_curves(baseline, name)
        for signal in rec["signals"]:
            if signal not in meas.curves:
                raise InputError(f"baseline {baseline.path}: scenarios.{name} tubes {signal}, which this run did "
                                 "not record")
            value, time_s, _ = tube_tolerance(baseline, name, signal)
            res: TubeResult = tube_check(t_ref, ref[signal], meas.t_s, meas.curves[signal], value, time_s)
            where = f"value ±{value:g}, time ±{time_s:g} s"
            detail = f"{where} | {res.describe(signal)}"
            base = math.nan if res.ok else float(np.interp(res.first_t_s, t_ref, ref[signal]))
            rows.append(Row(name, f"tube:{signal}", base, math.nan if res.ok else res.first_value, value, res.ok,
                            detail=detail, unit=signal.rsplit("_", 1)[-1]))
    return rows


@dataclass(frozen=True)
class CheckResult:
    """What :func:`run_check` found: the rows, the notes (scenario changes, keys added), the measurements and
    the baseline they were compared with."""
    rows: list
    notes: list
    measurements: dict
    baseline: Baseline

    @property
    def failures(self) -> list[str]:
        return failures(self.rows)


def run_check(baseline_path: str | Path | None = None, names: Sequence[str] | None = None,
              tolerance_s: float | None = None, progress: bool = False,
              measurements: dict[str, Measurement] | None = None, sources: Sequence[Source] | None = None,
              workers: int | None = None, out_dir: str | Path | None = None,
              scheduler: str | None = None) -> CheckResult:
    """Run the baseline's scenarios (or ``names``, a subset of them, or ``sources``, the scenarios the command
    line named, each in the baseline) and compare them with it: metrics and tubes.

    ``measurements`` reuses runs already made (by name); ``out_dir`` keeps each run's files in
    ``out_dir/<name>``; ``workers`` > 1 runs the scenarios on a local pool, ``scheduler`` on a Dask cluster.
    """
    if tolerance_s is not None and not (tolerance_s > 0 and math.isfinite(tolerance_s)):
        raise InputError(f"--tolerance-s {tolerance_s!r}: must be a finite number of seconds > 0")
    baseline = load_baseline(default_baseline_path() if baseline_path is None else baseline_path)
    by_name = {s.name: s for s in sources or ()}
    names = list(by_name) if sources else (list(baseline.scenarios) if names is None else list(names))
    notes = verify_scenarios(baseline, names, by_name)
    measurements = dict(measurements or {})
    todo = [by_name.get(n) or source_of(baseline, n) for n in names if n not in measurements]
    sig = {n: baseline.scenarios[n]["signals"] or signals_mod.DEFAULT_SIGNALS for n in names}
    measurements.update(measure_all(todo, progress, out_dir=out_dir, signals=sig, workers=workers,
                                    scheduler=scheduler))
    chosen = {n: measurements[n] for n in names}
    rows = compare_metrics(baseline, {n: m.metrics for n, m in chosen.items()}, tolerance_s)
    rows += compare_tubes(baseline, {n: m for n, m in chosen.items() if m.curves})
    return CheckResult(rows, notes, chosen, baseline)


def check(baseline_path: str | Path | None = None, names: Sequence[str] | None = None,
          tolerance_s: float | None = None, progress: bool = False,
          measurements: dict[str, Measurement] | None = None, notes: list | None = None) -> list[Row]:
    """:func:`run_check`'s rows; ``notes``, when a list, receives its notes."""
    res = run_check(baseline_path, names, tolerance_s, progress, measurements)
    if notes is not None:
        notes.extend(res.notes)
    return res.rows


def failures(rows: Sequence[Row]) -> list[str]:
    """One sentence per regressed metric or tube, naming scenario and metric."""
    out = []
    for r in rows:
        if r.ok:
            continue
        if r.is_tube:
            out.append(f"{r.scenario}: {r.metric} regressed: {r.detail.split(' | ', 1)[1]}")
        else:
            out.append(f"{r.scenario}: {r.metric} regressed: measured {_fmt(r.measured)}, baseline {_fmt(r.baseline)} "
                       f"(tolerance {r.tolerance_text()})")
    return out


def _fmt(v: float) -> str:
    return "nan (did not settle)" if math.isnan(v) else f"{v:.6g}"


def format_rows(rows: Sequence[Row]) -> str:
    return format_table(["scenario", "metric", "baseline", "measured", "tolerance", "ok"],
                        [[r.scenario, r.metric, "" if r.is_tube and r.ok else r.baseline,
                          "" if r.is_tube and r.ok else r.measured, r.tolerance_text(), "ok" if r.ok else "FAIL"]
                         for r in rows])


# ------------------------------------------------------------------------------------------------- write

def curves_file(baseline_path: str | Path, name: str) -> Path:
    """Where the reference curves of scenario ``name`` go: ``<baseline stem>.curves/<name>.csv`` beside it."""
    p = Path(baseline_path)
    return p.parent / f"{p.stem}.curves" / f"{name}.csv"


def _relative_source(baseline_path: Path, path: str) -> str:
    target = Path(path).resolve()
    try:
        return Path(os.path.relpath(target, Path(baseline_path).resolve().parent)).as_posix()
    except ValueError:  # another drive
        return str(target)


def render_baseline(measurements: dict[str, Measurement], tolerances: dict | None = None,
                    reasons: dict | None = None, *, baseline_path: str | Path | None = None,
                    old: Baseline | None = None) -> str:
    """The baseline file's text (TOML): header, tolerances with reasons, tube tolerances, one table per scenario.

    ``old``: the baseline being refreshed (its relative tolerances, tubes and per-scenario tolerances are
    kept); ``baseline_path``: where the file goes (user scenarios' paths are written relative to it)."""
    tolerances = {k: v for k, (v, _) in DEFAULT_TOLERANCES.items()} | dict(tolerances or {})
    reasons = {k: w for k, (_, w) in DEFAULT_TOLERANCES.items()} | {k: w for k, w in (reasons or {}).items() if w}
    relative = dict(old.relative) if old else {}
    data = {"format": BASELINE_FORMAT, "tolerances": {}, "tubes": {}, "scenarios": {}}
    for m in METRICS:
        entry = {"value": float(tolerances[m])}
        if relative.get(m):
            entry["relative"] = float(relative[m])
        entry["why"] = reasons.get(m, "")
        data["tolerances"][m] = entry
    signals_used = sorted({s for meas in measurements.values() for s in meas.curves})
    for s in signals_used:
        value, time_s, why = (old.tubes.get(s) if old else None) or default_tube_tolerance(s)
        data["tubes"][s] = {"value": float(value), "time_s": float(time_s), "why": why}
    for name, meas in measurements.items():
        src = meas.source or builtin_source(name)
        rec: dict = {}
        if src.path is not None:
            rec["source"] = _relative_source(Path(baseline_path or "."), src.path)
        else:
            rec["overrides"] = list(src.overrides)
        rec["scenario_sha256"] = meas.scenario_sha256 or scenario_hash(meas.scenario)
        if meas.fmu_sha256:
            rec["fmu_sha256"] = meas.fmu_sha256
        rec["seed"] = int(meas.scenario.run.seed)
        rec["metrics"] = {k: float(v) for k, v in meas.metrics.items()}
        if meas.curves:
            rec["signals"] = list(meas.curves)
            rec["curves"] = {"file": curves_file(Path(baseline_path or "baseline.toml").name, name).as_posix(),
                             "samples": int(len(meas.t_s))}
        kept = old.scenarios.get(name) if old else None
        if kept and kept["tolerances"]:
            rec["tolerances"] = {m: {"value": a, "relative": r, "why": w} for m, (a, r, w) in kept["tolerances"].items()}
        if kept and kept["tubes"]:
            rec["tubes"] = {s: {"value": v, "time_s": ts, "why": w} for s, (v, ts, w) in kept["tubes"].items()}
        rec["resolved"] = resolved_of(meas.scenario)
        data["scenarios"][name] = rec
    if not data["tubes"]:
        del data["tubes"]
    header = ("# microservo check baseline: each scenario's metrics and reference curves, seeded (its run.seed).\n"
              "# Written by `microservo check --update`; compare with `microservo check`.\n"
              "# A built-in scenario is refused when its overrides, or a key of its resolved scenario, differ\n"
              "# (keys added to the schema since are accepted); a scenario file of yours that changed, or whose\n"
              "# FMU changed, is compared and reported as changed. nan = the run did not settle.\n"
              "# A metric passes within value + relative * |baseline|; a tube within value (the signal's unit)\n"
              "# and time_s. Units are in the metric and signal names.\n\n")
    return header + tomli_w.dumps(data)


def write_baseline(path: str | Path, measurements: dict[str, Measurement], tolerances: dict | None = None,
                   reasons: dict | None = None, old: Baseline | None = None) -> Path:
    """Write the reference curves, then the baseline, each atomically
    (``microservo.cosim.output.files.atomic_write_text``)."""
    from microservo.cosim.output.files import write_csv

    for name, meas in measurements.items():
        if meas.curves:
            names = list(meas.curves)
            write_csv(curves_file(path, name), ["t_s", *names],
                      [[float(t), *(float(meas.curves[s][k]) for s in names)] for k, t in enumerate(meas.t_s)])
    return atomic_write_text(path, render_baseline(measurements, tolerances, reasons, baseline_path=path, old=old))
