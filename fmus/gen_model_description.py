"""Write ``fmus/src/modelDescription.xml`` and ``fmus/src/defaults.h`` from one parameter table.

Developer tool (the outputs are committed and the build only reads them):

    .venv/bin/python -m microservo.fmus.gen_model_description

Value references and slot orders are parsed from ``fmus/src/config.h`` (the one place
they are defined); names, units, descriptions and default values live in the tables
below, the default PID gains come from :mod:`microservo.fmus.tuning`.  The reasoning behind the
numbers is in ``docs/stage_model.md``; a test checks that the committed files equal
what this script writes.
"""
from __future__ import annotations

import math
import re
from pathlib import Path
from xml.sax.saxutils import quoteattr

from microservo.fmus.axes import AXES
from microservo.fmus.tuning import pole_placement_gains, rigid_axis, screw_ratio

SRC = Path(__file__).resolve().parent / "src"
LINEAR = ("x", "y", "z")

# Design pole of the position loops (triple real pole), rad/s: 2 pi 25 Hz gives a
# reference-to-position -3 dB bandwidth of about 41 Hz (microservo.fmus.tuning.bandwidth_hz_of_triple_pole).
PID_POLE_RAD_S = 2.0 * math.pi * 25.0

# Unit name -> (base-unit exponents, factor).  FMI 2.0 BaseUnit semantics.
UNITS: dict[str, tuple[dict[str, int], float]] = {
    "1": ({}, 1.0),
    "m": ({"m": 1}, 1.0),
    "m/s": ({"m": 1, "s": -1}, 1.0),
    "m/s2": ({"m": 1, "s": -2}, 1.0),
    "rad": ({"rad": 1}, 1.0),
    "rad/s": ({"rad": 1, "s": -1}, 1.0),
    "rad/s2": ({"rad": 1, "s": -2}, 1.0),
    "s": ({"s": 1}, 1.0),
    "Hz": ({"s": -1}, 1.0),
    "K": ({"K": 1}, 1.0),
    "1/K": ({"K": -1}, 1.0),
    "A": ({"A": 1}, 1.0),
    "V": ({"kg": 1, "m": 2, "s": -3, "A": -1}, 1.0),
    "Ohm": ({"kg": 1, "m": 2, "s": -3, "A": -2}, 1.0),
    "H": ({"kg": 1, "m": 2, "s": -2, "A": -2}, 1.0),
    "N.m/A": ({"kg": 1, "m": 2, "s": -2, "A": -1}, 1.0),
    "kg": ({"kg": 1}, 1.0),
    "kg.m2": ({"kg": 1, "m": 2}, 1.0),
    "N": ({"kg": 1, "m": 1, "s": -2}, 1.0),
    "N.m": ({"kg": 1, "m": 2, "s": -2}, 1.0),
    "N.s/m": ({"kg": 1, "s": -1}, 1.0),
    "N.m.s/rad": ({"kg": 1, "m": 2, "s": -1, "rad": -1}, 1.0),
    "1/mm": ({"m": -1}, 1000.0),
    "1/rev": ({"rad": -1}, 1.0 / (2.0 * math.pi)),
    "A/m": ({"A": 1, "m": -1}, 1.0),
    "A/(m.s)": ({"A": 1, "m": -1, "s": -1}, 1.0),
    "A.s/m": ({"A": 1, "s": 1, "m": -1}, 1.0),
    "A.s2/m": ({"A": 1, "s": 2, "m": -1}, 1.0),
    "A/rad": ({"A": 1, "rad": -1}, 1.0),
    "A/(rad.s)": ({"A": 1, "rad": -1, "s": -1}, 1.0),
    "A.s/rad": ({"A": 1, "s": 1, "rad": -1}, 1.0),
    "A.s2/rad": ({"A": 1, "s": 2, "rad": -1}, 1.0),
}
DISPLAY_UNITS = {"m": [("um", 1e6), ("mm", 1e3)], "m/s": [("mm/s", 1e3)], "rad": [("mrad", 1e3)]}

