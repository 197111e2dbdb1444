"""Read an SSP 1.0 archive as the stage and check it against the [stage] table, every problem at once.

:func:`check_system` reads ``SystemStructure.ssd``: the components (FMI 2.0 or 3.0
co-simulation FMUs in the archive), their connectors, the system's connectors, the connections,
the units (the SSD's ``Units``, else the names :data:`microservo.fmus.mapping.KNOWN_UNITS`
knows), and the parameter sets bound to each component (``.ssv`` files in the archive or
inline). It maps the [stage] table's ``inputs`` / ``outputs`` / ``encoder_outputs`` onto the
system's connectors as :mod:`microservo.fmus.mapping` maps them onto an FMU's variables, and
returns the :class:`SystemPlan` that :class:`microservo.fmus.ssp.system.SystemStage` runs, or
every problem, one sentence each naming the element.

A value crosses a connection converted by the units of its two ends,

    value_end = (factor_s * value_start + offset_s - offset_e) / factor_e

(``suppressUnitConversion="true"``: unchanged). A component connector's unit is its FMU
variable's; one the SSD declares must be the same unit. A parameter's value is in its
``unit`` (else the FMU's).

Algebraic loops. An output of an FMU depends directly on an input when its ModelStructure
says so (FMI 2.0 and 3.0 ``dependencies``; an output without the attribute depends on every
input). A cycle of connections in which every output depends directly on the input before it
is an algebraic loop, and refused. A cycle broken by one output without direct dependence is
stepped as any other connection.

Not supported (each refused with its element named): nested systems, signal dictionaries,
parameter mappings, system-level parameter bindings, transformations on connections,
components that are not FMUs or cannot vary their communication step, and ``sourceBase="component"``.
"""
from __future__ import annotations

import hashlib
import math
import os
import posixpath
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

from microservo.errors import InputError, ScenarioError
from microservo.fmus.axes import AXES
from microservo.fmus.mapping import (
    _PARAM_TYPES,
    _QUANTITY_DIMS,
    _SI_SYMBOL,
    BASE_UNITS,
    KNOWN_UNITS,
    FmuInfo,
    ParamSetting,
    _Checker,
    _describe,
    _did_you_mean,
    _fmu_level,
    _need,
    _quantity,
    _read,
    _UnitUnknown,
    _Unreadable,
    _within,
    axis_entries,
    checked_command,
    unit_to_si,
)
from microservo.fmus.ssp.schema import NS
from microservo.native.build import cache_dir

SSD_NAME = "SystemStructure.ssd"
_REAL_TYPES = ("Real", "Float64")
_SSV_TYPE = {"Real": "Real", "Float64": "Real", "Float32": "Real", "Integer": "Integer", "Int32": "Integer",
             "Boolean": "Boolean"}


@dataclass(frozen=True)
class Port:
    """One end of a value's way: a component variable (``component`` set) or a connector of the system,
    with its conversion to SI (``SI = factor * value + offset``)."""

    component: str | None
    name: str
    value_reference: int
    factor: float
    offset: float


@dataclass(frozen=True)
class Link:
    """A connection between two component variables: ``end = gain * start + bias`` (their own units)."""

    start: Port
    end: Port
    gain: float
    bias: float


@dataclass(frozen=True)
class ComponentPlan:
    """One component: its name, the extracted .fmu, what it is, its parameters."""

    name: str
    fmu: Path
    info: FmuInfo
    params: tuple


@dataclass(frozen=True)
class SystemPlan:
    """A checked SSP as the stage: the components in the order values propagate, the internal links,
    per axis the component inputs of its command (each with the system connector's conversion) and
    the component outputs of its position and encoder."""

    path: Path
    name: str
    command: str
    components: tuple
    links: tuple
    inputs: dict
    outputs: dict
    encoder_outputs: dict
    notes: tuple = field(default=())

    @property
    def axes(self) -> tuple:
        return tuple(a for a in AXES if a in self.inputs and a in self.outputs)


def _tag(el: ET.Element) -> str:
    return el.tag.split("}", 1)[-1]


def _ns(el: ET.Element) -> str:
    return el.tag[1:].split("}", 1)[0] if el.tag.startswith("{") else ""


