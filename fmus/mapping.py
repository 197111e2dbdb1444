"""Your own stage FMU mapped onto the stage axes: what the scenario's [stage] table asks of the FMU, checked.

A [stage] table names an FMI 2.0 or 3.0 Co-Simulation FMU and maps the axes onto its
variables (``inputs``, ``outputs``, optional ``encoder_outputs``) and its parameters by name
(``params``). :func:`check_mapping` reads the FMU (fmpy's ``read_model_description``) and
checks the table against it, collecting every problem at once, each one sentence that names
the scenario key, the value and what the FMU allows (its candidates, close matches first).
:func:`resolve_mapping` returns the checked :class:`StageMapping` that
:class:`microservo.fmus.mapped.MappedStage` runs.

Units. Values cross the edge converted by the FMU's own unit definitions,

    value_SI = factor * value_FMU + offset             (FMI BaseUnit factor, offset)

with the unit taken from the variable or its declared type. A unit the FMU does not define
(or defines without a BaseUnit) is recognised by name from :data:`KNOWN_UNITS` (m, mm, um,
nm, rad, mrad, deg, each also per second; s, ms, Hz, 1). A variable with no unit is taken as
SI. A position must be a length (x, y, z) or an angle (theta); a velocity command a length
(angle) per second. Parameters given as numbers are SI; a string ``"20 mm/s"`` is read in its
own unit. What a run should say once (a unit-less variable taken as SI, a unit known by name
only, a number converted from SI, fmpy's validation complaints) goes into ``notes``.
"""
from __future__ import annotations

import difflib
import math
import re
import zipfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import fmpy
from fmpy import read_model_description
from fmpy.model_description import ModelDescription, ModelVariable

from microservo.errors import InputError, ScenarioError
from microservo.fmus.axes import AXES

#: What the position of each axis is.
AXIS_QUANTITY = {"x": "length", "y": "length", "z": "length", "theta": "angle"}
#: Order of the exponents of a unit's base dimensions (the FMI BaseUnit attributes).
BASE_UNITS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")


def _dims(**exp: int) -> tuple[int, ...]:
    return tuple(int(exp.get(b, 0)) for b in BASE_UNITS)


DIMENSIONLESS, LENGTH, ANGLE, TIME = _dims(), _dims(m=1), _dims(rad=1), _dims(s=1)
LINEAR_VELOCITY, ANGULAR_VELOCITY, FREQUENCY = _dims(m=1, s=-1), _dims(rad=1, s=-1), _dims(s=-1)
_QUANTITY_DIMS = {"length": LENGTH, "angle": ANGLE, "linear velocity": LINEAR_VELOCITY,
                  "angular velocity": ANGULAR_VELOCITY}
_DIM_NAMES = {DIMENSIONLESS: "dimensionless", LENGTH: "length", ANGLE: "angle", TIME: "time",
              LINEAR_VELOCITY: "linear velocity", ANGULAR_VELOCITY: "angular velocity", FREQUENCY: "frequency"}
_SI_SYMBOL = {LENGTH: "m", ANGLE: "rad", TIME: "s", LINEAR_VELOCITY: "m/s", ANGULAR_VELOCITY: "rad/s",
              FREQUENCY: "Hz", DIMENSIONLESS: "1"}
_EXAMPLE_UNITS = {"length": "m, mm, um, nm", "angle": "rad, mrad, deg", "linear velocity": "m/s, mm/s, um/s",
                  "angular velocity": "rad/s, deg/s"}


def _known_units() -> dict[str, tuple[float, tuple[int, ...]]]:
    lengths = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "µm": 1e-6, "μm": 1e-6, "micron": 1e-6, "nm": 1e-9}
    angles = {"rad": 1.0, "mrad": 1e-3, "urad": 1e-6, "µrad": 1e-6, "μrad": 1e-6, "deg": math.pi / 180.0}
    table: dict[str, tuple[float, tuple[int, ...]]] = {}
    for name, f in lengths.items():
        table[name], table[name + "/s"] = (f, LENGTH), (f, LINEAR_VELOCITY)
    for name, f in angles.items():
        table[name], table[name + "/s"] = (f, ANGLE), (f, ANGULAR_VELOCITY)
    table.update({"s": (1.0, TIME), "ms": (1e-3, TIME), "Hz": (1.0, FREQUENCY), "1": (1.0, DIMENSIONLESS)})
    return table


