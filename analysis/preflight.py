"""The run's preflight, cached per design: in memory, and on disk so a repeated ``microservo run`` skips python-control.

:func:`microservo.analysis.preflight_check.run_preflight` (the closed loop's poles and margins, eq. 15/17
with the stage model) depends on the design, not on the run's seed, and costs a python-control
import (about 1 s) and its margins (about 0.5 s). :func:`run_preflight` answers from

* memory: one entry per design in this process (the seeds of one design in ``paper``, a sweep's
  repeats), then
* disk: one small JSON file per design in ``$MICROSERVO_CACHE_DIR/preflight`` (default
  ``~/.cache/microservo/preflight``), written atomically: the problems that refuse the run and the
  notes it prints (the capture verdict). A file that does not parse, or that holds anything but
  those two lists of sentences, is a miss: the preflight runs again and rewrites it.

The key is the SHA-256 of: the resolved scenario's canonical JSON with the seed set to 0
(:func:`microservo.cosim.batch.ids.canonical`), the content of every file the scenario names
(the stage FMU, the calibration, the images), and the content of microservo's own Python and C
sources, so that a changed design, a changed file or another version of the code is a new key.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from microservo.cosim.batch.ids import PATH_KEYS, canonical
from microservo.cosim.code_version import code_hash
from microservo.cosim.output.files import atomic_write_text
from microservo.cosim.scenario import Scenario

_memory: dict[str, list[str]] = {}


def cache_dir() -> Path:
    """``$MICROSERVO_CACHE_DIR/preflight`` or ``~/.cache/microservo/preflight``."""
    env = os.environ.get("MICROSERVO_CACHE_DIR")
    return (Path(env).expanduser() if env else Path.home() / ".cache" / "microservo") / "preflight"


def design_key(scenario: Scenario) -> str:
    """The cache key of ``scenario``'s preflight (module docstring), 64 hex digits."""
    data = canonical(scenario)
    data["run"]["seed"] = 0
    h = hashlib.sha256(code_hash().encode())
    h.update(json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode())
    for section, key in PATH_KEYS:
        name = data[section][key]
        if name and Path(name).is_file():
            h.update(hashlib.sha256(Path(name).read_bytes()).digest())
    return h.hexdigest()


def _read(path: Path) -> dict | None:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if (isinstance(value, dict) and set(value) == {"problems", "notes"}
            and all(isinstance(v, list) and all(isinstance(s, str) for s in v) for v in value.values())):
        return value
    return None


def _report(scenario: Scenario) -> dict:
    key = design_key(scenario)
    if key in _memory:
        return _memory[key]
    path = cache_dir() / f"{key}.json"
    report = _read(path)
    if report is None:
        # deliberate lazy import: python-control is loaded only when the cache does not have the answer
        from microservo.analysis.preflight_check import capture_notes
        from microservo.analysis.preflight_check import run_preflight as compute

        report = {"problems": compute(scenario), "notes": capture_notes(scenario)}
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path, json.dumps(report))
        except OSError:
            pass  # a read-only or full cache only costs the next run the computation
    _memory[key] = report
    return report


def run_preflight(scenario: Scenario) -> list[str]:
    """:func:`microservo.analysis.preflight_check.run_preflight` of ``scenario``, from the cache where it has it."""
    return list(_report(scenario)["problems"])


def preflight_notes(scenario: Scenario) -> list[str]:
    """What the preflight says without refusing the run (:func:`microservo.analysis.preflight_check.capture_notes`:
    a predicted loss of the features, or their wider search), from the same cache."""
    return list(_report(scenario)["notes"])
