"""Settling-time regression checks: the built-in scenarios run against a committed baseline.

The baseline (``analysis/data/baseline.toml``, shipped with the package) records, per
scenario, the overrides that make it from the defaults, the resolved scenario (every
key, ``microservo.cosim.scenario.dumps``) with its SHA-256, and the measured metrics; its
``[tolerances]`` table gives each metric's tolerance with the reason for it.
:func:`check` runs the scenarios the baseline names and refuses a baseline written for
other scenarios: other overrides, or a resolved key whose value differs or that no
longer exists (a default changed: the error names the keys). Keys the baseline does not
know (a schema section added since) are accepted with a note -- a new key that changes
behaviour shows in the metrics, and refusing every schema extension would make the
check useless while the schema grows. Then every metric: ``|measured - baseline| <=
tolerance``; a metric that no longer settles (NaN) where the baseline had a number is a
regression.

The built-in scenarios (:data:`BUILTIN_SCENARIOS`) are override lists on the defaults, so
they exist in the installed package (``examples/`` is not installed); ``microservo
report`` uses the same dict. The thermal hold of ``examples/thermal_hold.toml`` runs
90 s simulated; the check runs it shortened to 20 s (``thermal_hold_20s``): one time
constant, 63 % of the growth, already many pixels of encoder-only drift at 500X against
the servo's 1 px hold.
"""
from __future__ import annotations

import hashlib
import math
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import tomli_w

from microservo.cosim import scenario as scenario_mod
from microservo.cosim.output.files import atomic_write_text
from microservo.cosim.output.run import run_and_write
from microservo.cosim.output.terminal import format_table
from microservo.cosim.output.terminal import progress as progress_bar
from microservo.errors import InputError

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
}
STEP_METRICS = ("settling_time_s", "overshoot_pct", "steady_state_error_um")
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
}

BASELINE_FORMAT = 1


def default_baseline_path() -> Path:
    """The committed baseline shipped in the package (``analysis/data/baseline.toml``)."""
    return Path(str(resources.files("microservo.analysis") / "data" / "baseline.toml"))


def scenario_of(name: str):
    """The built-in scenario ``name`` (a validated ``microservo.cosim.scenario.Scenario``)."""
    if name not in BUILTIN_SCENARIOS:
        raise InputError(f"scenario {name!r}: unknown; built-in scenarios: {', '.join(BUILTIN_SCENARIOS)}")
    return scenario_mod.load(None, list(BUILTIN_SCENARIOS[name]))


def scenario_hash(scenario) -> str:
    """SHA-256 (hex) of the resolved scenario's TOML (every key, defaults filled in)."""
    return hashlib.sha256(scenario_mod.dumps(scenario).encode("utf-8")).hexdigest()


def resolved_of(scenario) -> dict:
    """The resolved scenario as plain TOML data (every key, defaults filled in)."""
    return tomllib.loads(scenario_mod.dumps(scenario))


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and prefix == "":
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


@dataclass(frozen=True)
class Measurement:
    """One scenario's run and the metrics the check compares (units in the metric names)."""
    name: str
    scenario: object
    metrics: dict
    summary: dict
    run: object = field(repr=False, default=None)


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


def measure(name: str) -> Measurement:
    """Run the built-in scenario ``name`` and collect its metrics (thermal ones when it has growth)."""
    sc = scenario_of(name)
    res = run_and_write(sc, None)
    return Measurement(name, sc, metrics_of(res.summary), res.summary, res.run)


def measure_all(names: Sequence[str], progress: bool = False) -> dict[str, Measurement]:
    """:func:`measure` of each name, with a progress bar."""
    out = {}
    bar = progress_bar(len(names), "check", "scenario", enabled=progress)
    for n in names:
        out[n] = measure(n)
        bar.update(1)
    bar.close()
    return out


@dataclass(frozen=True)
class Baseline:
    """A parsed baseline: tolerances (metric -> value) with reasons, and per-scenario records."""
    path: str
    tolerances: dict
    reasons: dict
    scenarios: dict     # name -> {"overrides": [...], "scenario_sha256": str, "metrics": {metric: float}}


