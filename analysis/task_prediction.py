"""The analysis of a task: each servo phase predicted at its objective, and the task's total time.

A servo phase is, for the analysis, the step of the visual servo (eqs. 15-17) at the objective in use when
it runs, with its positioner as the stage: the manipulator's FMU (identified through the master's drive,
:mod:`microservo.analysis.identify`) when the part moves, the stage's when the target moves. Its step is
the error it starts from (px; the scenario's start for the first, the previous servo phase's tolerance
for the others, or the error a run measured). python-control gives its poles, damping and margins
(:func:`microservo.analysis.prediction.figures`); its duration is read from the simulated step on the
positioner's FMU (:func:`microservo.analysis.robust.simulate_plant`) by the phase's own end rule:
the first frame after which the error stays within ``tolerance_um`` for ``settle_frames`` frames.

The other phases take the time their keys and the turret give (a focus sweep's frames and the focus
drive's moves, an objective change's ``turret.change_s``, a zoom's frames to within 1 % of its
magnification, a lift's frames at ``controller.v_max_mm_s``). The sum is the task's predicted time;
``microservo run`` sets each phase's beside the co-simulation's (:func:`with_prediction`).
"""
from __future__ import annotations

import math

import numpy as np

from microservo.analysis.design import design_from_scenario
from microservo.analysis.design_stage import stage_for
from microservo.analysis.prediction import figures
from microservo.analysis.robust import simulate_plant
from microservo.cosim import components
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.task import mechanics
from microservo.cosim.task.bodies import image_map
from microservo.cosim.task.runner import Z_SETTLE_FRAMES, servo_tolerance_m
from microservo.cosim.task.turret import ZOOM_PREFIX, offsets_m, zoom_optics, zoom_setting, zoom_step
from microservo.errors import MicroservoError

#: The keys of ``[stage]`` an own FMU is mapped by (copied from ``[manipulator]`` for a phase that moves the part).
OWN_FMU_KEYS = ("fmu", "command", "inputs", "outputs", "encoder_outputs", "params", "travel_um", "max_speed_mm_s")
#: Frames a servo phase is simulated at most beyond its timeout's frames.
HORIZON_MARGIN_FRAMES = 5


def phase_objectives(scenario) -> list[str]:
    """The optics in use when each phase of the task starts: an objective's name, or a zoom's setting."""
    out, current = [], scenario.optics.objective
    for p in scenario.task:
        out.append(current)
        if p.kind == "objective":
            current = p["to"]
        elif p.kind == "zoom":
            current = f"{ZOOM_PREFIX}{zoom_setting(p['to_x'], optics_of(scenario, current).magnification):.6g}"
    return out


def optics_of(scenario, name: str, base: str | None = None):
    """The optics ``name`` stands for in ``scenario``: its own objective, a catalog one, or a zoom's setting
    (``zoom:<m>``, on the scenario's objective or ``base``)."""
    if name.startswith(ZOOM_PREFIX):
        return zoom_optics(optics_of(scenario, base or scenario.optics.objective), float(name[len(ZOOM_PREFIX):]))
    if name == scenario.optics.objective:
        return components.build_optics(scenario)
    return components.catalog_optics(scenario, name)


def zoom_frames(m0: float, m_target: float, tau_s: float, T: float, limit: int = 100_000) -> int:
    """The first frame at which the zoom (:func:`microservo.cosim.task.turret.zoom_step`) from ``m0`` is within
    1 % of ``m_target``, as the runner's zoom phase counts it."""
    m, k = m0, 0
    while abs(math.log(m / m_target)) > math.log(1.01) and k < limit:
        m, k = zoom_step(m, m_target, tau_s, T), k + 1
    return k


def servo_scenario(scenario, phase, objective: str, error_px) -> scenario_mod.Scenario:
    """The step scenario a servo phase amounts to (module docstring): at ``objective``, its positioner as the
    stage, a step that removes ``error_px`` (the error it starts from, px (2,))."""
    data = scenario.to_dict(resolve_q=False)
    data.pop("task", None)
    if objective.startswith(ZOOM_PREFIX):  # a zoom's setting: a custom objective of its magnification and NA
        o = optics_of(scenario, objective)
        data["optics"] = {"magnification": o.magnification, "numerical_aperture": o.numerical_aperture,
                          "wavelength_um": data["optics"]["wavelength_um"]}
    elif scenario.optics.objective != objective:
        data["optics"] = {"objective": objective, "wavelength_um": data["optics"]["wavelength_um"]}
    if phase["positioner"] == "manipulator":
        data["stage"] = {k: data["manipulator"][k] for k in OWN_FMU_KEYS}
        data["thermal"]["dT_K"] = 0.0
    step = servo_step_px(phase, error_px)
    size = float(np.hypot(*step))
    # the step's own keys only name it (the simulation takes the whole vector, servo_step_px): a coarse phase's
    # step may be longer than a step scenario's frame allows
    data["step"] = {"px": min(size, 50.0), "direction_deg": math.degrees(math.atan2(step[1], step[0]))}
    data["run"]["duration_s"] = phase.timeout_s
    data["controller"]["diverge_px"] = max(float(data["controller"]["diverge_px"]), 2.0 * size + 1.0)
    return scenario_mod.from_dict(data, source=f"servo phase {phase.name!r}", base_dir=scenario.base_dir)


