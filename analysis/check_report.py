"""The regression check's results as CI services read them: JUnit XML, JSON and a Markdown summary.

JUnit: one ``<testsuite>`` per baseline, one ``<testcase>`` per scenario and metric (``classname`` the
scenario, ``name`` the metric, ``tube:<signal>`` for a tube), its ``time`` the scenario's run time shared
out over its cases. A regression is a ``<failure type="regression">`` whose message holds the measured
value, the baseline and the tolerance (a tube's: where the curve left it and by how much). A scenario
that changed since the baseline carries the change in its cases' ``<system-out>`` and as a property.
The layout is the one Jenkins, GitLab and GitHub's JUnit reporters read (``testsuites > testsuite >
testcase > failure | system-out``).
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import platform
import xml.etree.ElementTree as ET
from pathlib import Path

from microservo.analysis.check import CheckResult, Row, failures
from microservo.cosim.output.files import atomic_write_text

__all__ = ["junit_xml", "markdown_summary", "result_data", "write_junit", "write_json", "write_summary"]


def _num(v: float):
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v


def _changes(result: CheckResult) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for note in result.notes:
        name, _, text = note.partition(": ")
        out.setdefault(name, []).append(text)
    return out


def _message(r: Row) -> str:
    line = failures([r])[0]
    return line.split(": ", 1)[1]


def junit_xml(result: CheckResult, suite_name: str = "microservo check") -> str:
    """The JUnit XML text of ``result`` (module docstring)."""
    changes = _changes(result)
    by_scenario: dict[str, list[Row]] = {}
    for r in result.rows:
        by_scenario.setdefault(r.scenario, []).append(r)
    total_time = sum(m.seconds for m in result.measurements.values())
    root = ET.Element("testsuites", name=suite_name, tests=str(len(result.rows)),
                      failures=str(sum(not r.ok for r in result.rows)), errors="0", time=f"{total_time:.3f}")
    suite = ET.SubElement(root, "testsuite", name=f"{suite_name}: {Path(result.baseline.path).name}",
                          tests=str(len(result.rows)), failures=str(sum(not r.ok for r in result.rows)), errors="0",
                          skipped="0", time=f"{total_time:.3f}",
                          timestamp=_dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
                          hostname=platform.node() or "localhost")
    props = ET.SubElement(suite, "properties")
    ET.SubElement(props, "property", name="baseline", value=str(result.baseline.path))
    for name, texts in changes.items():
        for i, text in enumerate(texts):
            ET.SubElement(props, "property", name=f"note:{name}:{i}", value=text)
    for name, rows in by_scenario.items():
        meas = result.measurements.get(name)
        share = (meas.seconds / len(rows)) if meas is not None and rows else 0.0
        for r in rows:
            case = ET.SubElement(suite, "testcase", classname=name, name=r.metric, time=f"{share:.3f}")
            if not r.ok:
                fail = ET.SubElement(case, "failure", type="regression", message=_message(r))
                fail.text = _failure_text(r, meas)
            out = []
            if name in changes:
                out += [f"changed: {t}" for t in changes[name]]
            if meas is not None and meas.out_dir:
                out.append(f"run files: {meas.out_dir}")
            if out:
                ET.SubElement(case, "system-out").text = "\n".join(out)
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _failure_text(r: Row, meas) -> str:
    lines = [f"scenario: {r.scenario}", f"metric: {r.metric}"]
    if r.is_tube:
        lines.append(r.detail.replace(" | ", "\n"))
    else:
        lines += [f"measured: {r.measured!r}", f"baseline: {r.baseline!r}", f"tolerance: {r.tolerance_text()}",
                  f"difference: {r.measured - r.baseline!r}"]
    if meas is not None and meas.out_dir:
        lines.append(f"run files: {meas.out_dir}")
    return "\n".join(lines)


def result_data(result: CheckResult) -> dict:
    """The result as JSON-ready data: the baseline, the notes, and per scenario its rows, changes and files."""
    changes = _changes(result)
    scenarios = {}
    for r in result.rows:
        s = scenarios.setdefault(r.scenario, {"ok": True, "changes": changes.get(r.scenario, []), "checks": [],
                                              "run_dir": None, "seconds": None})
        s["ok"] &= r.ok
        entry = {"metric": r.metric, "ok": r.ok, "measured": _num(r.measured), "baseline": _num(r.baseline),
                 "tolerance": r.tolerance, "relative": r.relative}
        if r.is_tube:
            entry["detail"] = r.detail.split(" | ", 1)[1]
        scenarios[r.scenario]["checks"].append(entry)
    for name, m in result.measurements.items():
        if name in scenarios:
            scenarios[name]["run_dir"], scenarios[name]["seconds"] = m.out_dir, round(m.seconds, 3)
    bad = failures(result.rows)
    return {"baseline": str(result.baseline.path), "ok": not bad, "checks": len(result.rows), "failures": bad,
            "notes": list(result.notes), "scenarios": scenarios}


def markdown_summary(result: CheckResult) -> str:
    """A Markdown summary for a CI job's summary page: the verdict, the failures, the changes, then a table."""
    bad = failures(result.rows)
    head = (f"## microservo check: {'passed' if not bad else 'REGRESSION'}\n\n"
            f"{len(result.rows) - len(bad)} of {len(result.rows)} checks within tolerance "
            f"(baseline `{Path(result.baseline.path).name}`).\n")
    parts = [head]
    if bad:
        parts.append("\n### Regressions\n\n" + "".join(f"- {b}\n" for b in bad))
    if result.notes:
        parts.append("\n### Notes\n\n" + "".join(f"- {n}\n" for n in result.notes))
    lines = ["| scenario | check | baseline | measured | tolerance | |", "|---|---|---|---|---|---|"]
    for r in result.rows:
        base = "" if r.is_tube and r.ok else _cell(r.baseline)
        got = "" if r.is_tube and r.ok else _cell(r.measured)
        lines.append(f"| {r.scenario} | {r.metric} | {base} | {got} | {r.tolerance_text()} | "
                     f"{'ok' if r.ok else '**FAIL**'} |")
    parts.append("\n" + "\n".join(lines) + "\n")
    return "".join(parts)


def _cell(v: float) -> str:
    return "nan" if isinstance(v, float) and math.isnan(v) else f"{v:.6g}"


def write_junit(path: str | Path, result: CheckResult) -> Path:
    return atomic_write_text(path, junit_xml(result))


def write_json(path: str | Path, result: CheckResult) -> Path:
    return atomic_write_text(path, json.dumps(result_data(result), indent=2, allow_nan=False) + "\n")


def write_summary(path: str | Path, result: CheckResult) -> Path:
    return atomic_write_text(path, markdown_summary(result))