#: Unit names recognised without a definition in the FMU: name -> (factor to SI, base dimensions).
KNOWN_UNITS = _known_units()
COMMANDS = ("velocity", "position")
_REAL = {2: "Real", 3: "Float64"}
_PARAM_TYPES = {2: ("Real", "Integer", "Boolean"), 3: ("Float64", "Int32", "Boolean")}
_MAX_LISTED = 12
_MAX_VALIDATION_NOTES = 3


# ----------------------------------------------------------------------------- reading an FMU


class _Unreadable(Exception):
    """The file is not a readable FMU (the reason is the message)."""


class _UnitUnknown(Exception):
    """A unit name neither the FMU nor :data:`KNOWN_UNITS` defines (the reason is the message)."""


@dataclass(frozen=True)
class FmuInfo:
    """What an FMU is, from its zip listing and model description (:func:`inspect_fmu`).

    Attributes
    ----------
    path : str
    fmi_version : str
        ``"2.0"``, ``"3.0"``, ...
    fmi_major : int
    model_name, model_identifier, guid : str
        ``model_identifier`` of the Co-Simulation interface (else Model Exchange); ``guid`` is the
        FMI 3 instantiationToken.
    co_simulation, model_exchange : bool
    binary_dirs : tuple of str
        The ``binaries/*`` folders that hold files.
    expected_binary : str
        The library fmpy loads here: ``binaries/linux64/<id>.so`` (FMI 2), ``binaries/x86_64-linux/<id>.so`` (FMI 3).
    has_binary, has_sources : bool
        ``expected_binary`` is in the zip; ``sources/*.c`` are.
    variable_step : bool or None
        ``canHandleVariableCommunicationStepSize`` (None without Co-Simulation).
    default_step_s : float or None
        ``DefaultExperiment stepSize``.
    """

    path: str
    fmi_version: str
    fmi_major: int
    model_name: str
    model_identifier: str
    guid: str
    co_simulation: bool
    model_exchange: bool
    binary_dirs: tuple
    expected_binary: str
    has_binary: bool
    has_sources: bool
    variable_step: bool | None
    default_step_s: float | None


def _read(path: str | Path) -> tuple[ModelDescription, FmuInfo, list[str]]:
    """(model description, info, fmpy's validation complaints); raises :class:`_Unreadable`."""
    path = str(path)
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except FileNotFoundError:
        raise _Unreadable("no such file") from None
    except (zipfile.BadZipFile, OSError) as exc:
        raise _Unreadable(f"not a zip archive: {exc}") from None
    if "modelDescription.xml" not in names:
        raise _Unreadable("the archive has no modelDescription.xml") from None
    try:
        md, complaints = read_lenient(path)
    except Exception as exc:  # lxml syntax errors, an unknown fmiVersion, broken references
        raise _Unreadable(f"its modelDescription.xml cannot be read: {exc}") from None
    return md, _info(path, md, names), complaints


def read_lenient(path: str | Path) -> tuple[ModelDescription, list[str]]:
    """fmpy's ``read_model_description``: validated first, else unvalidated with the complaints returned.

    Many exported FMUs have schema nits and run all the same; fmpy's validator itself can fail
    (a ``KeyError`` for a display unit of an undefined unit), which counts as a complaint.
    """
    from fmpy.model_description import ValidationError

    try:
        return read_model_description(str(path), validate=True), []
    except ValidationError as exc:
        complaints = [str(p) for p in exc.problems]
    except Exception as exc:
        complaints = [f"fmpy's validation failed ({type(exc).__name__}: {exc})"]
    return read_model_description(str(path), validate=False), complaints


def _major(md: ModelDescription) -> int:
    try:
        return int(str(md.fmiVersion).split(".")[0])
    except ValueError:
        return 0