def _kids(el: ET.Element | None, prefix: str, tag: str) -> list[ET.Element]:
    return [] if el is None else el.findall(f"{prefix}:{tag}", NS)


def _extract_member(data: bytes, name: str) -> Path:
    """The component's .fmu bytes as a file in the cache (one per content, written atomically)."""
    digest = hashlib.sha256(data).hexdigest()[:20]
    folder = cache_dir() / "ssp" / digest
    path = folder / (Path(name).name if name.endswith(".fmu") else Path(name).name + ".fmu")
    if path.is_file() and path.stat().st_size == len(data):
        return path
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=folder)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)
    return path


class _Units:
    """The SSD's (and a parameter set's) unit definitions, with :data:`KNOWN_UNITS` behind them."""

    def __init__(self, roots: Iterable[ET.Element | None]):
        self.defs: dict[str, tuple[float, float, tuple]] = {}
        self.bad: dict[str, str] = {}
        for root in roots:
            block = None if root is None else next((e for e in root if _tag(e) == "Units"), None)
            for u in _kids(block, "ssc", "Unit"):
                name, b = u.get("name"), u.find("ssc:BaseUnit", NS)
                try:
                    dims = tuple(int(b.get(k, 0)) for k in BASE_UNITS)
                    factor, offset = float(b.get("factor", 1)), float(b.get("offset", 0))
                    if not (math.isfinite(factor) and factor != 0 and math.isfinite(offset)):
                        raise ValueError
                    self.defs[name] = (factor, offset, dims)
                except (AttributeError, TypeError, ValueError):
                    self.bad[name] = "its BaseUnit is missing or not numbers (a finite non-zero factor)"

    def resolve(self, unit: str) -> tuple[float, float, tuple]:
        """(factor, offset, dims); raises :class:`_UnitUnknown`."""
        if unit in self.defs:
            return self.defs[unit]
        if unit in self.bad:
            raise _UnitUnknown(f"the SSP defines unit {unit!r} but {self.bad[unit]}")
        if unit in KNOWN_UNITS:
            factor, dims = KNOWN_UNITS[unit]
            return factor, 0.0, dims
        raise _UnitUnknown(f"the SSP does not define unit {unit!r} in its Units and microservo does not know it")


@dataclass
class _Comp:
    name: str
    fmu: Path
    checker: _Checker
    connectors: dict = field(default_factory=dict)  # connector name -> variable
    params: list = field(default_factory=list)


class _SystemChecker:
    """Collects the problems of one SSP against the [stage] table."""

    def __init__(self, key: str, value: str):
        self.key, self.value = key, value
        self.where = f"{key}.ssp = {value!r}"
        self.problems: list[str] = []
        self.notes: list[str] = []

    def problem(self, text: str) -> None:
        self.problems.append(f"{self.where}: {text}")


def _ssv_root(c: _SystemChecker, zf: zipfile.ZipFile, names: set, binding: ET.Element, comp: str):
    """The ssv:ParameterSet element of a binding (inline or a file of the archive), or None with the problem."""
    what = f"component {comp!r}: its ParameterBinding"
    if binding.get("sourceBase", "SSD") != "SSD":
        c.problem(f"{what} has sourceBase={binding.get('sourceBase')!r}; allowed: 'SSD' (sources relative to the "
                  "archive's root)")
        return None
    if binding.find("ssd:ParameterMapping", NS) is not None:
        c.problem(f"{what} has a ParameterMapping; allowed: parameter sets that name the FMU's parameters "
                  "(no mapping)")
        return None
    source = binding.get("source")
    if source is None:
        inline = binding.find("ssd:ParameterValues", NS)
        root = None if inline is None else inline.find("ssv:ParameterSet", NS)
        if root is None:
            c.problem(f"{what} has neither a source nor inline ssv:ParameterSet values")
        return root
    member = posixpath.normpath(source[2:] if source.startswith("./") else source)
    if member not in names:
        c.problem(f"{what} source {source!r}: no such file in the archive; allowed: a .ssv file in the archive "
                  f"({', '.join(sorted(n for n in names if n.endswith('.ssv'))) or 'it has none'})")
        return None
    try:
        root = ET.fromstring(zf.read(member))
    except ET.ParseError as exc:
        c.problem(f"{what} source {source!r}: not XML ({exc})")
        return None
    if _tag(root) != "ParameterSet" or _ns(root) != NS["ssv"]:
        c.problem(f"{what} source {source!r}: its root is {_tag(root)!r}; allowed: an SSP 1.0 ssv:ParameterSet")
        return None
    return root