def servo_step_px(phase, error_px) -> np.ndarray:
    """The image motion (px, (2,)) a servo phase's positioner must make to remove ``error_px``."""
    sign = -1.0 if (phase["what"] == "relative" and phase["positioner"] == "stage") else 1.0
    return -sign * np.asarray(error_px, dtype=float)


def end_frame(error_px: np.ndarray, tol_px: float, settle_frames: int) -> int | None:
    """The phase's end rule on an error series ((K, 2) px): the first frame that ends ``settle_frames``
    successive frames within ``tol_px``, None when there is none."""
    inside = np.hypot(error_px[:, 0], error_px[:, 1]) <= tol_px
    run = 0
    for k, ok in enumerate(inside):
        run = run + 1 if ok else 0
        if run >= settle_frames:
            return k
    return None


def predict_servo(scenario, phase, objective: str, error_px) -> dict:
    """One servo phase predicted (module docstring): its figures and its predicted duration (s, None when
    it does not meet its end condition within its timeout)."""
    sc = servo_scenario(scenario, phase, objective, error_px)
    design = design_from_scenario(sc, None if objective.startswith(ZOOM_PREFIX) else objective)
    stage = stage_for(design)
    fig = figures(design, stage)
    T = design.T_s
    frames = int(math.ceil(phase.timeout_s / T)) + HORIZON_MARGIN_FRAMES
    delays = np.full(frames + 1, design.latency_frames * T)
    step = servo_step_px(phase, error_px)
    sim = simulate_plant(design, stage, delays, frames, step, scenario.controller.deadband_px,
                         scenario.controller.deadband_mode)
    optics = optics_of(scenario, objective)
    px_per_m = 1.0 / optics.object_pixel_m[0]
    tol_px = servo_tolerance_m(phase, scenario.controller.deadband_px, px_per_m) * px_per_m
    k = end_frame(sim["mean_error_px"], tol_px, phase["settle_frames"])
    duration = None if k is None or k * T > phase.timeout_s else k * T
    return {"name": phase.name, "objective": objective, "positioner": phase["positioner"],
            "step_px": float(np.hypot(*np.asarray(error_px, float))), "tolerance_px": tol_px,
            "predicted_s": duration, "predicted_frames": None if duration is None else int(k),
            "poles": fig["poles"], "stable": fig["stable"], "spectral_radius": fig["spectral_radius"],
            "gain_margin_db": fig["gain_margin_db"], "phase_margin_deg": fig["phase_margin_deg"],
            "settling_time_s": fig["settling_time_s"], "stage_model": fig["stage_model"]}


def _move_frames(dist_m: float, speed_m_s: float, T: float) -> int:
    """Frames the focus drive (or a lift) takes over ``dist_m`` at ``speed_m_s``."""
    return int(math.ceil(abs(dist_m) / (speed_m_s * T) - 1e-9)) if abs(dist_m) > 1e-12 else 0


def sweep_frames(span_m: float, dof_m: float, speed_m_s: float, T: float, first_move_m: float,
                 last_move_m: float) -> int:
    """Frames of a focus sweep as the runner makes it: the move to its first depth, at each of its depths
    (half a depth of field apart over ``span_m``) a frame measured after the move there, and the move to
    where it ends (``last_move_m`` from its last depth)."""
    step = dof_m / 2.0
    n = max(5, int(math.ceil(span_m / step)) + 1)
    return (_move_frames(first_move_m, speed_m_s, T) + (n - 1) * _move_frames(step, speed_m_s, T) + n
            + _move_frames(last_move_m, speed_m_s, T))


