"""The phases of a task (``[[task]]`` in a scenario): their kinds, keys, defaults and checks.

Each phase is a table with ``kind`` and the keys of that kind; every phase may name itself
(``name``) and bound its time (``timeout_s``: the phase fails when its end condition is not met
by then, and the task stops there, keeping its record).

======================  ==========================================================================
kind                    end condition and keys
======================  ==========================================================================
``acquire``             features selected on ``bodies`` and registered on each body's appearance
``servo``               ``what`` ("relative": part against target; "part"; "target") moved by
                        ``positioner`` until the error is within ``tolerance_um`` for
                        ``settle_frames`` frames
``objective``           the turret turned to ``to``; features carried over (``reacquire = false``:
                        predicted through the turret's known offsets) or chosen again
``zoom``                the magnification driven continuously to ``to_x`` by the zoom's actuator
                        (time constant ``tau_s``) while servoing as a ``servo`` phase does; it ends
                        when the magnification is within 1 % of ``to_x`` and the servo has settled
``focus``               the focus drive brought ``body``'s surface (or the plane midway between
                        both: "both") into the focal plane by the focus measure's peak, found in a
                        sweep of ``range_dof`` depths of field in steps of half of one
``measure_height``      the part's height above the target by depth from focus: both bodies' peaks
                        in one sweep spanning the believed gap plus ``range_dof`` depths of field
``move_z``              the part lowered (or raised) by the manipulator to ``gap_um`` above the target,
                        by the last measured height
``release``             the gripper opened and retracted by ``retract_um``
``verify``              where the part is against its place, measured; with ``regrasp`` > 0 a
                        misplaced part is picked up, placed and released again, that many times at most
``hold``                ``duration_s`` of servoing nothing (the drifts act)
======================  ==========================================================================
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

from microservo.cosim.paper_table import OBJECTIVES

BODIES = ("target", "part")
#: What a focus phase may bring into focus: a body, or the plane midway between both.
FOCUS_BODIES = (*BODIES, "both")
#: The keys each kind takes beyond ``kind``, ``name`` and ``timeout_s``, with their defaults.
KINDS: dict[str, dict] = {
    "acquire": {"bodies": ["target", "part"], "count": 5},
    "servo": {"what": "relative", "positioner": "manipulator", "tolerance_um": 0.0, "settle_frames": 3,
              "offset_um": [0.0, 0.0]},
    "objective": {"to": "100X", "reacquire": True},
    "zoom": {"to_x": 200.0, "tau_s": 0.3, "what": "relative", "positioner": "manipulator", "tolerance_um": 0.0,
             "settle_frames": 3, "offset_um": [0.0, 0.0]},
    "focus": {"body": "target", "range_dof": 6.0},
    "measure_height": {"range_dof": 6.0},
    "move_z": {"gap_um": 0.0},
    "release": {"retract_um": 20.0},
    "verify": {"tolerance_um": 0.5, "regrasp": 0},
    "hold": {"duration_s": 1.0},
}
WHATS = ("relative", "part", "target")
POSITIONERS = ("manipulator", "stage")
DEFAULT_TIMEOUT_S = 10.0
#: A phase's name: it names the phase's metrics in checks and sweeps.
NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class Phase:
    """One validated phase: its kind, name, timeout and keys (defaults filled in)."""

    kind: str
    name: str
    timeout_s: float
    keys: dict = field(default_factory=dict)

    def __getitem__(self, key):
        return self.keys[key]


def _finite(v, lo=-math.inf, hi=math.inf) -> bool:
    return (not isinstance(v, bool)) and isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi


def _key_problem(kind: str, key: str, v) -> str | None:
    """What is wrong with the value ``v`` of ``key`` in a phase of ``kind`` (None: nothing)."""
    if key == "bodies":
        ok = isinstance(v, list) and v and all(b in BODIES for b in v) and len(set(v)) == len(v)
        return None if ok else f"must be a non-empty list drawn from {list(BODIES)}"
    if key in ("count", "settle_frames", "regrasp"):
        lo, hi = {"count": (1, 16), "settle_frames": (1, 1000), "regrasp": (0, 20)}[key]
        return None if isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi else \
            f"must be an integer in {lo}..{hi}"
    if key == "what":
        return None if v in WHATS else f"must be one of {', '.join(map(repr, WHATS))}"
    if key == "positioner":
        return None if v in POSITIONERS else f"must be one of {', '.join(map(repr, POSITIONERS))}"
    if key == "body":
        return None if v in FOCUS_BODIES else f"must be one of {', '.join(map(repr, FOCUS_BODIES))}"
    if key == "to":
        return None if v in OBJECTIVES else f"must be a catalog objective, one of {', '.join(map(repr, OBJECTIVES))}"
    if key == "reacquire":
        return None if isinstance(v, bool) else "must be true or false"
    if key == "offset_um":
        return None if isinstance(v, list) and len(v) == 2 and all(_finite(x, -1e4, 1e4) for x in v) else \
            "must be [x_um, y_um], finite, within +/-1e4 µm"
    bounds = {"tolerance_um": (0.0, 1e4), "range_dof": (0.5, 200.0), "gap_um": (-1e3, 1e4),
              "retract_um": (0.0, 1e4), "duration_s": (0.0, 3600.0), "to_x": (1.0, 1e4), "tau_s": (0.0, 60.0)}[key]
    return None if _finite(v, *bounds) else f"must be a finite number in {bounds[0]:g}..{bounds[1]:g}"


def parse_phases(items) -> tuple[tuple[Phase, ...], list[str]]:
    """The ``[[task]]`` tables as phases, and every problem found (key path ``task[i].key``, value, allowed)."""
    problems: list[str] = []
    if not isinstance(items, list) or not all(isinstance(t, dict) for t in items):
        return (), ["task: must be an array of tables, [[task]] entries, each with a kind"]
    phases = []
    for i, t in enumerate(items):
        where = f"task[{i}]"
        kind = t.get("kind")
        if kind not in KINDS:
            problems.append(f"{where}.kind = {kind!r}: must be one of {', '.join(map(repr, KINDS))}")
            continue
        keys = {k: (list(v) if isinstance(v, list) else v) for k, v in KINDS[kind].items()}
        name = t.get("name", f"{kind}{i}")
        if not isinstance(name, str) or not NAME.match(name):
            problems.append(f"{where}.name = {name!r}: must be a name of letters, digits and underscores, not "
                            "starting with a digit (it names the phase's metrics, e.g. phase.<name>.time_s)")
        timeout = t.get("timeout_s", DEFAULT_TIMEOUT_S)
        if not _finite(timeout, 1e-3, 3600.0):
            problems.append(f"{where}.timeout_s = {timeout!r}: must be a finite number in 0.001..3600 s")
        for k, v in t.items():
            if k in ("kind", "name", "timeout_s"):
                continue
            if k not in keys:
                allowed = ", ".join(["name", "timeout_s", *keys])
                problems.append(f"{where}.{k}: unknown key for kind = {kind!r}; allowed: {allowed}")
                continue
            if isinstance(keys[k], float) and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            err = _key_problem(kind, k, v)
            if err:
                problems.append(f"{where}.{k} = {v!r}: {err}")
            else:
                keys[k] = v
        if kind in ("servo", "zoom") and keys["what"] == "target" and keys["positioner"] != "stage":
            problems.append(f"{where}.positioner = {keys['positioner']!r}: the target lies on the stage; "
                            "with what = 'target' the positioner must be 'stage'")
        if kind in ("servo", "zoom") and keys["what"] == "part" and keys["positioner"] != "manipulator":
            problems.append(f"{where}.positioner = {keys['positioner']!r}: the part is held by the manipulator; "
                            "with what = 'part' the positioner must be 'manipulator'")
        phases.append(Phase(kind, name if isinstance(name, str) else f"{kind}{i}", float(timeout)
                            if _finite(timeout) else DEFAULT_TIMEOUT_S, keys))
    names = [p.name for p in phases]
    for n in sorted({n for n in names if names.count(n) > 1}):
        problems.append(f"task: the name {n!r} is given to more than one phase; names must be unique")
    return tuple(phases), problems


def task_problems(sections: dict) -> list[str]:
    """What a task scenario's other sections must be (``sections``: name -> built section): a manipulator to
    hold the part, the x/y servo of the model map, the frame-aligned command timing, and no focus servo of
    the step runs (a task focuses in its own phases)."""
    out = []
    if not sections["manipulator"].fmu:
        out.append("manipulator.fmu = '': a task moves the part with the manipulator; name its FMU (or FMU source "
                   "folder) in [manipulator] (docs/manipulator.md)")
    c = sections["controller"]
    if sorted(c.dofs) != ["x", "y"]:
        out.append(f"controller.dofs = {list(c.dofs)!r}: a task servos x and y (allowed: ['x', 'y'])")
    if c.jacobian != "model":
        out.append(f"controller.jacobian = {c.jacobian!r}: a task's servo phases use the model map of the objective "
                   "in use (allowed: 'model')")
    tm = sections["timing"]
    for key in ("readout_s", "compute_s", "jitter_s"):
        if getattr(tm, key) > 0:
            out.append(f"timing.{key} = {getattr(tm, key)!r}: a task applies commands at frame boundaries "
                       "(controller.latency_frames); allowed: 0")
    if sections["focus"].enabled:
        out.append("focus.enabled = true: a task focuses in its focus phases; allowed: false")
    if sections["camera"].exposure_s > 0:
        out.append(f"camera.exposure_s = {sections['camera'].exposure_s!r}: a task's frames are instantaneous; "
                   "allowed: 0")
    return out