def _parameter(c: _SystemChecker, comp: _Comp, where: str, p: ET.Element, prefix: str, units: _Units):
    """One ssv:Parameter resolved against the component's FMU, or None with the problem recorded."""
    ck = comp.checker
    name = p.get("name") or ""
    var_name = name[len(prefix):] if prefix and name.startswith(prefix) else name
    settable = [v.name for v in ck.md.modelVariables if v.causality == "parameter"]
    key = f"{where} parameter {name!r}"
    var = ck.vars.get(var_name)
    if var is None or var.causality != "parameter":
        what = "has no variable of that name" if var is None else f"has it as {var.causality}, not a parameter"
        c.problem(f"{key}: {ck.info.model_name} (component {comp.name!r}) {what}"
                  f"{_did_you_mean(var_name, settable, [])}; allowed: its parameters "
                  f"{', '.join(settable[:12])}{' ...' if len(settable) > 12 else ''}")
        return None
    value_el = next((e for e in p if _ns(e) == NS["ssv"] and _tag(e) != "Annotations"), None)
    given = _tag(value_el) if value_el is not None else "nothing"
    need = _SSV_TYPE.get(var.type)
    types = _PARAM_TYPES[ck.info.fmi_major]
    if need is None or var.type not in types or var.variability not in ("fixed", "tunable"):
        c.problem(f"{key}: {var_name!r} is a {var.variability} {var.type}; allowed: fixed or tunable "
                  f"{', '.join(types)} parameters")
        return None
    if given != need:
        c.problem(f"{key}: is given as ssv:{given}, but {ck.info.model_name}'s {var_name!r} is {var.type}; allowed: "
                  f"<ssv:{need} value=...>")
        return None
    raw = value_el.get("value")
    vr = int(var.valueReference)
    try:
        if need == "Boolean":
            if raw not in ("true", "false", "1", "0"):
                raise ValueError
            value = raw in ("true", "1")
            return ParamSetting(var_name, vr, var.type, value, value, None)
        if need == "Integer":
            value = int(raw)
            return _within(ck, key, var, raw, ParamSetting(var_name, vr, var.type, value, value, None))
        number = float(raw)
    except (TypeError, ValueError):
        c.problem(f"{key}: value {raw!r} is not {'an integer' if need == 'Integer' else 'true or false' if need == 'Boolean' else 'a number'}")
        return None
    if not math.isfinite(number):
        c.problem(f"{key}: value {raw!r}: allowed a finite number")
        return None
    try:
        factor, offset, unit, dims = unit_to_si(ck.md, var)
    except InputError as exc:
        c.problem(f"{key}: {exc}")
        return None
    given_unit = value_el.get("unit")
    if given_unit:
        try:
            f2, o2, d2 = units.resolve(given_unit)
        except _UnitUnknown as exc:
            c.problem(f"{key}: unit {given_unit!r}: {exc}")
            return None
        if dims is not None and d2 != dims:
            c.problem(f"{key}: unit {given_unit!r} is {_describe(d2)}, but {var_name!r} is in {unit!r} "
                      f"({_describe(dims)}); allowed: a {_describe(dims)} unit")
            return None
        si = f2 * number + o2
        value_fmu = (si - offset) / factor
    else:  # in the FMU's own unit: set as written
        si, value_fmu = factor * number + offset, number
    return _within(ck, key, var, raw, ParamSetting(var_name, vr, var.type, value_fmu, si, unit))


def _connector_unit(c: _SystemChecker, el: ET.Element, units: _Units, who: str):
    """(type, unit, factor, offset, dims) of a connector's type element; None with the problem recorded."""
    t = next((e for e in el if _ns(e) == NS["ssc"]), None)
    kind = _tag(t) if t is not None else None
    unit = t.get("unit") if t is not None else None
    if unit is None:
        return kind, None, 1.0, 0.0, None
    try:
        factor, offset, dims = units.resolve(unit)
    except _UnitUnknown as exc:
        c.problem(f"{who} has unit {unit!r}: {exc}")
        return None
    return kind, unit, factor, offset, dims