def _info(path: str, md: ModelDescription, names: list[str]) -> FmuInfo:
    major = _major(md)
    cs, me = md.coSimulation, md.modelExchange
    ident = (cs or me).modelIdentifier if (cs or me) else ""
    expected = f"binaries/{fmpy.platform if major < 3 else fmpy.platform_tuple}/{ident}{fmpy.sharedLibraryExtension}"
    dirs = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2
                   and not n.endswith("/")})
    de = md.defaultExperiment
    try:
        step = float(de.stepSize) if de is not None and de.stepSize not in (None, "") else None
    except ValueError:
        step = math.nan
    return FmuInfo(path=path, fmi_version=str(md.fmiVersion), fmi_major=major, model_name=md.modelName or ident,
                   model_identifier=ident, guid=md.guid or "", co_simulation=cs is not None,
                   model_exchange=me is not None, binary_dirs=tuple(dirs), expected_binary=expected,
                   has_binary=expected in names,
                   has_sources=any(n.startswith("sources/") and n.endswith(".c") for n in names),
                   variable_step=bool(cs.canHandleVariableCommunicationStepSize) if cs else None,
                   default_step_s=step)


def inspect_fmu(path: str | Path) -> FmuInfo:
    """FMI version, interfaces, binaries against this platform and stepping of the FMU at ``path``.

    Raises
    ------
    InputError
        The file is missing, not a zip, or has no readable modelDescription.xml.
    """
    try:
        return _read(path)[1]
    except _Unreadable as exc:
        raise InputError(f"{path}: not a readable FMU ({exc})") from None


# ----------------------------------------------------------------------------- units


def variable_unit(var: ModelVariable) -> str | None:
    """The unit of a variable: its own ``unit``, else its declared type's (fmpy's ``unit`` is the first only)."""
    if var.unit:
        return var.unit
    declared = getattr(var, "declaredType", None)
    return getattr(declared, "unit", None) or None


def _describe(dims: tuple[int, ...] | None) -> str:
    if dims is None:
        return "no unit"
    if dims in _DIM_NAMES:
        return _DIM_NAMES[dims]
    return " ".join(f"{b}{e if e != 1 else ''}" for b, e in zip(BASE_UNITS, dims, strict=True) if e)


def _resolve_unit(md: ModelDescription, unit: str, who: str, notes: list[str] | None):
    """(factor, offset, dims) of a unit name: the FMU's UnitDefinitions first, then :data:`KNOWN_UNITS`."""
    u = {d.name: d for d in md.unitDefinitions}.get(unit)
    if u is not None and u.baseUnit is not None:
        b = u.baseUnit
        dims = tuple(int(getattr(b, name, 0) or 0) for name in BASE_UNITS)
        factor, offset = float(b.factor), float(b.offset)
        if not (math.isfinite(factor) and factor != 0.0 and math.isfinite(offset)):
            raise _UnitUnknown(f"its BaseUnit has factor {b.factor!r}, offset {b.offset!r} (allowed: a finite, "
                               "non-zero factor)")
        known = KNOWN_UNITS.get(unit)
        if notes is not None and known and (known[1] != dims or not math.isclose(known[0], factor, rel_tol=1e-9)):
            notes.append(f"{who}: the FMU defines unit {unit!r} as {factor:g} x SI {_describe(dims)}, not the usual "
                         f"{known[0]:g} x SI {_describe(known[1])}; taken as the FMU defines it")
        return factor, offset, dims
    if unit in KNOWN_UNITS:
        factor, dims = KNOWN_UNITS[unit]
        if notes is not None:
            where = "defines no BaseUnit for" if u is not None else "does not define"
            notes.append(f"{who}: the FMU {where} unit {unit!r}; recognised by its name as {factor:g} x SI "
                         f"{_describe(dims)}")
        return factor, 0.0, dims
    where = "defines no BaseUnit for it" if u is not None else "does not define it in its UnitDefinitions"
    known = ", ".join(n for n in KNOWN_UNITS if not n.endswith("/s"))
    raise _UnitUnknown(f"the FMU {where}, and microservo does not know it (known: {known}, and the lengths and angles "
                       "per second)")