def load_baseline(path: str | Path) -> Baseline:
    """Read and validate a baseline file; every problem raises :class:`InputError` naming it."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"baseline {p}: file not found (write one with `microservo check --update --baseline {p}`)") from None
    except OSError as exc:
        raise InputError(f"baseline {p}: cannot read it: {exc.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"baseline {p}: not valid TOML: {exc}") from None
    except (ValueError, RecursionError):
        raise InputError(f"baseline {p}: not a baseline (a number of thousands of digits, or nested thousands "
                         "deep)") from None
    if data.get("format") != BASELINE_FORMAT:
        raise InputError(f"baseline {p}: format = {data.get('format')!r}; this version reads format {BASELINE_FORMAT}")
    tol_raw, scen_raw = data.get("tolerances"), data.get("scenarios")
    if not isinstance(tol_raw, dict) or not tol_raw:
        raise InputError(f"baseline {p}: missing [tolerances] table (one [tolerances.<metric>] with value and why)")
    if not isinstance(scen_raw, dict) or not scen_raw:
        raise InputError(f"baseline {p}: missing [scenarios] table (one [scenarios.<name>] per scenario)")
    tolerances, reasons = {}, {}
    for metric, t in tol_raw.items():
        if metric not in METRICS:
            raise InputError(f"baseline {p}: tolerances.{metric}: unknown metric; known: {', '.join(METRICS)}")
        value = t.get("value") if isinstance(t, dict) else t
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (value >= 0 and math.isfinite(value)):
            raise InputError(f"baseline {p}: tolerances.{metric}.value = {value!r}: must be a finite number >= 0")
        tolerances[metric] = float(value)
        reasons[metric] = t.get("why", "") if isinstance(t, dict) else ""
    scenarios = {}
    for name, rec in scen_raw.items():
        where = f"baseline {p}: scenarios.{name}"
        if not isinstance(rec, dict):
            raise InputError(f"{where}: must be a table with overrides, scenario_sha256 and [metrics]")
        ov, h, metrics = rec.get("overrides"), rec.get("scenario_sha256"), rec.get("metrics")
        if not isinstance(ov, list) or not all(isinstance(o, str) for o in ov):
            raise InputError(f"{where}.overrides = {ov!r}: must be a list of \"section.key=value\" strings")
        if not isinstance(h, str) or len(h) != 64:
            raise InputError(f"{where}.scenario_sha256 = {h!r}: must be the 64-hex-digit hash of the resolved scenario")
        if not isinstance(metrics, dict) or not metrics:
            raise InputError(f"{where}.metrics: missing or empty; give at least one of {', '.join(METRICS)}")
        for m, v in metrics.items():
            if m not in METRICS:
                raise InputError(f"{where}.metrics.{m}: unknown metric; known: {', '.join(METRICS)}")
            if m not in tolerances:
                raise InputError(f"{where}.metrics.{m}: no tolerance for it in [tolerances.{m}]")
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise InputError(f"{where}.metrics.{m} = {v!r}: must be a number (nan: did not settle)")
        resolved = rec.get("resolved")
        if resolved is not None and not isinstance(resolved, dict):
            raise InputError(f"{where}.resolved: must be a table of the resolved scenario's sections")
        scenarios[name] = {"overrides": list(ov), "scenario_sha256": h, "resolved": resolved,
                           "metrics": {m: float(v) for m, v in metrics.items()}}
    return Baseline(str(p), tolerances, reasons, scenarios)


def verify_scenarios(baseline: Baseline, names: Iterable[str]) -> list[str]:
    """Refuse a baseline written for other scenarios: each name must be built in, with the
    baseline's overrides and the same resolved scenario (hash; else key by key, where keys
    added since are accepted). Returns notes on the accepted additions."""
    notes = []
    for name in names:
        if name not in baseline.scenarios:
            raise InputError(f"scenario {name!r}: not in baseline {baseline.path}; it holds "
                             f"{', '.join(baseline.scenarios)}")
        rec = baseline.scenarios[name]
        if name not in BUILTIN_SCENARIOS:
            raise InputError(f"baseline {baseline.path}: scenario {name!r} is not a built-in scenario; "
                             f"known: {', '.join(BUILTIN_SCENARIOS)}")
        if list(BUILTIN_SCENARIOS[name]) != rec["overrides"]:
            raise InputError(f"baseline {baseline.path}: scenario {name!r} was written for overrides {rec['overrides']}, "
                             f"but the built-in {name!r} is {list(BUILTIN_SCENARIOS[name])}; "
                             f"refresh it with `microservo check --update`")
        sc = scenario_of(name)
        h = scenario_hash(sc)
        if h == rec["scenario_sha256"]:
            continue
        if rec["resolved"] is None:
            raise InputError(f"baseline {baseline.path}: scenario {name!r} resolves differently from the one the "
                             f"baseline was written for (sha256 {h[:12]}... vs {rec['scenario_sha256'][:12]}...): a "
                             f"scenario default changed; review the change, then `microservo check --update`")
        changed, added = scenario_diff(rec["resolved"], resolved_of(sc))
        if changed:
            raise InputError(f"baseline {baseline.path}: scenario {name!r} resolves differently from the one the "
                             f"baseline was written for: {'; '.join(changed)}; review the change, then "
                             f"`microservo check --update`")
        if added:
            notes.append(f"{name}: keys added since the baseline (compared by their metrics): {', '.join(added)}")
    return notes


@dataclass(frozen=True)
class Row:
    scenario: str
    metric: str
    baseline: float
    measured: float
    tolerance: float
    ok: bool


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
            tol = tolerance_s if (metric == "settling_time_s" and tolerance_s is not None) else baseline.tolerances[metric]
            got = float(m[metric])
            if math.isnan(base) or math.isnan(got):
                ok = math.isnan(base) and math.isnan(got)
            else:
                ok = abs(got - base) <= tol + 1e-12
            rows.append(Row(name, metric, base, got, tol, ok))
    return rows


def check(baseline_path: str | Path | None = None, names: Sequence[str] | None = None,
          tolerance_s: float | None = None, progress: bool = False,
          measurements: dict[str, Measurement] | None = None, notes: list | None = None) -> list[Row]:
    """Run the baseline's scenarios (or ``names``, a subset of them) and compare with it.

    ``measurements`` reuses runs already made (by name) instead of running them again;
    ``notes``, when a list, receives :func:`verify_scenarios`' notes.
    """
    if tolerance_s is not None and not (tolerance_s > 0 and math.isfinite(tolerance_s)):
        raise InputError(f"--tolerance-s {tolerance_s!r}: must be a finite number of seconds > 0")
    baseline = load_baseline(default_baseline_path() if baseline_path is None else baseline_path)
    names = list(baseline.scenarios) if names is None else list(names)
    found = verify_scenarios(baseline, names)
    if notes is not None:
        notes.extend(found)
    measurements = dict(measurements or {})
    todo = [n for n in names if n not in measurements]
    measurements.update(measure_all(todo, progress))
    return compare_metrics(baseline, {n: measurements[n].metrics for n in names}, tolerance_s)


def failures(rows: Sequence[Row]) -> list[str]:
    """One sentence per regressed metric, naming scenario and metric."""
    out = []
    for r in rows:
        if not r.ok:
            out.append(f"{r.scenario}: {r.metric} regressed: measured {_fmt(r.measured)}, baseline {_fmt(r.baseline)} "
                       f"(tolerance ±{r.tolerance:g})")
    return out


def _fmt(v: float) -> str:
    return "nan (did not settle)" if math.isnan(v) else f"{v:.6g}"


def format_rows(rows: Sequence[Row]) -> str:
    return format_table(["scenario", "metric", "baseline", "measured", "tolerance", "ok"],
                        [[r.scenario, r.metric, r.baseline, r.measured, f"±{r.tolerance:g}", "ok" if r.ok else "FAIL"]
                         for r in rows])


def render_baseline(measurements: dict[str, Measurement], tolerances: dict | None = None,
                    reasons: dict | None = None) -> str:
    """The baseline file's text (TOML): header, tolerances with reasons, one table per scenario."""
    tolerances = {k: v for k, (v, _) in DEFAULT_TOLERANCES.items()} | dict(tolerances or {})
    reasons = {k: w for k, (_, w) in DEFAULT_TOLERANCES.items()} | {k: w for k, w in (reasons or {}).items() if w}
    data = {
        "format": BASELINE_FORMAT,
        "tolerances": {m: {"value": float(tolerances[m]), "why": reasons.get(m, "")} for m in METRICS},
        "scenarios": {},
    }
    for name, meas in measurements.items():
        data["scenarios"][name] = {
            "overrides": list(BUILTIN_SCENARIOS[name]),
            "scenario_sha256": scenario_hash(meas.scenario),
            "seed": int(meas.scenario.run.seed),
            "metrics": {k: float(v) for k, v in meas.metrics.items()},
            "resolved": resolved_of(meas.scenario),
        }
    header = ("# microservo check baseline: the built-in scenarios' metrics, seeded (each scenario's run.seed).\n"
              "# Written by `microservo check --update`; compare with `microservo check`.\n"
              "# A scenario is refused when its overrides, or a key of its resolved scenario, differ\n"
              "# (keys added to the schema since are accepted and compared by the metrics).\n"
              "# nan = the run did not settle. Units are in the metric names.\n\n")
    return header + tomli_w.dumps(data)


def write_baseline(path: str | Path, measurements: dict[str, Measurement], tolerances: dict | None = None,
                   reasons: dict | None = None) -> Path:
    """Write the baseline atomically (``microservo.cosim.output.files.atomic_write_text``)."""
    return atomic_write_text(path, render_baseline(measurements, tolerances, reasons))
