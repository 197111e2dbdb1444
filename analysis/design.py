"""A design of the visual-servo loop (eqs. 15, 17): its inputs, from a scenario or given, and its gain.

A *design* is an objective (its optics set the image Jacobian), a feature set, the
weights ``Q`` (1/px^2) and ``l`` or ``L``, the latency in frames, the vision period ``T``
and the stage model that replaces the ideal integrator of eq. 15
(:func:`microservo.analysis.design_stage.stage_for`). :func:`design_matrices` gives its
Jacobians, weights and the eq. (17) gain; :mod:`microservo.analysis.prediction` its closed
loop and figures.

The weight ``l`` is read as the scenario reads it, in image units (``L = l J^T J``, the
reading under which one l gives the same pole ``p = l / (T^2 q + l)`` at every
objective; :mod:`microservo.controllers.law` derives it). ``l_space="stage"`` takes L
itself in px^2 s^2/m^2, for comparison with the literal reading of eq. 17.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from microservo.controllers.calibration import calibrated_jacobian
from microservo.controllers.jacobian import stage_jacobian
from microservo.controllers.law import ControlledActiveVision, gain_matrix, image_space_weight
from microservo.cosim import components
from microservo.cosim.microscope import optics
from microservo.cosim.paper_table import TABLE1_Q
from microservo.cosim.scenario import CUSTOM_Q, ControllerSection
from microservo.errors import InputError

#: Vision period (s): the paper closes the loop at the 30 Hz frame rate.
T_DEFAULT_S = 1.0 / 30.0
#: How ``l`` is read: "image" (the scenario's and the master's reading): ``L = l J^T J``
#: (``microservo.controllers.law.image_space_weight``, l in s^2, the command weighed by the image
#: motion it causes); "stage": L itself in px^2 s^2/m^2 (times the identity if scalar).
L_SPACES = ("image", "stage")
#: Default weight and its reading: the scenario schema's (``microservo.cosim.scenario``), so that
#: ``analyze`` predicts what ``run`` simulates. p = l/(T^2 q + l) at every objective.
DEFAULT_L = float(ControllerSection().l)
DEFAULT_L_SPACE = "image"


@dataclass(frozen=True)
class DesignInputs:
    """The inputs of one design (the defaults are the scenario's).

    Parameters
    ----------
    objective : str
        Objective name in ``microservo.cosim.microscope.optics.catalog()`` ("20X", "100X", "200X", "500X").
    q : float or array or None
        Q in 1/px^2: a scalar (times the identity), the diagonal (2M,) or the full
        (2M, 2M) matrix. None takes Table 1's value for the objective.
    l : float or array
        The control weight, read as ``l_space`` says. "image": l in s^2, a scalar or one
        value per dof, ``L = l J^T J``. "stage": L in px^2 s^2/m^2, a scalar (times the
        identity), the diagonal (n,) or the full (n, n) matrix.
    l_space : str
        "image" (default, as the scenario and the master) or "stage".
    latency_frames : int
        Whole frames ``d`` between the frame and the command reaching the stage.
    features_px : tuple of (col, row) or None
        Feature positions in pixels; None is one feature at the image centre.
    dofs : tuple of str
        Controlled stage degrees of freedom (``microservo.controllers.jacobian`` names).
    T_s : float
        Vision period, s.
    stage_dynamics : bool
        True: the stage's closed loop as ``stage_model`` says
        (:func:`microservo.analysis.design_stage.stage_for`); False: the ideal integrator of eq. (15).
    step_px : float
        Size of the step in the predicted step response, px (the paper's 50).
    stage_params : dict
        StageServo FMU parameter overrides by name (SI), as the scenario's ``[stage] params``
        (the physical model's parameters, and the built-in stage's when ``scenario`` is None).
    stage_model : str
        One of :data:`microservo.analysis.design_stage.STAGE_MODELS`.
    scenario : microservo.cosim.scenario.Scenario or None
        The scenario whose stage (``microservo.cosim.components.build_stage``, commanded as its
        ``stage.command``) is identified; None: the built-in StageServo with ``stage_params``,
        velocity commands.
    optics : Optics or None
        The microscope and camera of the design when they are not the catalog's (a custom
        objective, your own camera, its mounting): the true ones. Used while its ``name`` is
        ``objective``; otherwise the catalog's objective.
    calibration : tuple or None
        ``(dofs, A)``: the calibrated map the controller uses (``controller.jacobian =
        "calibrated"``, A in px/m); None: the controller uses the optics' model without the
        camera's mounting (``"model"``).
    map_error : array (2, 2) or None
        The error of the controller's map (``controller.map_*``,
        :func:`microservo.cosim.components.map_error_matrix`): the controller's Jacobian is
        ``(I_M kron E) J_map``; None is no error.
    map_keys : str
        The scenario keys that set ``map_error``, as the user wrote them (for messages).
    online : bool
        ``controller.jacobian = "online"``: the controller estimates its map while it servos; the design is
        analysed with the map the estimate converges to, the true one (the learning transient is not modelled).
    delay_s : float
        The rig's delay beyond ``latency_frames``, s: the exposure's midpoint (half of
        ``camera.exposure_s``), readout and computation (``[timing]``); a fractional frame.
    jitter_s, jitter_distribution, late_probability
        The per-frame extra delay of ``[timing]``: at most ``jitter_s`` (s), drawn as
        ``microservo.cosim.loop.master.jitter_draws`` draws it.
        :func:`microservo.analysis.prediction.figures` analyses the worst case, ``delay_s + jitter_s``.
    """

    objective: str = "100X"
    q: object = None
    l: object = DEFAULT_L
    l_space: str = DEFAULT_L_SPACE
    latency_frames: int = 0
    features_px: tuple | None = None
    dofs: tuple = ("x", "y")
    T_s: float = T_DEFAULT_S
    stage_dynamics: bool = True
    step_px: float = 50.0
    stage_params: dict = dataclasses.field(default_factory=dict)
    stage_model: str = "auto"
    scenario: object = None
    optics: object = None
    calibration: object = None
    map_error: object = None
    map_keys: str = "controller.map_*"
    online: bool = False
    delay_s: float = 0.0
    jitter_s: float = 0.0
    jitter_distribution: str = "uniform"
    late_probability: float = 0.5

    def replace(self, **changes) -> "DesignInputs":
        return dataclasses.replace(self, **changes)


#: Radius (px) of the ring on which :func:`design_from_scenario` places automatically
#: chosen features when the design rotates (the translation columns do not depend on it).
AUTO_FEATURE_RING_PX = 100.0


def design_from_scenario(scenario, objective: str | None = None, stage_dynamics: bool = True,
                         stage_model: str = "auto") -> DesignInputs:
    """The design inputs of a ``microservo.cosim.scenario.Scenario`` (optionally at another objective).

    Q, L, dofs, latency and ``T = 1/frame_rate_hz`` come from the scenario; Q None keeps
    Table 1's value for whichever objective is analysed. Features: ``points_px`` when
    given; otherwise ``features.count`` features (the scene picks them at run time). For
    x/y translation their positions do not enter J, so they sit at the image centre;
    with theta they are spread on a ring of ``AUTO_FEATURE_RING_PX`` around it. The stage is
    the scenario's (``[stage]``), modelled as ``stage_model`` says
    (:data:`microservo.analysis.design_stage.STAGE_MODELS`).
    """
    c = scenario.controller
    pts = scenario.features.points_px
    name = objective or scenario.optics.objective
    # the scenario's own objective: its optics and camera, mounting included (the plant); another catalog
    # objective: that objective on the scenario's camera and mount (the same rig, the objective changed)
    if name == scenario.optics.objective:
        own = components.build_optics(scenario)
    else:
        own = components.catalog_optics(scenario, name) if name in optics.catalog() else None
    cal = components.ControllerJacobian(scenario, own or _optics(name)).calibration
    if pts:
        features = tuple(tuple(float(v) for v in p) for p in pts)
    else:
        n = int(scenario.features.count)
        w, h = (own if own is not None else _optics(name)).image_size
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        r = AUTO_FEATURE_RING_PX if "theta" in c.dofs and n > 1 else 0.0
        ang = 2 * np.pi * np.arange(n) / n
        features = tuple((cx + r * np.cos(a), cy + r * np.sin(a)) for a in ang)
    return DesignInputs(
        objective=objective or scenario.optics.objective,
        q=c.q, l=c.l, l_space="image", latency_frames=int(c.latency_frames), features_px=features,
        dofs=tuple(c.dofs), T_s=1.0 / float(scenario.run.frame_rate_hz), stage_dynamics=stage_dynamics,
        step_px=float(scenario.step.px) or 50.0, stage_params=dict(components.stage_params(scenario)),
        stage_model=stage_model, scenario=scenario, optics=own, calibration=cal,
        **timing_of(scenario),
    )


def map_keys(controller) -> str:
    """The ``controller.map_*`` keys a scenario sets away from no error, as ``key = value`` (for messages)."""
    c = controller
    scale = np.broadcast_to(np.asarray(c.map_scale, dtype=float), (2,))
    keys = [f"controller.{k} = {v!r}" for k, v, is_set in (
        ("map_scale", c.map_scale, not np.array_equal(scale, [1.0, 1.0])),
        ("map_rotation_deg", c.map_rotation_deg, c.map_rotation_deg != 0.0),
        ("map_flip", c.map_flip, c.map_flip != "none"), ("map_error", c.map_error, bool(c.map_error))) if is_set]
    return ", ".join(keys) or "controller.map_*"


def timing_of(scenario) -> dict:
    """The map error and the rig's delays of a scenario as :class:`DesignInputs` fields (module docstring)."""
    E = components.scenario_map_error(scenario)
    tm = scenario.timing
    online = scenario.controller.jacobian == "online"  # analysed with the map it converges to
    return {"map_error": None if online or np.array_equal(E, np.eye(2)) else E, "online": online,
            "map_keys": map_keys(scenario.controller),
            "delay_s": float(scenario.camera.exposure_s) / 2.0 + float(tm.readout_s) + float(tm.compute_s),
            "jitter_s": float(tm.jitter_s), "jitter_distribution": tm.jitter_distribution,
            "late_probability": float(tm.late_probability)}