# Motor (same Kollmorgen-class brushless motor on every axis) and amplifier.
MOTOR = {"R": 1.2, "L": 1.5e-3, "Kt": 0.05, "J_rotor": 2e-5, "b_motor": 1e-6,
         "i_max": 5.0, "v_supply": 48.0, "f_current_loop": 2000.0}
LINEAR_DATA = {  # per linear axis
    "x": {"pitch": 1e-3, "mass": 8.0, "L_thermal": 0.15},
    "y": {"pitch": 1e-3, "mass": 5.0, "L_thermal": 0.15},
    "z": {"pitch": 1e-3, "mass": 3.0, "L_thermal": 0.05},
}
SLIDE = {"F_coulomb": 5.0, "b_viscous": 50.0, "counts_per_mm": 8000.0, "v_max": 0.010, "a_max": 0.66}
THETA = {"gear_ratio": 100.0, "inertia": 5e-3, "T_coulomb": 0.05, "b_viscous": 0.05,
         "counts_per_rev": 8000.0, "v_max": 0.5, "a_max": 5.0}

# field -> (linear name, theta name, linear unit, theta unit, description)
AXIS_FIELDS = {
    "AP_R": ("R", "R", "Ohm", "Ohm", "motor winding resistance (DC equivalent)"),
    "AP_L": ("L", "L", "H", "H", "motor winding inductance (DC equivalent)"),
    "AP_KT": ("Kt", "Kt", "N.m/A", "N.m/A", "motor torque constant = back-EMF constant (V s/rad)"),
    "AP_J_ROTOR": ("J_rotor", "J_rotor", "kg.m2", "kg.m2", "motor rotor inertia"),
    "AP_B_MOTOR": ("b_motor", "b_motor", "N.m.s/rad", "N.m.s/rad", "motor viscous damping"),
    "AP_I_MAX": ("i_max", "i_max", "A", "A", "amplifier current limit (clips the PID output)"),
    "AP_V_SUPPLY": ("v_supply", "v_supply", "V", "V", "amplifier supply voltage (limits the current loop)"),
    "AP_F_CURRENT_LOOP": ("f_current_loop", "f_current_loop", "Hz", "Hz", "amplifier current-loop bandwidth"),
    "AP_TRANSMISSION": ("pitch", "gear_ratio", "m", "1", "lead-screw pitch (linear) / gear ratio motor:chuck (theta)"),
    "AP_LOAD": ("mass", "inertia", "kg", "kg.m2", "moving mass of the carriage (linear) / chuck inertia (theta)"),
    "AP_COULOMB": ("F_coulomb", "T_coulomb", "N", "N.m", "Coulomb friction of the slide (chuck bearing)"),
    "AP_VISCOUS": ("b_viscous", "b_viscous", "N.s/m", "N.m.s/rad", "viscous friction of the slide (chuck bearing)"),
    "AP_COUNTS": ("counts_per_mm", "counts_per_rev", "1/mm", "1/rev", "encoder resolution on the motor (per mm of travel / per motor revolution)"),
    "AP_V_MAX": ("v_max", "v_max", "m/s", "rad/s", "set-point velocity limit"),
    "AP_A_MAX": ("a_max", "a_max", "m/s2", "rad/s2", "set-point acceleration limit"),
    "AP_KP": ("kp", "kp", "A/m", "A/rad", "PID proportional gain on the following error"),
    "AP_KI": ("ki", "ki", "A/(m.s)", "A/(rad.s)", "PID integral gain (conditional integration anti-windup)"),
    "AP_KD": ("kd", "kd", "A.s/m", "A.s/rad", "PID derivative gain on the measured (encoder) velocity"),
    "AP_KVFF": ("kvff", "kvff", "A.s/m", "A.s/rad", "velocity feed-forward on the set-point velocity"),
    "AP_KAFF": ("kaff", "kaff", "A.s2/m", "A.s2/rad", "acceleration feed-forward on the set-point acceleration"),
    "AP_L_THERMAL": ("L_thermal", None, "m", None, "screw length from the fixed bearing to the nut at x = 0 (thermal growth)"),
}
GLOBAL_FIELDS = {
    "GP_PID_RATE_HZ": ("pid_rate_hz", "Hz", 2200.0, "PID (servo) rate of all axes; ticks at exact multiples of 1/rate"),
    "GP_ALPHA": ("alpha", "1/K", 11.5e-6, "thermal expansion coefficient of the lead screws (steel)"),
    "GP_DT_AMP": ("dT_amp", "K", 0.0, "steady-state temperature rise of the screws, dT(t) = dT_amp (1 - exp(-t/tau)); 0 = off"),
    "GP_TAU_THERMAL": ("tau_thermal", "s", 600.0, "thermal time constant of the screw temperature rise"),
    "GP_GRAVITY": ("gravity", "m/s2", 9.80665, "gravitational acceleration loading the Z axis (Z points up)"),
}
SUBSTEPS_DEFAULT = 4