def check_system(path: str | Path, command: str, inputs: Mapping, outputs: Mapping,
                 encoder_outputs: Mapping | None = None, driven_axes: Iterable[str] = (), key: str = "stage",
                 value: str | None = None) -> tuple[SystemPlan | None, list[str]]:
    """The plan of the SSP at ``path`` as a [stage] table with ``ssp`` maps it, and every problem of it.

    ``inputs``, ``outputs``, ``encoder_outputs`` map axes onto the system's connectors (kind
    ``input`` for the commands, ``output`` for the positions and encoders), as
    :func:`microservo.fmus.mapping.check_mapping` maps them onto an FMU's variables. ``value``:
    the ``ssp`` key as written, for the messages (default ``path``).

    Returns
    -------
    (SystemPlan or None, list of str)
    """
    c = _SystemChecker(key, str(path) if value is None else value)
    try:
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        return None, [f"{c.where}: no such file ({path})"]
    except (zipfile.BadZipFile, OSError) as exc:
        return None, [f"{c.where}: not a readable SSP (not a zip archive: {exc}); allowed: an SSP 1.0 archive "
                      f"with {SSD_NAME}"]
    with zf:
        names = set(zf.namelist())
        if SSD_NAME not in names:
            return None, [f"{c.where}: the archive has no {SSD_NAME}; allowed: an SSP 1.0 archive (its files: "
                          f"{', '.join(sorted(names)[:8]) or 'none'})"]
        try:
            root = ET.fromstring(zf.read(SSD_NAME))
        except ET.ParseError as exc:
            return None, [f"{c.where}: {SSD_NAME} is not XML ({exc})"]
        if _tag(root) != "SystemStructureDescription" or _ns(root) != NS["ssd"]:
            return None, [f"{c.where}: the root of {SSD_NAME} is {root.tag!r}; allowed: ssd:SystemStructureDescription "
                          f"in the SSP 1.0 namespace {NS['ssd']}"]
        plan = _check(c, zf, names, root, command, dict(inputs or {}), dict(outputs or {}),
                      dict(encoder_outputs or {}), list(driven_axes), Path(path))
    return (None, c.problems) if c.problems else (plan, [])


def _schema_notes(c: _SystemChecker, zf: zipfile.ZipFile) -> None:
    try:
        from microservo.fmus.ssp import schema

        found = schema.problems(zf.read(SSD_NAME), "ssd", limit=3)
    except Exception:  # xmlschema missing (the ssp extra), or a document it cannot parse: checked below all the same
        return
    if found:
        c.notes.append(f"{c.key}.ssp: {SSD_NAME} does not validate against the SSP 1.0 schema: " + "; ".join(found))