def _optics(name: str):
    names = list(optics.catalog())
    if name not in names:
        raise InputError(f"objective = {name!r}: unknown objective; known: {', '.join(names)}")
    return optics.objective(name)


def _weight(value, size: int, field: str, unit: str) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        out = float(a) * np.eye(size)
    elif a.shape == (size,):
        out = np.diag(a)
    elif a.shape == (size, size):
        out = a
    else:
        raise InputError(f"{field}: shape {a.shape}; must be a scalar, ({size},) or ({size}, {size}) [{unit}]")
    if not np.all(np.isfinite(out)):
        raise InputError(f"{field} = {value!r}: must be finite [{unit}]")
    return out


@dataclass(frozen=True)
class DesignMatrices:
    """J (2M, n) px/m the true Jacobian (the plant), J_ctrl the one the controller uses, Q (2M, 2M)
    1/px^2, L (n, n) px^2 s^2/m^2 and K (n, 2M) m/s per px, both built from J_ctrl."""

    J: np.ndarray
    Q: np.ndarray
    L: np.ndarray
    K: np.ndarray
    J_ctrl: np.ndarray = None


def design_matrices(design: DesignInputs) -> DesignMatrices:
    """Jacobian, weights and the eq. (17) gain ``K = (T^2 J^T Q J + L)^-1 T J^T Q`` of a design.

    Q positive semi-definite and L positive definite are checked by
    ``microservo.controllers.law.ControlledActiveVision`` (its ``InputError`` propagates).
    """
    own = design.optics
    opt = own if own is not None and own.name == design.objective else _optics(design.objective)
    if design.features_px is None:
        w, h = opt.image_size
        points = np.array([[(w - 1) / 2.0, (h - 1) / 2.0]])
    else:
        points = np.atleast_2d(np.asarray(design.features_px, dtype=float))
        if points.ndim != 2 or points.shape[1] != 2 or len(points) == 0:
            raise InputError(f"features_px: shape {points.shape}; must be (M, 2) pixel (col, row) pairs, M >= 1")
    pose0 = (0.0, 0.0, 0.0, 0.0)
    J = np.asarray(stage_jacobian(points, opt, pose0, dofs=tuple(design.dofs)), dtype=float)
    if design.online:  # controller.jacobian = "online": the map its estimate converges to, the true one
        J_c = J.copy()
    elif design.calibration is not None:
        J_c = calibrated_jacobian(design.calibration[1], design.calibration[0], len(points), design.dofs)
    else:
        J_c = np.asarray(stage_jacobian(points, opt.without_mount(), pose0, dofs=tuple(design.dofs)), dtype=float)
    if design.map_error is not None:
        J_c = components.apply_map_error(J_c, np.asarray(design.map_error, dtype=float))
    m2, n = J.shape
    q = TABLE1_Q.get(design.objective, CUSTOM_Q) if design.q is None else design.q
    Q = _weight(q, m2, "Q", "1/px^2")
    if design.l_space == "image":
        l = np.asarray(design.l, dtype=float)
        if l.ndim > 1 or (l.ndim == 1 and l.shape != (n,)):
            raise InputError(f"l = {design.l!r}: with l_space = 'image' it must be a number or one value per dof "
                                   f"({n} values, s^2)")
        L = image_space_weight(J_c, l)
    elif design.l_space == "stage":
        L = _weight(design.l, n, "L", "px^2 s^2/m^2")
    else:
        raise InputError(f"l_space = {design.l_space!r}: must be one of {', '.join(L_SPACES)}")
    ControlledActiveVision(Q, L, design.T_s)  # validation: Q PSD, L PD, T > 0
    K = np.asarray(gain_matrix(J_c, Q, L, design.T_s), dtype=float)
    return DesignMatrices(J=J, Q=Q, L=L, K=K, J_ctrl=J_c)