def unit_to_si(md: ModelDescription, variable: ModelVariable | str, notes: list[str] | None = None
               ) -> tuple[float, float, str | None, tuple[int, ...] | None]:
    """``(factor, offset, unit, dims)`` of a variable: ``value_SI = factor * value + offset``.

    ``dims`` are the exponents of :data:`BASE_UNITS`; a variable with no unit gives
    ``(1.0, 0.0, None, None)`` (taken as SI). ``notes`` receives what a run should say once.

    Raises
    ------
    InputError
        The unit is neither defined by the FMU nor known by name (the message names the variable).
    """
    var = variable if not isinstance(variable, str) else next((v for v in md.modelVariables if v.name == variable), None)
    if var is None:
        raise InputError(f"{variable!r}: {md.modelName} has no variable of that name")
    unit = variable_unit(var)
    if unit is None:
        return 1.0, 0.0, None, None
    try:
        factor, offset, dims = _resolve_unit(md, unit, var.name, notes)
    except _UnitUnknown as exc:
        raise InputError(f"{var.name!r} has unit {unit!r}: {exc}") from None
    return factor, offset, unit, dims


# ----------------------------------------------------------------------------- the mapping


@dataclass(frozen=True)
class Channel:
    """One mapped Real variable and its conversion ``SI = factor * value_FMU + offset``."""

    axis: str
    name: str
    value_reference: int
    unit: str | None
    factor: float
    offset: float

    def to_fmu(self, si: float) -> float:
        """SI value (m, m/s, rad, rad/s) -> the FMU's unit."""
        return (si - self.offset) / self.factor

    def to_si(self, value: float) -> float:
        """The FMU's unit -> SI."""
        return self.factor * value + self.offset


@dataclass(frozen=True)
class ParamSetting:
    """A scenario parameter resolved against the FMU: what is written (``value_fmu``) and its SI value."""

    name: str
    value_reference: int
    type: str
    value_fmu: Any
    value_si: Any
    unit: str | None


@dataclass(frozen=True)
class StageMapping:
    """A checked [stage] table: everything :class:`microservo.fmus.mapped.MappedStage` needs.

    Attributes
    ----------
    info : FmuInfo
    model_description : fmpy ModelDescription
    command : {"velocity", "position"}
    inputs, outputs, encoder_outputs : dict of axis -> Channel
        In the order of :data:`microservo.fmus.axes.AXES`.
    params : dict of name -> ParamSetting
    fixed_step_s : float or None
        The FMU's DefaultExperiment stepSize when it cannot vary its communication step.
    notes : tuple of str
        What the run should say once.
    key : str
        The scenario table it came from (``"stage"``, ``"manipulator"``), for messages.
    """

    info: FmuInfo
    model_description: ModelDescription
    command: str
    inputs: dict
    outputs: dict
    encoder_outputs: dict
    params: dict
    fixed_step_s: float | None
    notes: tuple = field(default=())
    key: str = "stage"

    @property
    def axes(self) -> tuple:
        """The axes that have an input and a position output."""
        return tuple(a for a in AXES if a in self.inputs and a in self.outputs)


def si_symbol(dims: tuple[int, ...] | None, default: str | None = None) -> str | None:
    """The SI unit of base dimensions ``dims`` ("m", "m/s", "rad", "Hz", ...), else ``default``."""
    return _SI_SYMBOL.get(dims, default)


def _listing(names: list[str]) -> str:
    if not names:
        return "(none)"
    shown = ", ".join(names[:_MAX_LISTED])
    return shown + (f", ... ({len(names) - _MAX_LISTED} more)" if len(names) > _MAX_LISTED else "")


def _close(value: str, candidates: list[str]) -> list[str]:
    """Close matches of ``value`` (difflib), a case-insensitive equal one first."""
    same = [c for c in candidates if c.lower() == value.lower()]
    return list(dict.fromkeys(same + difflib.get_close_matches(value, candidates, n=3, cutoff=0.6)))


def _did_you_mean(value: str, candidates: list[str], everything: list[str]) -> str:
    close = _close(value, candidates) or _close(value, everything)
    return f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else ""


def _quantity(axis: str, command: str, table: str) -> str:
    q = AXIS_QUANTITY[axis]
    if table == "inputs" and command == "velocity":
        return "linear velocity" if q == "length" else "angular velocity"
    return q


def _need(quantity: str) -> str:
    return f"a {quantity} (units such as {_EXAMPLE_UNITS[quantity]})"