def _check(c: _SystemChecker, zf, names, root, command, inputs, outputs, encs, driven, path) -> SystemPlan | None:
    _schema_notes(c, zf)
    system = root.find("ssd:System", NS)
    if system is None:
        c.problem(f"{SSD_NAME} has no ssd:System")
        return None
    units = _Units([root])
    sys_name = system.get("name") or root.get("name") or path.stem
    if system.find("ssd:ParameterBindings", NS) is not None:
        c.problem(f"system {sys_name!r} has ParameterBindings of its own; allowed: parameter sets bound to each "
                  "component")
    if system.find("ssd:SignalDictionaries", NS) is not None:
        c.problem(f"system {sys_name!r} has SignalDictionaries; allowed: direct connections")
    comps: dict[str, _Comp] = {}
    for el in list(system.find("ssd:Elements", NS) if system.find("ssd:Elements", NS) is not None else []):
        name = el.get("name") or ""
        if _tag(el) != "Component":
            c.problem(f"element {name!r} is a {_tag(el)}; allowed: components (FMUs) only, no nested systems or "
                      "signal dictionaries")
            continue
        if not name:
            c.problem(f"a component (source {el.get('source')!r}) has no name; allowed: every component named, "
                      "its name unique in the system")
            continue
        comp = _component(c, zf, names, el, name, root)
        if comp is not None:
            comps[name] = comp
    if not comps and not c.problems:
        c.problem(f"system {sys_name!r} has no components; allowed: one or more FMU components")
    # the system's connectors
    sys_conns: dict[str, tuple] = {}
    sc = system.find("ssd:Connectors", NS)
    for el in _kids(sc, "ssd", "Connector"):
        name, kind = el.get("name") or "", el.get("kind")
        u = _connector_unit(c, el, units, f"system connector {name!r}")
        if u is not None:
            sys_conns[name] = (kind, *u)
    # connections
    incoming: dict[tuple, tuple] = {}
    sys_feeds: dict[str, list] = {}  # system input connector -> component ports it feeds
    sys_fed: dict[str, Port] = {}  # system output connector -> the component port feeding it
    links: list[Link] = []
    failed: set[str] = set()  # system connectors of connections already reported
    elements = sorted(comps) + sorted(set(e.get("name") or "" for e in system.iter() if _tag(e) == "Component")
                                      - set(comps) - {""})
    for i, el in enumerate(_kids(system.find("ssd:Connections", NS), "ssd", "Connection"), start=1):
        s_el, s_co, e_el, e_co = (el.get(a) for a in ("startElement", "startConnector", "endElement", "endConnector"))
        label = f"connection {i} ({s_el + '.' if s_el else ''}{s_co} -> {e_el + '.' if e_el else ''}{e_co})"
        if any(_tag(x) != "Annotations" and _tag(x) != "ConnectionGeometry" for x in el):
            c.problem(f"{label} has a {next(_tag(x) for x in el if _tag(x) not in ('Annotations', 'ConnectionGeometry'))}; "
                      "allowed: connections without transformations")
            continue
        suppress = el.get("suppressUnitConversion", "false") in ("true", "1")
        ends = []
        for elem, conn, role in ((s_el, s_co, "start"), (e_el, e_co, "end")):
            ends.append(_end(c, label, comps, sys_conns, elements, elem, conn, role))
        if None in ends:
            failed.update(conn for elem, conn in ((s_el, s_co), (e_el, e_co)) if not elem)
            continue
        (s_port, s_dims, s_unit), (e_port, e_dims, e_unit) = ends
        if s_dims is not None and e_dims is not None and s_dims != e_dims and not suppress:
            failed.update(p.name for p in (s_port, e_port) if p.component is None)
            c.problem(f"{label}: its start is in {s_unit!r} ({_describe(s_dims)}) and its end in {e_unit!r} "
                      f"({_describe(e_dims)}); allowed: two ends of one quantity")
            continue
        if e_port.component is not None:
            k = (e_port.component, e_port.name)
            if k in incoming:
                c.problem(f"{label}: input {e_port.component}.{e_port.name} is already fed by {incoming[k]}; allowed: "
                          "one connection into each input")
                continue
            incoming[k] = label
        if suppress:
            gain, bias = 1.0, 0.0
        else:
            gain, bias = s_port.factor / e_port.factor, (s_port.offset - e_port.offset) / e_port.factor
        if s_port.component is None and e_port.component is None:
            c.problem(f"{label}: connects two connectors of the system; allowed: connections with a component at "
                      "one end at least")
        elif s_port.component is None:
            # SI -> the component's unit: v = (SI - offset) / factor, of the component's unit (the system
            # connector's with suppressUnitConversion, which passes its value unchanged)
            unit_of = s_port if suppress else e_port
            sys_feeds.setdefault(s_port.name, []).append((e_port, unit_of.factor, unit_of.offset))
        elif e_port.component is None:
            # the component's unit -> SI; with suppressUnitConversion the value arrives unchanged in the system
            # connector's unit, which then converts it
            sys_fed[e_port.name] = replace(s_port, factor=e_port.factor, offset=e_port.offset) if suppress else s_port
        else:
            links.append(Link(s_port, e_port, gain, bias))
    order = _order(c, comps, links)
    # the axes
    command = checked_command(c.key, command, c.problems)
    tables = {"inputs": inputs, "outputs": outputs, "encoder_outputs": encs}
    resolved: dict[str, dict] = {t: {} for t in tables}
    for table, axis, variable in axis_entries(c.key, tables, c.problems):
        if variable in failed:
            continue
        r = _axis_port(c, table, axis, variable, command, sys_conns, sys_feeds, sys_fed)
        if r is not None:
            resolved[table][axis] = r
    _axis_coverage(c, tables, driven, sys_conns)
    if c.problems:
        return None
    plans = tuple(ComponentPlan(comps[n].name, comps[n].fmu, comps[n].checker.info, tuple(comps[n].params))
                  for n in order)
    return SystemPlan(path, sys_name, command, plans, tuple(links), resolved["inputs"], resolved["outputs"],
                      resolved["encoder_outputs"], tuple(c.notes))


