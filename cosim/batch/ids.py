"""A run's stable id: the first 16 hex digits of the SHA-256 of its resolved scenario's canonical JSON.

The id depends on what the run is, not on the sweep file that asked for it: every key of
the resolved scenario (:meth:`microservo.cosim.scenario.Scenario.to_dict`, defaults filled
in, the seed included), written as JSON with sorted keys and no spaces. Two spellings of
one run get one id: file paths in the scenario are made absolute (they are relative to the
file that names them), and ``stage.params`` and ``manipulator.params`` values are written as floats (``8000`` and
``8000.0`` set the same parameter). A library version that adds a scenario key therefore
gives new ids.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

from microservo.cosim.scenario import FILE_KEYS, Scenario

#: (section, key) of the scenario keys that hold a path relative to the scenario's file.
PATH_KEYS = FILE_KEYS
ID_HEX_DIGITS = 16


def canonical(scenario: Scenario) -> dict:
    """The resolved scenario as plain data in the form the id is taken of (module docstring)."""
    data = scenario.to_dict()
    for section, key in PATH_KEYS:
        if data[section][key]:
            data[section][key] = str((Path(scenario.base_dir) / data[section][key]).resolve())
    for section in ("stage", "manipulator"):
        data[section]["params"] = {k: float(v) if isinstance(v, int) and not isinstance(v, bool) else v
                                   for k, v in data[section]["params"].items()}
    return data


def canonical_json(scenario: Scenario) -> str:
    """:func:`canonical` as JSON: sorted keys, no spaces, ASCII."""
    return json.dumps(canonical(scenario), sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def run_id(scenario: Scenario) -> str:
    """The run's id: 16 hex digits of SHA-256 of :func:`canonical_json`."""
    return hashlib.sha256(canonical_json(scenario).encode("ascii")).hexdigest()[:ID_HEX_DIGITS]