class _Checker:
    """Collects the problems and notes of one [stage] table against one FMU."""

    def __init__(self, md: ModelDescription, info: FmuInfo, key: str):
        self.md, self.info, self.key = md, info, key
        self.real = _REAL.get(info.fmi_major, "Real")
        self.vars = {v.name: v for v in md.modelVariables}
        self.problems: list[str] = []
        self.notes: list[str] = []

    def candidates(self, causality: str) -> list[str]:
        """Scalar Real (Float64) variables of this causality, in the FMU's order."""
        return [v.name for v in self.md.modelVariables
                if v.causality == causality and v.type == self.real and not v.dimensions]

    def allowed(self, causality: str) -> str:
        return f"allowed: {self.info.model_name}'s {self.real} {causality}s {_listing(self.candidates(causality))}"

    def channel(self, table: str, axis: str, name: Any, command: str) -> Channel | None:
        """The checked variable of ``{key}.{table}.{axis}``, or None with the problem recorded."""
        causality = "input" if table == "inputs" else "output"
        key = f"{self.key}.{table}.{axis}"
        cands = self.candidates(causality)
        if not isinstance(name, str) or not name:
            self.problems.append(f"{key} = {name!r}: must be the name of an FMU variable; {self.allowed(causality)}")
            return None
        var = self.vars.get(name)
        if var is None:
            self.problems.append(f"{key} = {name!r}: {self.info.model_name} has no variable of that name"
                                 f"{_did_you_mean(name, cands, list(self.vars))}; {self.allowed(causality)}")
            return None
        if var.causality != causality:
            self.problems.append(f"{key} = {name!r}: is {_article(var.causality)} {var.causality} of "
                                 f"{self.info.model_name}, not an {causality}{_did_you_mean(name, cands, [])}; "
                                 f"{self.allowed(causality)}")
            return None
        if var.type != self.real or var.dimensions:
            kind = f"{var.type}{' array' if var.dimensions else ''}"
            self.problems.append(f"{key} = {name!r}: is {_article(kind)} {kind} {causality}; a stage {causality} must "
                                 f"be a scalar {self.real}; {self.allowed(causality)}")
            return None
        quantity = _quantity(axis, command, table)
        try:
            factor, offset, unit, dims = unit_to_si(self.md, var, notes=self.notes)
        except InputError as exc:
            self.problems.append(f"{key} = {name!r}: {exc}")
            return None
        if unit is None:
            self.notes.append(f"{key} = {name!r}: the FMU gives it no unit; taken as SI "
                              f"({_SI_SYMBOL[_QUANTITY_DIMS[quantity]]})")
        elif dims != _QUANTITY_DIMS[quantity]:
            role = {"inputs": f"a {command} command", "outputs": "a position",
                    "encoder_outputs": "an encoder position"}[table]
            self.problems.append(f"{key} = {name!r}: has unit {unit!r} ({_describe(dims)}); {role} of axis {axis} "
                                 f"must be {_need(quantity)}")
            return None
        return Channel(axis, var.name, int(var.valueReference), unit, factor, offset)


def _article(word: str) -> str:
    return "an" if word[:1].lower() in "aeiou" else "a"


def _fmu_level(c: _Checker, value: str) -> bool:
    """Version, interface, binary and stepping problems of the FMU itself; False when the variables cannot be checked."""
    info, key = c.info, f"{c.key}.fmu = {value!r}"
    if info.fmi_major not in (2, 3):
        c.problems.append(f"{key}: {info.model_name} is an FMI {info.fmi_version} FMU; allowed: FMI 2.0 or 3.0 "
                          "co-simulation")
        return False
    if not info.co_simulation:
        what = "a model-exchange-only FMU (no <CoSimulation>)" if info.model_exchange else "neither co-simulation nor model exchange"
        c.problems.append(f"{key}: {info.model_name} is {what}; allowed: an FMU that supports co-simulation "
                          "(export it for co-simulation, e.g. 'FMI for Co-Simulation' in the exporting tool)")
        return True
    if not info.has_binary:
        have = ", ".join(f"binaries/{d}" for d in info.binary_dirs) or "no binaries at all"
        hint = (" It ships its C sources: unzip it and build it here with `microservo fmu build --sources DIR "
                "--out FILE.fmu`." if info.has_sources else "")
        c.problems.append(f"{key}: {info.model_name} has no binary for this platform: it needs "
                          f"{info.expected_binary} (FMI {info.fmi_version}), the FMU has {have}; allowed: an FMU "
                          f"exported for {fmpy.platform}.{hint}")
    if info.variable_step is False:
        step = info.default_step_s
        if step is None or not (math.isfinite(step) and step > 0):
            c.problems.append(f"{key}: {info.model_name} cannot vary its communication step "
                              "(canHandleVariableCommunicationStepSize=\"false\") and its DefaultExperiment gives no "
                              f"usable stepSize ({'none' if step is None else step}); allowed: a fixed-step FMU that "
                              "declares stepSize > 0 s")
        else:
            c.notes.append(f"{c.key}.fmu: {info.model_name} cannot vary its communication step; it is stepped at its "
                           f"DefaultExperiment stepSize {step:g} s, and each sample reads the last step at or before it")
    return True