# The physical range of every parameter (min/max in the model description; a scenario is checked
# against it before anything runs): three decades either way of the built-in stage's value -- the
# same kind of stage, which the linear stage model and the FMU's fixed-step integration still
# describe -- with 0 allowed where 0 is a real stage (no friction, no damping, no integral or
# derivative action, no feed-forward).
SPAN = 1e3
ZERO_ALLOWED = {"AP_B_MOTOR", "AP_COULOMB", "AP_VISCOUS", "AP_KI", "AP_KD", "AP_KVFF", "AP_KAFF"}
GLOBAL_RANGES = {
    "GP_PID_RATE_HZ": (100.0, 50000.0),   # a servo controller's rate
    "GP_ALPHA": (0.0, 1e-3),              # any solid's expansion coefficient
    "GP_DT_AMP": (0.0, 100.0),            # as thermal.dT_K
    "GP_TAU_THERMAL": (1e-3, 1e6),        # as thermal.tau_s
    "GP_GRAVITY": (0.0, 100.0),           # up to 10 g
}


def axis_range(field: str, value: float) -> tuple[float, float]:
    """(min, max) of an axis parameter whose built-in value is ``value`` (see :data:`SPAN`)."""
    return (0.0 if field in ZERO_ALLOWED else value / SPAN), value * SPAN
AXIS_TITLE = {"x": "X", "y": "Y", "z": "Z", "theta": "THETA"}


def _sig4(x: float) -> float:
    return float(f"{x:.4g}")


def parse_config(text: str) -> tuple[dict[str, int], list[str], list[str]]:
    """Numbers ``NAME = int`` and the implicit orders of the AP_ and GP_ enums in config.h."""
    values = {m.group(1): int(m.group(2)) for m in re.finditer(r"\b(VR_\w+|N_\w+|AXIS_\w+)\s*=\s*(\d+)", text)}
    ap = re.findall(r"^\s*(AP_\w+)\s*,", text, flags=re.M)
    gp = re.findall(r"^\s*(GP_\w+)\s*,", text, flags=re.M)
    guid = re.search(r'#define MODEL_GUID "(\{[^"]+\})"', text).group(1)
    values["__guid__"] = guid  # type: ignore[assignment]
    return values, ap, gp