def _component(c: _SystemChecker, zf, names, el, name, ssd_root) -> _Comp | None:
    kind = el.get("type", "application/x-fmu-sharedlibrary")
    who = f"component {name!r}"
    if kind != "application/x-fmu-sharedlibrary":
        c.problem(f"{who} has type {kind!r}; allowed: 'application/x-fmu-sharedlibrary' (an FMU)")
        return None
    if el.get("implementation", "any") == "ModelExchange":
        c.problem(f"{who} asks for implementation='ModelExchange'; allowed: 'CoSimulation' or 'any'")
        return None
    source = el.get("source") or ""
    member = posixpath.normpath(source[2:] if source.startswith("./") else source)
    if member not in names:
        fmus = sorted(n for n in names if n.endswith(".fmu"))
        c.problem(f"{who} source {source!r}: no such file in the archive; allowed: an FMU in the archive "
                  f"({', '.join(fmus) or 'it has none'})")
        return None
    fmu = _extract_member(zf.read(member), f"{name}.fmu")
    try:
        md, info, complaints = _read(fmu)
    except _Unreadable as exc:
        c.problem(f"{who} source {source!r}: not a readable FMU ({exc})")
        return None
    ck = _Checker(md, info, f"{c.key}.ssp[{name}]")
    if not _fmu_level(ck, source):
        c.problems.extend(ck.problems)
        return None
    if info.variable_step is False:
        ck.problems.append(f"{c.key}.ssp[{name}].fmu = {source!r}: {info.model_name} cannot vary its communication "
                           "step; allowed in an SSP: components that can (microservo steps every component at the "
                           "stage rate)")
        ck.notes.clear()
    c.problems.extend(ck.problems)
    c.notes.extend(ck.notes)
    ck.problems = []
    if complaints:
        c.notes.append(f"{c.key}.ssp: component {name!r}: fmpy's validation of {info.model_name}: {complaints[0]}")
    comp = _Comp(name, fmu, ck)
    for conn in _kids(el.find("ssd:Connectors", NS), "ssd", "Connector"):
        cname, ckind = conn.get("name") or "", conn.get("kind")
        var = ck.vars.get(cname)
        where = f"connector '{name}.{cname}'"
        if var is None:
            c.problem(f"{where}: {info.model_name} has no variable of that name"
                      f"{_did_you_mean(cname, list(ck.vars), [])}")
            continue
        if ckind != var.causality:
            c.problem(f"{where} is of kind {ckind!r} but {info.model_name}'s {cname!r} is {var.causality!r}; allowed: "
                      f"kind {var.causality!r}")
            continue
        comp.connectors[cname] = (conn, var)
    for binding in _kids(el.find("ssd:ParameterBindings", NS), "ssd", "ParameterBinding"):
        pset = _ssv_root(c, zf, names, binding, name)
        if pset is None:
            continue
        where = f"component {name!r}: parameter set {binding.get('source') or pset.get('name') or '(inline)'!r}"
        set_units = _Units([ssd_root, pset])
        for p in _kids(pset.find("ssv:Parameters", NS), "ssv", "Parameter"):
            setting = _parameter(c, comp, where, p, binding.get("prefix", ""), set_units)
            if setting is not None:
                comp.params.append(setting)
        c.problems.extend(f"{c.where}: {m}" for m in ck.problems)
        ck.problems = []
    return comp