_PARAM_TEXT = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(.*?)\s*$")


def _param(c: _Checker, name: str, raw: Any) -> ParamSetting | None:
    """One ``{key}.params.{name}`` resolved, or None with the problem recorded."""
    key = f"{c.key}.params.{name}"
    params = [v.name for v in c.md.modelVariables if v.causality == "parameter"]
    allowed = f"allowed: {c.info.model_name}'s parameters {_listing(params)}"
    var = c.vars.get(name)
    if var is None:
        c.problems.append(f"{key} = {raw!r}: {c.info.model_name} has no variable {name!r}"
                          f"{_did_you_mean(name, params, [])}; {allowed}")
        return None
    if var.causality != "parameter":
        c.problems.append(f"{key} = {raw!r}: {name!r} is {_article(var.causality)} {var.causality}, not a parameter "
                          f"that can be set{_did_you_mean(name, params, [])}; {allowed}")
        return None
    types = _PARAM_TYPES[c.info.fmi_major]
    if var.variability not in ("fixed", "tunable") or var.type not in types or var.dimensions:
        c.problems.append(f"{key} = {raw!r}: {name!r} is a {var.variability} {var.type}"
                          f"{' array' if var.dimensions else ''}; allowed: fixed or tunable scalar {', '.join(types)} "
                          "parameters")
        return None
    vr = int(var.valueReference)
    if var.type == "Boolean":
        if not isinstance(raw, bool):
            c.problems.append(f"{key} = {raw!r}: {name!r} is Boolean; allowed: true or false")
            return None
        return ParamSetting(name, vr, var.type, raw, raw, None)
    if var.type in ("Integer", "Int32"):
        if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw) or raw != int(raw):
            c.problems.append(f"{key} = {raw!r}: {name!r} is {var.type}; allowed: an integer")
            return None
        return _within(c, key, var, raw, ParamSetting(name, vr, var.type, int(raw), int(raw), None))
    try:
        factor, offset, unit, dims = unit_to_si(c.md, var, notes=c.notes)
    except InputError as exc:
        c.problems.append(f"{key} = {raw!r}: {exc}")
        return None
    if isinstance(raw, str):
        m = _PARAM_TEXT.match(raw)
        if not m:
            example = f"{var.start or 1} {unit or ''}".strip()
            c.problems.append(f"{key} = {raw!r}: not a number with a unit; allowed: a number (SI) or a string "
                              f"such as {example!r}")
            return None
        number, given = float(m.group(1)), m.group(2)
        if given:
            try:
                f2, o2, d2 = _resolve_unit(c.md, given, name, None)
            except _UnitUnknown as exc:
                c.problems.append(f"{key} = {raw!r}: unit {given!r}: {exc}")
                return None
            if unit is None and d2 != DIMENSIONLESS:
                c.problems.append(f"{key} = {raw!r}: {name!r} has no unit in the FMU; allowed: a plain number")
                return None
            if unit is not None and d2 != dims:
                c.problems.append(f"{key} = {raw!r}: {given!r} is {_describe(d2)}, but {name!r} is in {unit!r} "
                                  f"({_describe(dims)}); allowed: a value in {unit!r} or another {_describe(dims)} unit")
                return None
            si = f2 * number + o2
        else:
            si = number
    elif isinstance(raw, bool) or not isinstance(raw, (int, float)):
        c.problems.append(f"{key} = {raw!r}: {name!r} is {var.type} in {unit or 'SI (no unit)'}; allowed: a number "
                          "(SI) or a string such as '20 mm/s'")
        return None
    else:
        si = float(raw)
        if unit is not None and (factor != 1.0 or offset != 0.0):
            c.notes.append(f"{key} = {raw!r} is taken as SI: {si:g} {_SI_SYMBOL.get(dims, 'SI')} = "
                           f"{(si - offset) / factor:g} {unit} in the FMU (write '{(si - offset) / factor:g} {unit}' "
                           f"to give it in {unit})")
    if not math.isfinite(si):
        c.problems.append(f"{key} = {raw!r}: must be a finite number")
        return None
    return _within(c, key, var, raw, ParamSetting(name, vr, var.type, (si - offset) / factor, si, unit))