def default_axis_values() -> dict[str, dict[str, float]]:
    """Default parameter values per axis (SI, names of the linear axes' fields)."""
    out: dict[str, dict[str, float]] = {}
    rigid = {}
    for a in LINEAR:
        d = dict(MOTOR, **SLIDE, **LINEAR_DATA[a])
        rigid[a] = rigid_axis(d["mass"], screw_ratio(d["pitch"]), d["J_rotor"], d["Kt"], d["b_viscous"], d["b_motor"])
        out[a] = d
    t = dict(MOTOR, **THETA)
    rigid["theta"] = rigid_axis(t["inertia"], 1.0 / t["gear_ratio"], t["J_rotor"], t["Kt"], t["b_viscous"], t["b_motor"])
    out["theta"] = t
    # X and Y share one tuning (X's heavier carriage); Z and theta their own.
    tuning_of = {"x": "x", "y": "x", "z": "z", "theta": "theta"}
    for a in AXES:
        gains = pole_placement_gains(rigid[tuning_of[a]], PID_POLE_RAD_S)
        out[a].update({k: _sig4(v) for k, v in gains.items()})
    return out


def _field_value(axis: str, field: str, values: dict[str, float]) -> float | None:
    lin, th = AXIS_FIELDS[field][0], AXIS_FIELDS[field][1]
    name = th if axis == "theta" else lin
    if name is None:
        return None
    return values[name]


def _fmt(x: float) -> str:
    return repr(float(x))


