"""Sweep key paths: a scenario's ``section.key``, ``stage.params.<name>`` / ``manipulator.params.<name>`` (the
name may contain dots), or one entry of a table-valued key, ``section.key.<entry>`` (``turret.parfocal_um.500X``).

A key path names what a sweep varies. It is checked against the scenario schema
(:mod:`microservo.cosim.scenario`) and set into a scenario's plain data (as read from
TOML) before the scenario is built, so every value goes through the scenario's own checks.
A ``stage.params.<name>`` value is merged into the base file's ``stage.params`` (``manipulator.params`` likewise);
an entry of another table is set into a copy of the base's table, its other entries kept.
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

from microservo.cosim.scenario import NOT_SECTIONS, Scenario

#: The sections whose ``params`` table takes one FMU parameter per key path.
PARAM_SECTIONS = ("stage", "manipulator")


@dataclass(frozen=True)
class KeyPath:
    """One key path: ``section.key``; for an FMU parameter ``param`` set (``key`` is ``"params"``), for an entry of
    another table-valued key the entry's name in ``param``."""

    text: str
    section: str
    key: str
    param: str | None = None


def schema() -> dict[str, dict[str, dataclasses.Field]]:
    """Scenario section name -> {key name -> its schema field}."""
    out = {}
    for sec in dataclasses.fields(Scenario):
        if sec.name in NOT_SECTIONS:
            continue
        out[sec.name] = {f.name: f for f in dataclasses.fields(sec.default_factory().__class__)}
    return out


def _known() -> list[str]:
    return [f"{s}.{k}" for s, fields in schema().items() for k in fields if not (s in PARAM_SECTIONS and k == "params")]


def parse_key(text) -> KeyPath | str:
    """The key path of ``text``, or the problem with it (a string naming what is allowed)."""
    if not isinstance(text, str) or not text:
        return "must be a key path such as \"controller.q\" or \"stage.params.x.F_coulomb\""
    for owner in PARAM_SECTIONS:
        prefix = f"{owner}.params."
        if text.startswith(prefix) or text == prefix[:-1]:
            name = text[len(prefix):]
            if not name or name.startswith(".") or name.endswith("."):
                return (f"must name one FMU parameter: {owner}.params.<name>, e.g. "
                        + ("stage.params.x.F_coulomb" if owner == "stage" else "manipulator.params.drift_um_x"))
            return KeyPath(text, owner, "params", name)
    section, _, key = text.partition(".")
    fields = schema()
    if section in fields and key in fields[section]:
        return KeyPath(text, section, key)
    table, _, entry = key.partition(".")
    if section in fields and table in fields[section] and _is_table(fields[section][table]) and entry:
        return KeyPath(text, section, table, entry)
    close = difflib.get_close_matches(text, _known(), n=3)
    hint = f"did you mean {', '.join(close)}?" if close else ("a scenario section.key (docs/scenarios.md), stage.params.<name> or an entry "
                                                        "of a table, e.g. turret.parfocal_um.500X")
    return f"unknown key path; {hint}"


def _is_table(f: dataclasses.Field) -> bool:
    """Whether the schema field holds a table (its default is one)."""
    return f.default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING and \
        isinstance(f.default_factory(), dict) and not f.metadata.get("any_type")


def flatten_params(params: dict, prefix: str = "") -> dict:
    """``{x = {R = 1}}`` (what TOML makes of ``x.R = 1``) -> ``{"x.R": 1}``."""
    flat = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten_params(value, prefix=f"{name}."))
        else:
            flat[name] = value
    return flat


def with_values(base: dict, values: dict[KeyPath, object]) -> dict:
    """A copy of the scenario data ``base`` with ``values`` set (stage parameters merged into ``stage.params``)."""
    data = copy.deepcopy(base)
    for key, value in values.items():
        section = data.setdefault(key.section, {})
        if not isinstance(section, dict):  # the base's own problem, reported when the base is checked
            continue
        if key.param is None:
            section[key.key] = copy.deepcopy(value)
        elif key.key != "params":  # one entry of a table
            table = section.get(key.key, {})
            section[key.key] = {**(table if isinstance(table, dict) else {}), key.param: copy.deepcopy(value)}
        else:
            params = section.get("params", {})
            params = flatten_params(params) if isinstance(params, dict) else {}
            params[key.param] = value
            section["params"] = params
    return data


@lru_cache(maxsize=1)
def _integer_stage_params() -> frozenset:
    """Names of the built-in StageServo's Integer parameters (from its model description)."""
    root = ET.fromstring((resources.files("microservo.fmus") / "src" / "modelDescription.xml").read_bytes())
    return frozenset(v.get("name") for v in root.iter("ScalarVariable")
                     if v.get("causality") == "parameter" and v.find("Integer") is not None)


def numeric_kind(key: KeyPath) -> str | None:
    """``"int"`` or ``"float"`` when a sampled (continuous) value can be given to the key, else None.

    Integer keys (``controller.latency_frames``, an FMU's Integer parameter) take sampled
    values rounded to the nearest integer. An entry of a table other than ``params`` takes a float
    (the scenario's own check, at both ends of the axis, says when its entries must be something else).
    """
    if key.param is not None and key.key != "params":
        return "float"
    if key.param is not None:
        return "int" if key.section == "stage" and key.param in _integer_stage_params() else "float"
    f = schema()[key.section][key.key]
    if f.metadata.get("any_type") or key.key in ("q", "l"):
        return "float"
    default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    if isinstance(default, bool):
        return None
    if isinstance(default, int):
        return "int"
    if isinstance(default, float):
        return "float"
    return None