def _within(c: _Checker, key: str, var: ModelVariable, raw: Any, p: ParamSetting) -> ParamSetting | None:
    """``p`` when its FMU value lies within the variable's min/max, else None with the problem recorded."""
    lo = float(var.min) if var.min not in (None, "") else -math.inf
    hi = float(var.max) if var.max not in (None, "") else math.inf
    if lo <= p.value_fmu <= hi:
        return p
    unit = f" {variable_unit(var)}" if variable_unit(var) else ""
    c.problems.append(f"{key} = {raw!r}: is {p.value_fmu:g}{unit} in the FMU, outside the range of {var.name!r}; "
                      f"allowed: {lo:g} .. {hi:g}{unit}")
    return None


def checked_command(key: str, command: str, problems: list) -> str:
    """``<key>.command`` if it is one of :data:`COMMANDS`, else a problem and "position" (to check the rest with)."""
    if command in COMMANDS:
        return command
    problems.append(f"{key}.command = {command!r}: allowed: {', '.join(map(repr, COMMANDS))}")
    return "position"


def axis_entries(key: str, tables: dict, problems: list):
    """``(table, axis, variable)`` of every entry of the axis tables (``inputs`` ...: axis -> variable), in the
    axes' order; an entry whose key is not an axis is a problem, not an entry."""
    for table, given in tables.items():
        for axis in sorted(given, key=lambda a: AXES.index(a) if a in AXES else len(AXES)):
            if axis not in AXES:
                problems.append(f"{key}.{table}.{axis} = {given[axis]!r}: {axis!r} is not an axis; allowed: "
                                f"{', '.join(AXES)}")
                continue
            yield table, axis, given[axis]


def check_mapping(path: str | Path, command: str, inputs: Mapping, outputs: Mapping,
                  encoder_outputs: Mapping | None = None, params: Mapping | None = None,
                  driven_axes: Iterable[str] = (), key: str = "stage") -> tuple[StageMapping | None, list[str]]:
    """The mapping of the FMU at ``path`` as a [stage] table asks, and every problem of it.

    Parameters
    ----------
    path : path
        The .fmu (already joined to the scenario's folder).
    command : {"velocity", "position"}
        What the inputs take: velocities (m/s, rad/s) or position set-points (m, rad).
    inputs, outputs, encoder_outputs : mapping of axis -> variable name
        Inputs must be Real (Float64) inputs, outputs Real (Float64) outputs; an axis with an
        input needs a position output and vice versa; encoder outputs are optional.
    params : mapping of name -> value
        FMU parameters: a number in SI, a string "<number> <unit>", true/false, an integer.
    driven_axes : iterable of str
        The axes the servo drives (``controller.dofs``, and z with the focus servo): each
        needs an input and a position output.
    key : str
        The scenario table, for the messages (``"stage"`` -> ``stage.inputs.x``).

    Returns
    -------
    (StageMapping or None, list of str)
        The mapping (None when there are problems) and the problems, one sentence each.
    """
    value = str(path)
    try:
        md, info, complaints = _read(path)
    except _Unreadable as exc:
        return None, [f"{key}.fmu = {value!r}: not a readable FMU ({exc}); allowed: an FMI 2.0 or 3.0 "
                      "co-simulation .fmu (a zip with modelDescription.xml and a binary for this platform)"]
    c = _Checker(md, info, key)
    if complaints:
        more = len(complaints) - _MAX_VALIDATION_NOTES
        c.notes.append(f"{key}.fmu: fmpy's validation of {info.model_name}: "
                       + "; ".join(complaints[:_MAX_VALIDATION_NOTES]) + (f"; and {more} more" if more > 0 else ""))
    if not _fmu_level(c, value):
        return None, c.problems
    command = checked_command(key, command, c.problems)
    tables = {"inputs": dict(inputs or {}), "outputs": dict(outputs or {}),
              "encoder_outputs": dict(encoder_outputs or {})}
    resolved: dict[str, dict[str, Channel]] = {t: {} for t in tables}
    for table, axis, variable in axis_entries(key, tables, c.problems):
        ch = c.channel(table, axis, variable, command)
        if ch is not None:
            resolved[table][axis] = ch
    _axis_problems(c, tables, list(driven_axes))
    settings = {}
    for name, raw in dict(params or {}).items():
        p = _param(c, name, raw)
        if p is not None:
            settings[name] = p
    if c.problems:
        return None, c.problems
    fixed = info.default_step_s if info.variable_step is False else None
    return StageMapping(info, md, command, resolved["inputs"], resolved["outputs"], resolved["encoder_outputs"],
                        settings, fixed, tuple(c.notes), key), []