def build(config_text: str) -> tuple[str, str]:
    """Return (modelDescription.xml text, defaults.h text)."""
    vals, ap_order, gp_order = parse_config(config_text)
    assert ap_order == list(AXIS_FIELDS), (ap_order, list(AXIS_FIELDS))
    assert gp_order == list(GLOBAL_FIELDS), (gp_order, list(GLOBAL_FIELDS))
    n_axes = vals["N_AXES"]
    defaults = default_axis_values()

    variables: list[str] = []
    outputs: list[int] = []

    def add(xml: str, is_output: bool = False) -> None:
        variables.append(xml)
        if is_output:
            outputs.append(len(variables))

    def real(name, vr, causality, variability, unit, desc, start=None, initial=None, display=None, extra=""):
        attrs = f'name={quoteattr(name)} valueReference="{vr}" causality="{causality}" variability="{variability}"'
        if initial:
            attrs += f' initial="{initial}"'
        attrs += f" description={quoteattr(desc)}"
        r = f'unit="{unit}"'
        if display:
            r += f' displayUnit="{display}"'
        if start is not None:
            r += f' start="{_fmt(start)}"'
        return f"    <ScalarVariable {attrs}>\n      <Real {r}{extra}/>\n    </ScalarVariable>"

    def units_of(a, lin, rot):
        return rot if a == "theta" else lin

    for i, a in enumerate(AXES):
        add(real(f"{a}.v_cmd", vals["VR_V_CMD"] + i, "input", "continuous", units_of(a, "m/s", "rad/s"),
                 f"{AXIS_TITLE[a]} velocity command (mode 0): clamped to v_max, slewed at a_max, integrated into the set-point",
                 start=0.0, display=units_of(a, "mm/s", None)))
    for i, a in enumerate(AXES):
        add(real(f"{a}.x_target", vals["VR_X_TARGET"] + i, "input", "continuous", units_of(a, "m", "rad"),
                 f"{AXIS_TITLE[a]} position target (mode 1): trapezoidal move within v_max, a_max",
                 start=0.0, display=units_of(a, "um", "mrad")))
    for i, a in enumerate(AXES):
        add(f'    <ScalarVariable name="{a}.mode" valueReference="{vals["VR_MODE"] + i}" causality="input" '
            f'variability="discrete" description="{AXIS_TITLE[a]} command mode: 0 = velocity (jog), 1 = position (trapezoid)">\n'
            f'      <Integer start="0" min="0" max="1"/>\n    </ScalarVariable>')
    out_fields = [
        ("x_true", "VR_X_TRUE", "m", "rad", "true position (screw position plus thermal growth)"),
        ("x_enc", "VR_X_ENC", "m", "rad", "encoder position: count times count size (what the PID sees)"),
        ("v", "VR_VELOCITY", "m/s", "rad/s", "velocity"),
        ("following_error", "VR_FOLLOWING_ERROR", "m", "rad", "following error: set-point minus encoder position"),
        ("current", "VR_CURRENT", "A", "A", "motor current"),
    ]
    for fname, vrname, lu, ru, desc in out_fields:
        for i, a in enumerate(AXES):
            disp = {"m": "um", "m/s": "mm/s", "rad": "mrad"}.get(units_of(a, lu, ru))
            add(real(f"{a}.{fname}", vals[vrname] + i, "output", "continuous", units_of(a, lu, ru),
                     f"{AXIS_TITLE[a]} {desc}; value at the last PID tick at or before the communication point",
                     initial="calculated", display=disp), is_output=True)
    add(f'    <ScalarVariable name="ticks" valueReference="{vals["VR_TICKS"]}" causality="output" variability="discrete" '
        f'initial="calculated" description="PID ticks executed since initialization">\n      <Integer/>\n    </ScalarVariable>',
        is_output=True)
    for i, a in enumerate(AXES):
        add(f'    <ScalarVariable name="{a}.saturated" valueReference="{vals["VR_SATURATED"] + i}" causality="output" '
            f'variability="discrete" initial="calculated" description="{AXIS_TITLE[a]} amplifier saturated '
            f'(current command clipped at i_max at the last tick, or supply voltage reached during it)">\n'
            f'      <Boolean/>\n    </ScalarVariable>', is_output=True)
    for j, (field, (name, unit, start, desc)) in enumerate(GLOBAL_FIELDS.items()):
        lo, hi = GLOBAL_RANGES[field]
        add(real(name, vals["VR_GLOBAL_PARAMS"] + j, "parameter", "fixed", unit, desc, start=start,
                 extra=f' min="{_fmt(lo)}" max="{_fmt(hi)}"'))
    add(f'    <ScalarVariable name="substeps" valueReference="{vals["VR_SUBSTEPS"]}" causality="parameter" '
        f'variability="fixed" description="plant integration sub-steps per PID tick (1..64)">\n'
        f'      <Integer start="{SUBSTEPS_DEFAULT}" min="1" max="64"/>\n    </ScalarVariable>')
    axis_defaults_c = []
    for i, a in enumerate(AXES):
        row = []
        for f_idx, (field, (lin, th, lu, ru, desc)) in enumerate(AXIS_FIELDS.items()):
            value = _field_value(a, field, defaults[a])
            row.append(0.0 if value is None else value)
            if value is None:
                continue
            name = th if a == "theta" else lin
            vr = vals["VR_AXIS_PARAMS"] + f_idx * n_axes + i
            lo, hi = axis_range(field, value)
            add(real(f"{a}.{name}", vr, "parameter", "fixed", units_of(a, lu, ru), f"{AXIS_TITLE[a]} {desc}", start=value,
                     extra=f' min="{_fmt(lo)}" max="{_fmt(hi)}"'))
        axis_defaults_c.append(row)

    unit_xml = []
    for name, (exps, factor) in UNITS.items():
        attrs = "".join(f' {k}="{v}"' for k, v in exps.items())
        if factor != 1.0:
            attrs += f' factor="{_fmt(factor)}"'
        disp = "".join(f'\n      <DisplayUnit name="{d}" factor="{_fmt(fac)}"/>' for d, fac in DISPLAY_UNITS.get(name, []))
        unit_xml.append(f'    <Unit name="{name}">\n      <BaseUnit{attrs}/>{disp}\n    </Unit>')
    out_xml = "\n".join(f'      <Unknown index="{k}"/>' for k in outputs)
    xml = f"""<?xml version="1.0" encoding="UTF-8"?>
<!-- Generated by fmus/gen_model_description.py from fmus/src/config.h; do not edit by hand. -->
<fmiModelDescription
  fmiVersion="2.0"
  modelName="StageServo"
  guid="{vals['__guid__']}"
  description="Probe-station stage X, Y, Z lead-screw axes and THETA chuck: brushless motors, current-mode amplifiers, encoders, PMAC-style PID at pid_rate_hz with feed-forward, thermal screw growth"
  generationTool="microservo fmus/gen_model_description.py"
  variableNamingConvention="structured"
  numberOfEventIndicators="0">
  <CoSimulation
    modelIdentifier="StageServo"
    canHandleVariableCommunicationStepSize="true"
    canGetAndSetFMUstate="true"
    canSerializeFMUstate="true"
    canNotUseMemoryManagementFunctions="true">
    <SourceFiles>
      <File name="model.c"/>
      <File name="fmi2Functions.c"/>
    </SourceFiles>
  </CoSimulation>
  <UnitDefinitions>
{chr(10).join(unit_xml)}
  </UnitDefinitions>
  <LogCategories>
    <Category name="logStatusError" description="errors: invalid parameters, calls in the wrong state"/>
    <Category name="logStatusWarning" description="warnings"/>
    <Category name="logEvents" description="initialization and reset events"/>
  </LogCategories>
  <DefaultExperiment startTime="0.0" stopTime="1.0" stepSize="{_fmt(1.0 / 30.0)}"/>
  <ModelVariables>
{chr(10).join(variables)}
  </ModelVariables>
  <ModelStructure>
    <Outputs>
{out_xml}
    </Outputs>
    <InitialUnknowns>
{out_xml}
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""
    rows = ",\n".join("    { " + ", ".join(_fmt(v) for v in row) + " }" for row in axis_defaults_c)
    glob = ", ".join(_fmt(v[2]) for v in GLOBAL_FIELDS.values())
    glob_names = ", ".join(f'"{v[0]}"' for v in GLOBAL_FIELDS.values())
    name_rows = ",\n".join(
        "    { " + ", ".join("NULL" if (f[1] if a == "theta" else f[0]) is None else f'"{a}.{f[1] if a == "theta" else f[0]}"'
                            for f in AXIS_FIELDS.values()) + " }" for a in AXES)
    units_rows = ",\n".join(
        "    { " + ", ".join("NULL" if (f[3] if a == "theta" else f[2]) is None else f'"{f[3] if a == "theta" else f[2]}"'
                            for f in AXIS_FIELDS.values()) + " }" for a in AXES)
    header = f"""/* Generated by fmus/gen_model_description.py; do not edit by hand.
   Default parameter values (SI; counts per mm / per motor rev), the same numbers as the
   start values in modelDescription.xml.  Reasoning: docs/stage_model.md. */