def _end(c: _SystemChecker, label, comps, sys_conns, elements, elem, conn, role):
    """(Port, dims, unit) of one end of a connection, or None with the problem recorded."""
    if not elem:  # the system's own connector
        if conn not in sys_conns:
            c.problem(f"{label}: the system has no connector {conn!r}{_did_you_mean(conn or '', list(sys_conns), [])}; "
                      f"allowed: {', '.join(sys_conns) or 'none'}")
            return None
        kind, _, unit, factor, offset, dims = sys_conns[conn]
        want = "input" if role == "start" else "output"
        if kind not in (want, "inout"):
            c.problem(f"{label}: system connector {conn!r} is of kind {kind!r}; the {role} of a connection from the "
                      f"system must be one of its {want}s")
            return None
        return Port(None, conn, -1, factor, offset), dims, unit
    if elem not in comps:
        if elem in elements:  # a component with problems of its own: already reported
            return None
        c.problem(f"{label}: no component {elem!r} in the system{_did_you_mean(elem, list(comps), [])}; allowed: "
                  f"{', '.join(comps) or 'none'}")
        return None
    comp = comps[elem]
    ck = comp.checker
    var = ck.vars.get(conn)
    if var is None:
        c.problem(f"{label}: component {elem!r} ({ck.info.model_name}) has no variable {conn!r}"
                  f"{_did_you_mean(conn or '', ck.candidates('output' if role == 'start' else 'input'), [])}")
        return None
    want = "output" if role == "start" else "input"
    if var.causality != want:
        c.problem(f"{label}: {elem}.{conn} is {'an' if var.causality[0] in 'aeiou' else 'a'} {var.causality}; the "
                  f"{role} of a connection must be an {want}")
        return None
    if var.type not in _REAL_TYPES or var.dimensions:
        c.problem(f"{label}: {elem}.{conn} is {var.type}{' array' if var.dimensions else ''}; allowed: scalar "
                  f"{ck.real} variables")
        return None
    try:
        factor, offset, unit, dims = unit_to_si(ck.md, var)
    except InputError as exc:
        c.problem(f"{label}: {exc}")
        return None
    declared = comp.connectors.get(conn)
    if declared is not None:
        t = next((e for e in declared[0] if _ns(e) == NS["ssc"]), None)
        dunit = t.get("unit") if t is not None else None
        if dunit is not None and dunit != unit:
            has = f"{unit!r} ({_describe(dims)})" if unit else "no unit (SI)"
            c.problem(f"connector '{elem}.{conn}' has unit {dunit!r}, but {ck.info.model_name} gives {conn!r} in {has}; "
                      f"allowed: {repr(unit) + ' or ' if unit else ''}no unit on the connector")
            return None
    return Port(elem, conn, int(var.valueReference), factor, offset), dims, unit


def _order(c: _SystemChecker, comps: dict, links: list[Link]) -> list[str]:
    """The components in an order in which every direct dependence runs forward; algebraic loops reported."""
    feed = {}
    for name, comp in comps.items():
        md = comp.checker.md
        inputs = [v.name for v in md.modelVariables if v.causality == "input"]
        for o in md.outputs:
            deps = o.dependencies
            feed[(name, o.variable.name)] = inputs if deps is None else [d.name for d in deps if d.causality == "input"]
    # variable graph: start output -> end input (a link), input -> output (direct dependence)
    graph: dict[tuple, list[tuple]] = {}
    for ln in links:
        graph.setdefault((ln.start.component, ln.start.name, "out"), []).append((ln.end.component, ln.end.name, "in"))
    for (comp, out), ins in feed.items():
        for i in ins:
            graph.setdefault((comp, i, "in"), []).append((comp, out, "out"))
    state: dict[tuple, int] = {}
    loops: list[list[tuple]] = []

    def visit(node, stack):
        state[node] = 1
        stack.append(node)
        for nxt in graph.get(node, []):
            if state.get(nxt) == 1:
                loops.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = 2

    for node in list(graph):
        if node not in state:
            visit(node, [])
    for loop in loops[:3]:
        text = " -> ".join(f"{comp}.{var}" for comp, var, _ in loop)
        c.problem(f"algebraic loop {text}: every output on it depends directly on the input before it (the FMUs' "
                  "ModelStructure; an output without dependencies depends on every input); allowed: loops broken by "
                  "an output that does not depend directly on its component's inputs")
    # component order: a component after those whose outputs feed its inputs with direct dependence
    after: dict[str, set] = {n: set() for n in comps}
    for ln in links:
        if any(ln.end.name in feed.get((ln.end.component, o), []) for (cmp, o) in feed if cmp == ln.end.component):
            after[ln.end.component].add(ln.start.component)
    out: list[str] = []
    pending = list(comps)  # the SSD's order, where direct dependence leaves it free
    while pending:
        ready = [n for n in pending if not (after[n] - set(out) - {n})] or pending[:1]
        out.append(ready[0])
        pending.remove(ready[0])
    return out