def _axis_problems(c: _Checker, tables: dict, driven: list[str]) -> None:
    """Driven axes without an input or output, half-mapped axes, one input for two axes."""
    ins, outs, encs = tables["inputs"], tables["outputs"], tables["encoder_outputs"]
    for axis in driven:
        for table, causality, what in (("inputs", "input", "no FMU input is mapped to it"),
                                       ("outputs", "output", "no FMU output reports its position")):
            if axis not in tables[table]:
                c.problems.append(f"{c.key}.{table}.{axis}: the servo drives axis {axis!r} (driven axes: "
                                  f"{', '.join(driven)}) but {what}; {c.allowed(causality)}")
    for axis in AXES:
        if axis in driven:
            continue
        if axis in ins and axis not in outs:
            c.problems.append(f"{c.key}.outputs.{axis}: axis {axis!r} has an input ({ins[axis]!r}) but no position "
                              f"output; map both or neither; {c.allowed('output')}")
        elif axis in outs and axis not in ins:
            c.problems.append(f"{c.key}.inputs.{axis}: axis {axis!r} has a position output ({outs[axis]!r}) but no "
                              f"input; map both or neither; {c.allowed('input')}")
    for axis in encs:
        if axis in AXES and axis not in outs and axis not in driven:
            c.problems.append(f"{c.key}.encoder_outputs.{axis} = {encs[axis]!r}: axis {axis!r} has no position "
                              "output; the camera sees the true position, so map stage.outputs."
                              f"{axis} too")
    seen: dict[str, str] = {}
    for axis, name in ins.items():
        if isinstance(name, str) and name in seen:
            c.problems.append(f"{c.key}.inputs.{axis} = {name!r}: is already the input of axis {seen[name]!r}; "
                              "allowed: one input per axis")
        elif isinstance(name, str):
            seen[name] = axis


def mapping_problems(path: Path, command: str, inputs: dict, outputs: dict, encoder_outputs: dict, params: dict,
                     driven_axes, key: str = "stage") -> list[str]:
    """Every problem of mapping the FMU at ``path`` as the scenario asks, one sentence each naming the key
    (:func:`check_mapping`)."""
    return check_mapping(path, command, inputs, outputs, encoder_outputs, params, driven_axes, key)[1]


def resolve_mapping(path: str | Path, command: str, inputs: Mapping, outputs: Mapping,
                    encoder_outputs: Mapping | None = None, params: Mapping | None = None,
                    driven_axes: Iterable[str] = (), key: str = "stage") -> StageMapping:
    """The checked mapping (arguments as in :func:`check_mapping`).

    Raises
    ------
    ScenarioError
        Listing every problem.
    """
    mapping, problems = check_mapping(path, command, inputs, outputs, encoder_outputs, params, driven_axes, key)
    if problems:
        raise ScenarioError(problems, f"{key}.fmu {str(path)!r}")
    return mapping