def predict_task(scenario, initial_errors_px: dict | None = None) -> dict:
    """Every phase's predicted time and each servo phase's prediction (:func:`predict_servo`).

    ``initial_errors_px``: phase name -> the error (px, (2,)) it started from in a run; without it the first
    servo phase starts from ``part.start_um`` and each later one from the previous one's tolerance."""
    T = 1.0 / scenario.run.frame_rate_hz
    objectives = phase_objectives(scenario)
    tu = scenario.turret
    focus_speed = tu.focus_speed_um_s * 1e-6
    v = scenario.controller.v_max_mm_s * 1e-3
    gap = scenario.part.start_um[2] * 1e-6  # the part's lower face above the target, m
    thick = scenario.part.thickness_um * 1e-6
    focal = 0.0  # the plane in focus above the target's surface, m (the task starts focused on the target)
    start_xy = np.array(scenario.part.start_um[:2], float) * 1e-6
    phases, servo, last_tol_m = [], [], None
    for p, obj in zip(scenario.task, objectives):
        optics = optics_of(scenario, obj)
        dof = optics.depth_of_field_m
        px_per_m = 1.0 / optics.object_pixel_m[0]
        entry = {"name": p.name, "kind": p.kind, "objective": obj}
        if p.kind == "zoom":
            entry["predicted_s"] = (zoom_frames(optics.magnification, p["to_x"], p["tau_s"], T)
                                    + p["settle_frames"] - 1) * T
        elif p.kind == "servo":
            if initial_errors_px and p.name in initial_errors_px:
                e0 = np.asarray(initial_errors_px[p.name], float)
            elif last_tol_m is None:
                e0 = image_map(optics) @ start_xy
            else:
                e0 = np.array([last_tol_m * px_per_m, 0.0])
            pred = predict_servo(scenario, p, obj, e0)
            servo.append(pred)
            last_tol_m = pred["tolerance_px"] / px_per_m
            entry["predicted_s"] = pred["predicted_s"]
        elif p.kind == "objective":
            entry["predicted_s"] = tu.change_s if p["to"] != obj else 0.0
            if p["to"] != obj:
                focal += offsets_m(tu, p["to"])[1] - offsets_m(tu, obj)[1]
        elif p.kind in ("focus", "measure_height"):
            top = gap + thick
            span = p["range_dof"] * dof
            if p.kind == "measure_height":
                span += abs(top)
                centre, end = focal + top / 2.0, 0.0  # it ends focused on the target
            elif p["body"] == "both":
                span += abs(top)
                centre, end = top / 2.0, top / 2.0
            else:
                centre, end = focal, (0.0 if p["body"] == "target" else top)
            frames = sweep_frames(span, dof, focus_speed, T, centre - span / 2.0 - focal, centre + span / 2.0 - end)
            entry["predicted_s"] = frames * T
            focal = end
        elif p.kind == "move_z":
            dz = gap - p["gap_um"] * 1e-6
            gap = p["gap_um"] * 1e-6
            entry["predicted_s"] = (max(1, _move_frames(dz, v, T)) + Z_SETTLE_FRAMES) * T
        elif p.kind == "release":
            entry["predicted_s"] = (2 * mechanics.GRIP_FRAMES + max(1, _move_frames(p["retract_um"] * 1e-6, v, T))) * T
        elif p.kind == "hold":
            entry["predicted_s"] = round(p["duration_s"] / T) * T
        else:  # acquire, verify: one frame each (a verify that re-grasps takes more)
            entry["predicted_s"] = T
        phases.append(entry)
    known = [e["predicted_s"] for e in phases if e["predicted_s"] is not None]
    return {"phases": phases, "servo": servo, "total_s": float(sum(known)),
            "complete": len(known) == len(phases),
            "turret": {o: {"parcentric_um": (offsets_m(tu, o)[0] * 1e6).tolist(), "parfocal_um": offsets_m(tu, o)[1] * 1e6}
                       for o in sorted({o for o in objectives if not o.startswith(ZOOM_PREFIX)}
                                       | {p["to"] for p in scenario.task if p.kind == "objective"})}}


def with_prediction(scenario, summary: dict) -> dict:
    """A task's summary (``task.json``) with its ``prediction``: :func:`predict_task` with each servo phase
    started from the error it started from in the run (the phases the task did not reach from the nominal)."""
    starts = {p["name"]: p["info"]["start_error_px"] for p in summary["phases"]
              if p["kind"] == "servo" and "start_error_px" in p.get("info", {})}
    try:
        return {**summary, "prediction": predict_task(scenario, starts)}
    except MicroservoError as exc:  # the run's record stands without it; say why there is none
        return {**summary, "prediction": {"error": str(exc), "phases": [], "servo": [], "total_s": None,
                                          "complete": False}}
