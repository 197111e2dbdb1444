"""The preflight's check: the problems of a design that ``microservo run`` refuses, each in a sentence."""
from __future__ import annotations

import numpy as np

from microservo.analysis.design import DesignInputs, design_from_scenario, design_matrices
from microservo.analysis.prediction import figures
from microservo.cosim import components

#: preflight thresholds: below these margins a design is reported as a problem.
MIN_GAIN_MARGIN_DB = 3.0
MIN_PHASE_MARGIN_DEG = 20.0


def preflight(design, min_gain_margin_db: float = MIN_GAIN_MARGIN_DB,
              min_phase_margin_deg: float = MIN_PHASE_MARGIN_DEG, stage=None) -> list[str]:
    """Problems of a design that ``microservo run`` refuses without ``--allow-unstable``.

    Returns an empty list for a design that is stable with at least the given margins,
    else one sentence per problem (instability with its spectral radius, each axis
    whose gain or phase margin falls short). ``design`` is a :class:`DesignInputs` or a
    :class:`~microservo.cosim.scenario.Scenario`.
    """
    if not isinstance(design, DesignInputs):
        design = design_from_scenario(design)
    f = figures(design, stage)
    problems = problems_of(f, min_gain_margin_db, min_phase_margin_deg)
    hint = mount_hint(design)
    if not f["stable"]:
        reason = map_reason(design)
        if reason:
            problems = problems + [reason]
    return problems + [hint] if problems and hint else problems


def run_preflight(scenario) -> list[str]:
    """The check ``microservo run`` makes before a run: only a design predicted unstable is a problem
    (thin margins are for ``analyze`` to report)."""
    return preflight(scenario, min_gain_margin_db=0.0, min_phase_margin_deg=0.0)


def capture_notes(scenario) -> list[str]:
    """The capture verdict of the scenario's step at its own objective
    (:func:`microservo.analysis.robust.capture`), as sentences: a warning that features will be lost at frame
    k, or a note that the wider search will find them again; none when they are tracked."""
    import math

    from microservo.analysis import robust

    design = design_from_scenario(scenario)
    ang = math.radians(scenario.step.direction_deg)
    step = (scenario.step.px * math.cos(ang), scenario.step.px * math.sin(ang))
    c = robust.capture(design, None, step, scenario.features.search_radius_px, scenario.features.reach_px)
    sentence = robust.capture_sentence(c, scenario.optics.objective)
    if sentence is None:
        return []
    return [("warning: " if c["verdict"] == "lost" else "note: ") + sentence]


def problems_of(f: dict, min_gain_margin_db: float = MIN_GAIN_MARGIN_DB,
                min_phase_margin_deg: float = MIN_PHASE_MARGIN_DEG) -> list[str]:
    """:func:`preflight`'s problem sentences from an already computed :func:`figures` dict."""
    problems = []
    q = f["q_per_px2"] if not isinstance(f["q_per_px2"], list) else "(matrix)"
    label = (f"{f['objective']} with controller.q = {q}, controller.l = {f['l']} ({f['l_space']} units), "
             f"controller.latency_frames = {f['latency_frames']}")
    if f.get("rig_delay_s"):
        label += f" and {f['rig_delay_s'] * 1e3:.4g} ms of rig delay (camera.exposure_s / 2 + [timing], jitter worst case)"
    if f.get("map_error") is not None:
        label += f", the controller's map error E = {np.round(f['map_error'], 4).tolist()} ({f.get('map_keys', 'controller.map_*')})"
    if f.get("stage_params"):
        label += ", " + ", ".join(f"stage.params.{k} = {v!r}" for k, v in sorted(f["stage_params"].items()))
    if not f["stable"]:
        problems.append(f"{label}: unstable, largest closed-loop pole |z| = {f['spectral_radius']:.4f} >= 1")
    for axis, m in f["margins_per_axis"].items():
        gm, pm = m["gain_margin_db"], m["phase_margin_deg"]
        if gm is not None and gm < min_gain_margin_db:
            problems.append(f"{label}: axis {axis} gain margin {gm:.2f} dB < {min_gain_margin_db} dB")
        if pm is not None and pm < min_phase_margin_deg:
            problems.append(f"{label}: axis {axis} phase margin {pm:.1f} deg < {min_phase_margin_deg} deg")
    return problems


def map_reason(design: DesignInputs) -> str | None:
    """Why the controller's map makes the loop unstable, in words, or None (it does not by itself).

    The static loop gain ``T K J`` (n x n) has an eigenvalue with a negative real part when the
    controller's map points against the true one along some direction: the command pushes the
    error away there (positive feedback). ``det E < 0`` (a reflection) always gives one.
    """
    mats = design_matrices(design)
    lam = np.linalg.eigvals(design.T_s * mats.K @ mats.J)
    E = None if design.map_error is None else np.asarray(design.map_error, dtype=float)
    if E is not None and np.linalg.det(E) < 0:
        return (f"the controller's map is a reflection of the true one ({design.map_keys}: det E = "
                f"{np.linalg.det(E):.3g} < 0): along the mirrored direction the command pushes the error away "
                "(positive feedback)")
    if np.any(lam.real < 0):
        return (f"the controller's map points against the true one (loop gain eigenvalues "
                f"{', '.join(f'{z.real:.3g}{z.imag:+.3g}j' for z in lam)}; a real part < 0 is positive feedback: "
                "a sign error, or a rotation beyond 90 deg)")
    return None


def mount_hint(design: DesignInputs) -> str | None:
    """Why a design with a mounted camera and the optics' model map fails, and what to do; None otherwise."""
    o = design.optics
    if (o is None or design.calibration is not None or design.online
            or (o.camera_rotation_rad == 0 and o.camera_flip == "none")):
        return None
    return components.mount_sentence(o)
