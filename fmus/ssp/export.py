"""Write an SSP 1.0 archive: ``SystemStructure.ssd``, the FMUs in ``resources/`` and one parameter set
(``resources/<component>.ssv``) per component with parameters.

The system's connectors are the ports (:class:`Port`): each is wired to one variable of one
component by a connection in the SSD, carries that variable's type and unit, and every unit
used is defined in the SSD's ``Units`` (its BaseUnit: ``value_SI = factor * value + offset``).
Connections between components (:class:`Link`) are written too. A parameter's value is written
in its FMU's own unit, so the parameter set names no unit.

The archive is a zip written to a temporary file beside ``path`` and renamed onto it.
"""
from __future__ import annotations

import math
import os
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from fmpy import read_model_description

from microservo.errors import InputError
from microservo.fmus.mapping import BASE_UNITS, ParamSetting, unit_to_si, variable_unit
from microservo.fmus.ssp.schema import NS

SSD_NAME = "SystemStructure.ssd"
_TYPES = {"Real": "Real", "Float64": "Real", "Integer": "Integer", "Int32": "Integer", "Boolean": "Boolean"}


@dataclass(frozen=True)
class Component:
    """One FMU of the system: its element name, the .fmu and the parameters set on it (in its own units;
    a parameter set is written even when empty, None writes none)."""

    name: str
    fmu: Path
    params: tuple[ParamSetting, ...] | None = field(default=())


@dataclass(frozen=True)
class Port:
    """A connector of the system (``kind`` "input" or "output") wired to ``component``'s ``variable``."""

    name: str
    kind: str
    component: str
    variable: str


@dataclass(frozen=True)
class Link:
    """A connection from an output of one component to an input of another."""

    start_component: str
    start_variable: str
    end_component: str
    end_variable: str


def _q(prefix: str, tag: str) -> str:
    return f"{{{NS[prefix]}}}{tag}"