#ifndef STAGESERVO_DEFAULTS_H
#define STAGESERVO_DEFAULTS_H

#include <stddef.h>
#include "config.h"

#define DEFAULT_SUBSTEPS {SUBSTEPS_DEFAULT}

static const double default_global_params[N_GLOBAL_PARAMS] = {{ {glob} }};

/* [axis][AxisParamField] */
static const double default_axis_params[N_AXES][N_AXIS_PARAMS] = {{
{rows}
}};

static const char *const global_param_names[N_GLOBAL_PARAMS] = {{ {glob_names} }};

/* Variable names and units of the per-axis parameters, [axis][AxisParamField]; NULL = absent. */
static const char *const axis_param_names[N_AXES][N_AXIS_PARAMS] = {{
{name_rows}
}};
static const char *const axis_param_units[N_AXES][N_AXIS_PARAMS] = {{
{units_rows}
}};

#endif /* STAGESERVO_DEFAULTS_H */
"""
    return xml, header


def main() -> None:
    xml, header = build((SRC / "config.h").read_text())
    (SRC / "modelDescription.xml").write_text(xml)
    (SRC / "defaults.h").write_text(header)
    print(f"wrote {SRC / 'modelDescription.xml'} and {SRC / 'defaults.h'}")


if __name__ == "__main__":
    main()