def _axis_port(c: _SystemChecker, table, axis, name, command, sys_conns, sys_feeds, sys_fed):
    """The resolved ports of ``{key}.{table}.{axis}``: inputs -> [(component Port, factor, offset)], the command
    going in as ``(SI - offset) / factor``; outputs -> the component Port feeding the connector. None with the
    problem."""
    key = f"{c.key}.{table}.{axis}"
    want = "input" if table == "inputs" else "output"
    cands = [n for n, v in sys_conns.items() if v[0] in (want, "inout") and v[1] in (None, "Real")]
    allowed = f"allowed: the system's Real {want} connectors {', '.join(cands) or '(none)'}"
    if not isinstance(name, str) or name not in sys_conns:
        c.problems.append(f"{key} = {name!r}: the SSP's system has no connector of that name"
                          f"{_did_you_mean(str(name), cands, list(sys_conns))}; {allowed}")
        return None
    kind, typ, unit, factor, offset, dims = sys_conns[name]
    if kind not in (want, "inout"):
        c.problems.append(f"{key} = {name!r}: is a system connector of kind {kind!r}, not an {want}"
                          f"{_did_you_mean(name, cands, [])}; {allowed}")
        return None
    if typ not in (None, "Real"):
        c.problems.append(f"{key} = {name!r}: is of type {typ}; a stage {want} must be Real; {allowed}")
        return None
    quantity = _quantity(axis, command, table)
    if dims is None:
        c.notes.append(f"{key} = {name!r}: the SSP gives it no unit; taken as SI ({_SI_SYMBOL[_QUANTITY_DIMS[quantity]]})")
    elif dims != _QUANTITY_DIMS[quantity]:
        role = {"inputs": f"a {command} command", "outputs": "a position", "encoder_outputs": "an encoder position"}
        c.problems.append(f"{key} = {name!r}: system connector {name!r} has unit {unit!r} ({_describe(dims)}); "
                          f"{role[table]} of axis {axis} must be {_need(quantity)}")
        return None
    if table == "inputs":
        feeds = sys_feeds.get(name, [])
        if not feeds:
            c.problems.append(f"{key} = {name!r}: no connection takes system connector {name!r} to a component input")
            return None
        return feeds
    port = sys_fed.get(name)
    if port is None:
        c.problems.append(f"{key} = {name!r}: no connection feeds system connector {name!r} from a component output")
        return None
    return port


def _axis_coverage(c: _SystemChecker, tables: dict, driven: list, sys_conns: dict) -> None:
    ins, outs = tables["inputs"], tables["outputs"]
    for axis in driven:
        for table, what in (("inputs", "no system input connector is mapped to it"),
                            ("outputs", "no system output connector reports its position")):
            if axis not in tables[table]:
                c.problems.append(f"{c.key}.{table}.{axis}: the servo drives axis {axis!r} (driven axes: "
                                  f"{', '.join(driven)}) but {what}")
    for axis in AXES:
        if axis in driven:
            continue
        if (axis in ins) != (axis in outs):
            c.problems.append(f"{c.key}.{'outputs' if axis in ins else 'inputs'}.{axis}: axis {axis!r} is half mapped; "
                              "map both its input and its position output, or neither")


def resolve_system(path: str | Path, command: str, inputs: Mapping, outputs: Mapping,
                   encoder_outputs: Mapping | None = None, driven_axes: Iterable[str] = (), key: str = "stage",
                   value: str | None = None) -> SystemPlan:
    """The checked plan (arguments as in :func:`check_system`); raises :class:`ScenarioError` listing every problem."""
    plan, problems = check_system(path, command, inputs, outputs, encoder_outputs, driven_axes, key, value)
    if problems:
        raise ScenarioError(problems, f"{key}.ssp {str(path)!r}")
    return plan