def _number(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else str(x)


def _connector(parent: ET.Element, name: str, kind: str, var, unit: str | None) -> None:
    c = ET.SubElement(parent, _q("ssd", "Connector"), name=name, kind=kind)
    t = ET.SubElement(c, _q("ssc", _TYPES.get(var.type, "Real")))
    if unit and _TYPES.get(var.type) == "Real":
        t.set("unit", unit)


def parameter_set(name: str, params: Sequence[ParamSetting]) -> bytes:
    """The SSV document of ``params`` (values in the FMU's units)."""
    root = ET.Element(_q("ssv", "ParameterSet"), version="1.0", name=name)
    ps = ET.SubElement(root, _q("ssv", "Parameters"))
    for p in params:
        e = ET.SubElement(ps, _q("ssv", "Parameter"), name=p.name)
        kind = _TYPES.get(p.type, "Real")
        value = (str(bool(p.value_fmu)).lower() if kind == "Boolean" else
                 str(int(p.value_fmu)) if kind == "Integer" else _number(p.value_fmu))
        ET.SubElement(e, _q("ssv", kind), value=value)
    return _bytes(root)


def _bytes(root: ET.Element) -> bytes:
    for prefix in ("ssd", "ssc", "ssv"):
        ET.register_namespace(prefix, NS[prefix])
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


def system_description(name: str, components: Sequence[Component], ports: Sequence[Port],
                       links: Sequence[Link] = (), stop_time: float | None = None) -> tuple[bytes, dict[str, bytes]]:
    """The SSD document and the parameter sets (archive name -> SSV document) of the system.

    Raises
    ------
    InputError
        A port or link names a component or variable that does not exist.
    """
    mds = {c.name: read_model_description(str(c.fmu), validate=False) for c in components}
    variables = {n: {v.name: v for v in md.modelVariables} for n, md in mds.items()}
    used: dict[str, dict[str, str]] = {c.name: {} for c in components}  # component -> variable -> kind
    for p in ports:
        if p.component not in variables or p.variable not in variables[p.component]:
            raise InputError(f"SSP port {p.name!r}: no variable {p.variable!r} in component {p.component!r}")
        used[p.component][p.variable] = p.kind
    for ln in links:
        for comp, var, kind in ((ln.start_component, ln.start_variable, "output"),
                                (ln.end_component, ln.end_variable, "input")):
            if comp not in variables or var not in variables[comp]:
                raise InputError(f"SSP connection {comp}.{var}: no such component variable")
            used[comp][var] = kind
    units: dict[str, tuple[float, float, tuple]] = {}

    def unit_of(comp: str, var) -> str | None:
        unit = variable_unit(var)
        if unit is None or _TYPES.get(var.type) != "Real":
            return None
        factor, offset, _, dims = unit_to_si(mds[comp], var)
        units.setdefault(unit, (factor, offset, dims))
        return unit

    root = ET.Element(_q("ssd", "SystemStructureDescription"), version="1.0", name=name,
                      generationTool="microservo")
    system = ET.SubElement(root, _q("ssd", "System"), name=name)
    sys_conns = ET.SubElement(system, _q("ssd", "Connectors"))
    for p in ports:
        var = variables[p.component][p.variable]
        _connector(sys_conns, p.name, p.kind, var, unit_of(p.component, var))
    elements = ET.SubElement(system, _q("ssd", "Elements"))
    sets: dict[str, bytes] = {}
    for c in components:
        e = ET.SubElement(elements, _q("ssd", "Component"), name=c.name, type="application/x-fmu-sharedlibrary",
                          source=f"resources/{c.name}.fmu")
        if used[c.name]:
            conns = ET.SubElement(e, _q("ssd", "Connectors"))
            for vname, kind in used[c.name].items():
                var = variables[c.name][vname]
                _connector(conns, vname, kind, var, unit_of(c.name, var))
        if c.params is not None:
            ssv = f"resources/{c.name}.ssv"
            sets[ssv] = parameter_set(f"{c.name} parameters", c.params)
            binds = ET.SubElement(e, _q("ssd", "ParameterBindings"))
            ET.SubElement(binds, _q("ssd", "ParameterBinding"), source=ssv)
    connections = ET.SubElement(system, _q("ssd", "Connections"))
    for p in ports:
        if p.kind == "input":
            ET.SubElement(connections, _q("ssd", "Connection"), startConnector=p.name, endElement=p.component,
                          endConnector=p.variable)
        else:
            ET.SubElement(connections, _q("ssd", "Connection"), startElement=p.component, startConnector=p.variable,
                          endConnector=p.name)
    for ln in links:
        ET.SubElement(connections, _q("ssd", "Connection"), startElement=ln.start_component,
                      startConnector=ln.start_variable, endElement=ln.end_component, endConnector=ln.end_variable)
    if not len(connections):
        system.remove(connections)
    if units:
        us = ET.SubElement(root, _q("ssd", "Units"))
        for unit, (factor, offset, dims) in units.items():
            u = ET.SubElement(us, _q("ssc", "Unit"), name=unit)
            b = ET.SubElement(u, _q("ssc", "BaseUnit"))
            for base, exp in zip(BASE_UNITS, dims or (), strict=False):
                if exp:
                    b.set(base, str(exp))
            if factor != 1.0:
                b.set("factor", _number(factor))
            if offset != 0.0:
                b.set("offset", _number(offset))
    if stop_time is not None:
        ET.SubElement(root, _q("ssd", "DefaultExperiment"), startTime="0.0", stopTime=_number(stop_time))
    return _bytes(root), sets


def write_ssp(path: str | os.PathLike, name: str, components: Sequence[Component], ports: Sequence[Port],
              links: Sequence[Link] = (), stop_time: float | None = None) -> Path:
    """Write the archive to ``path`` (atomically); return it."""
    path = Path(path)
    ssd, sets = system_description(name, components, ports, links, stop_time)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(tmp, 0o666 & ~mask)  # mkstemp makes 0600; the archive gets a file's usual permissions
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr(SSD_NAME, ssd)
            for c in components:
                zf.write(c.fmu, f"resources/{c.name}.fmu")
            for arcname, data in sets.items():
                zf.writestr(arcname, data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
