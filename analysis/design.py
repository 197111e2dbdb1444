"""Per-design figures and sweeps of the visual-servo loop (eqs. 15, 17) with python-control.

A *design* is an objective (its optics set the image Jacobian), a feature set, the
weights ``Q`` (1/px^2) and ``l`` or ``L``, the latency in frames, the vision period ``T``
and the stage model that replaces the ideal integrator of eq. 15 (:func:`stage_for`): the
built-in StageServo's closed PID loop from its parameters
(:mod:`microservo.analysis.stage_model`), or any stage's closed loop identified from its own
response (:mod:`microservo.analysis.identify`). :func:`figures` gives its closed-loop poles,
stability, damping, step figures, gain and phase margins and largest stable latency;
:func:`sweep` tabulates designs across objectives and weights; :func:`analyze` is what
``microservo analyze`` and the report compute; :func:`preflight` lists the problems
``microservo run`` refuses to run.

The weight ``l`` is read as the scenario reads it, in image units (``L = l J^T J``, the
reading under which one l gives the same pole ``p = l / (T^2 q + l)`` at every
objective; :mod:`microservo.controllers.law` derives it). ``l_space="stage"`` takes L
itself in px^2 s^2/m^2, for comparison with the literal reading of eq. 17.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import control
import numpy as np

from microservo.analysis import identify, models, stage_model
from microservo.controllers.calibration import calibrated_jacobian
from microservo.controllers.jacobian import stage_jacobian
from microservo.controllers.law import ControlledActiveVision, gain_matrix, image_space_weight
from microservo.cosim import components
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.microscope import optics
from microservo.cosim.output.terminal import format_table as _format_table
from microservo.cosim.paper_table import OBJECTIVES, TABLE1_Q
from microservo.cosim.scenario import CUSTOM_Q, ControllerSection
from microservo.errors import InputError
from microservo.fmus.build import fmu_path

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
#: preflight thresholds: below these margins a design is reported as a problem.
MIN_GAIN_MARGIN_DB = 3.0
MIN_PHASE_MARGIN_DEG = 20.0
#: Settling band of control.step_info (2 %).
SETTLING_BAND = 0.02
#: Largest latency (frames) that max_stable_latency_frames searches.
LATENCY_SEARCH_FRAMES = 30
#: Horizon of the predicted step (frames); a response not settled by then has no settling time.
STEP_HORIZON_FRAMES = 300
#: ``DesignInputs.stage_model``: "auto" (the physical model for the built-in StageServo taking velocity
#: commands, else identified), "physical" (:mod:`microservo.analysis.stage_model`, the built-in
#: StageServo in velocity mode only) or "identified" (:mod:`microservo.analysis.identify`).
STAGE_MODELS = ("auto", "physical", "identified")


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
        True: the stage's closed loop as ``stage_model`` says (:func:`stage_for`); False: the
        ideal integrator of eq. (15).
    step_px : float
        Size of the step in the predicted step response, px (the paper's 50).
    stage_params : dict
        StageServo FMU parameter overrides by name (SI), as the scenario's ``[stage] params``
        (the physical model's parameters, and the built-in stage's when ``scenario`` is None).
    stage_model : str
        One of :data:`STAGE_MODELS`.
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
    delay_s : float
        The rig's delay beyond ``latency_frames``, s: the exposure's midpoint (half of
        ``camera.exposure_s``), readout and computation (``[timing]``); a fractional frame.
    jitter_s, jitter_distribution, late_probability
        The per-frame extra delay of ``[timing]``: at most ``jitter_s`` (s), drawn as
        ``microservo.cosim.loop.master.jitter_draws`` draws it. :func:`figures` analyses the
        worst case, ``delay_s + jitter_s``.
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
    the scenario's (``[stage]``), modelled as ``stage_model`` says (:data:`STAGE_MODELS`).
    """
    c = scenario.controller
    pts = scenario.features.points_px
    name = objective or scenario.optics.objective
    # the scenario's own objective: its optics and camera, mounting included (the plant)
    own = components.build_optics(scenario) if name == scenario.optics.objective else None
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
    return {"map_error": None if np.array_equal(E, np.eye(2)) else E,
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
    if design.calibration is not None:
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


@dataclass(frozen=True)
class StageModel:
    """The per-axis stage models of a design (a sequence of them, as :mod:`microservo.analysis.models` takes).

    Attributes
    ----------
    kind : str
        "physical" (:mod:`microservo.analysis.stage_model`) or "identified" (:mod:`microservo.analysis.identify`).
    dofs : tuple of str
    systems : tuple of control.LTI
        One per dof: velocity command (m/s, rad/s) -> true position (m, rad), ``dt = T``.
    identification : microservo.analysis.identify.StageIdentification or None
        The identification behind an identified model.
    """

    kind: str
    dofs: tuple
    systems: tuple
    identification: object = None

    def __iter__(self):
        return iter(self.systems)

    def __len__(self) -> int:
        return len(self.systems)

    def __getitem__(self, i):
        return self.systems[i]

    @property
    def label(self) -> str:
        """What the model is, in words (``figures()["stage_model"]``)."""
        if self.kind == "physical":
            return "stage PID loop (FMU parameters)"
        if self.kind == "ideal":  # the ideal integrator with a fractional delay (delayed_stage)
            return "ideal integrator T/(z-1)"
        i = self.identification
        return f"identified from the stage's response ({i.stage_name}, {i.command} commands)"

    def summary(self) -> dict:
        """JSON-ready: the kind and, per axis, the model's order and (identified) orders, NRMSE, seeds."""
        out = {"kind": self.kind, "label": self.label, "axes": {}}
        for d, sys in zip(self.dofs, self.systems):
            out["axes"][d] = {"states": int(control.ss(sys).nstates)}
        if self.identification is not None:
            ident = self.identification.summary()
            out.update({k: v for k, v in ident.items() if k != "axes"})
            for d in self.dofs:
                out["axes"][d].update(ident["axes"][d])
        return out


def stage_model_kind(design: DesignInputs) -> str:
    """"physical" or "identified": ``design.stage_model`` with "auto" resolved (:data:`STAGE_MODELS`).

    Raises
    ------
    InputError
        An unknown choice, or "physical" for a stage the physical model does not describe.
    """
    sc = design.scenario
    own_fmu = bool(sc is not None and sc.stage.fmu)
    command = sc.stage.command if sc is not None else "velocity"
    if design.stage_model not in STAGE_MODELS:
        raise InputError(f"stage model {design.stage_model!r}: must be one of {', '.join(STAGE_MODELS)}")
    if design.stage_model == "auto":
        return "identified" if own_fmu or command != "velocity" else "physical"
    if design.stage_model == "physical" and (own_fmu or command != "velocity"):
        what = f"stage.fmu = {sc.stage.fmu!r}" if own_fmu else f"stage.command = {command!r}"
        raise InputError(f"stage model 'physical': it models the built-in StageServo taking velocity commands, "
                         f"not {what}; use 'identified' (or 'auto')")
    return design.stage_model


def stage_for(design: DesignInputs) -> StageModel | None:
    """The stage model of a design (None for the ideal integrator), as :func:`stage_model_kind` chooses.

    Physical: :func:`microservo.analysis.stage_model.discrete_stage_models` of ``stage_params``.
    Identified: :func:`microservo.analysis.identify.identify_stage` of the design's stage at
    ``T`` through the master's drive, with the defaults of that module (seed 1; travel
    ``identify.DEFAULT_TRAVEL``; speed budget the built-in stage's ``<axis>.v_max`` with the
    overrides, else that module's rule), identified once per process for each (FMU file
    content, parameters, mapping, command, dofs, T).
    """
    if not design.stage_dynamics:
        return None
    dofs = tuple(design.dofs)
    if stage_model_kind(design) == "physical":
        systems = stage_model.discrete_stage_models(design.T_s, dofs, design.stage_params)
        return StageModel("physical", dofs, tuple(systems))
    ident = identified_stage(_stage_scenario(design), dofs, design.T_s)
    return StageModel("identified", dofs, ident.systems, ident)


def _stage_scenario(design: DesignInputs):
    """The scenario whose stage a design identifies (the default one with ``stage_params`` if it has none)."""
    if design.scenario is not None:
        return design.scenario
    return scenario_mod.load(None).replace(stage__params=dict(design.stage_params))


#: In-memory identifications: key (see :func:`identified_stage`) -> StageIdentification.
_IDENTIFIED: dict = {}
#: File hashes: (path, size, mtime_ns) -> sha256 hex digest.
_FILE_HASHES: dict = {}


def _file_hash(path: Path) -> str:
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _FILE_HASHES:
        _FILE_HASHES[key] = hashlib.sha256(path.read_bytes()).hexdigest()
    return _FILE_HASHES[key]


def identified_stage(scenario, dofs: Sequence[str], T: float):
    """:func:`microservo.analysis.identify.identify_stage` of ``scenario``'s stage, cached in memory.

    The key is the FMU file's content (sha256), the stage parameters
    (``microservo.cosim.components.stage_params``), the FMU mapping and command, ``dofs`` and ``T``.
    """
    st = scenario.stage
    path = Path(scenario.base_dir) / st.fmu if st.fmu else Path(fmu_path())
    params = components.stage_params(scenario)
    key = (_file_hash(path), tuple(sorted((k, repr(v)) for k, v in params.items())), st.command,
           st.travel_um, st.max_speed_mm_s,
           tuple(tuple(sorted(m.items())) for m in (st.inputs, st.outputs, st.encoder_outputs)), tuple(dofs), float(T))
    if key not in _IDENTIFIED:
        speed = travel = None
        if not st.fmu:  # the built-in stage: its own velocity limits, with the scenario's overrides
            p = stage_model.fmu_parameters(params)
            speed = {d: p[f"{d}.v_max"] for d in dofs}
        if st.max_speed_mm_s > 0:
            speed = {d: st.max_speed_mm_s * 1e-3 for d in dofs}
        if st.travel_um > 0:
            travel = {d: st.travel_um * 1e-6 for d in dofs}
        _IDENTIFIED[key] = identify.identify_stage(lambda: components.build_stage(scenario), dofs, st.command,
                                                   T, speed=speed, travel=travel)
    return _IDENTIFIED[key]


def closed_loop(design: DesignInputs, stage=None, latency_frames: int | None = None) -> control.StateSpace:
    """The closed servo loop ``x_D -> x`` (px -> px) of a design, :func:`microservo.analysis.models.servo_loop`."""
    mats = design_matrices(design)
    stage = stage_for(design) if stage is None else stage
    d = design.latency_frames if latency_frames is None else latency_frames
    return models.servo_loop(mats.J, mats.K, design.T_s, stage, d)


def _finite_or_none(v):
    v = float(v)
    return v if math.isfinite(v) else None


def damping(sys: control.StateSpace):
    """Natural frequency (rad/s) and damping ratio of each pole (``control.damp``, z = e^{sT}).

    A pole at ``z = 0`` (deadbeat) has no equivalent s-plane pole; it is reported with
    damping 1 and natural frequency None (infinite).
    """
    poles = sys.poles()
    with np.errstate(divide="ignore", invalid="ignore"):
        wn, zeta, _ = control.damp(sys, doprint=False)
    out = []
    for z, w, c in zip(poles, wn, zeta):
        if abs(z) < 1e-12:
            out.append((None, 1.0))
        else:
            out.append((_finite_or_none(w), _finite_or_none(c)))
    return poles, out


def figures(design: DesignInputs, stage=None) -> dict:
    """Every figure of one design, as a JSON-ready dict (SI units; px for the step).

    ``stage``: as :func:`models.servo_loop` takes it (a :class:`StageModel`, per-axis models, or None
    for :func:`stage_for` of the design). Keys: objective, q, l, latency_frames, stage_model (the
    stage model in words, :func:`stage_label`), T_s, poles ([re, im] pairs),
    spectral_radius, stable, damping (per pole: wn_rad_s, zeta), min_damping,
    rise_time_s, settling_time_s (2 % band), overshoot_pct (step of ``step_px`` on the
    x coordinate of every feature, response of feature 1's x), gain_margin_db and
    phase_margin_deg (smallest over axes, None when infinite; per axis in ``margins_per_axis``: loop broken
    at that plant input, other axes closed), max_stable_latency_frames,
    ideal_poles (eq. 15 closed by eq. 17 without latency or stage dynamics, ``eig(I - T K J)``;
    ``L/(T^2 J^2 Q + L)`` per axis for one feature in pure translation, ``l/(T^2 q + l)``
    for the image-space weight).
    Non-finite values are None.
    """
    mats = design_matrices(design)
    stage = stage_for(design) if stage is None else stage
    T = design.T_s
    d = int(design.latency_frames)
    rig_delay_s = float(design.delay_s) + float(design.jitter_s)  # the worst case of the jitter
    if rig_delay_s > 0:
        stage, d = delayed_stage(design, stage, d * T + rig_delay_s)
    sys = models.servo_loop(mats.J, mats.K, T, stage, d)
    d_design = int(design.latency_frames)
    poles, damp = damping(sys)
    rho = float(np.max(np.abs(poles), initial=0.0))
    stable = rho < 1.0
    info = step_figures(sys, mats.J, T) if stable else None
    margins, disks = {}, {}
    for i, name in enumerate(design.dofs):
        loop = models.axis_loop(mats.J, mats.K, T, i, stage, d)
        margins[name] = models.margins(loop)
        disks[name] = models.disk_margin(loop) if stable else (0.0, 0.0, 0.0)
    gm_min = min(gm for gm, _ in margins.values())
    pm_min = min(pm for _, pm in margins.values())
    zetas = [z for _, z in damp if z is not None]
    ideal = np.sort_complex(np.linalg.eigvals(np.eye(mats.J.shape[1]) - T * mats.K @ mats.J))
    return {
        "objective": design.objective,
        "stage_params": {k: v for k, v in design.stage_params.items() if k not in ("dT_amp", "tau_thermal")},
        "q_per_px2": float(mats.Q[0, 0]) if np.allclose(mats.Q, mats.Q[0, 0] * np.eye(len(mats.Q))) else mats.Q.tolist(),
        "l": np.asarray(design.l, dtype=float).tolist(),
        "l_space": design.l_space,
        "L_px2_s2_per_m2": mats.L.tolist(),
        "latency_frames": d_design,
        "stage_model": stage_label(stage),
        "T_s": T,
        "poles": [[float(p.real), float(p.imag)] for p in poles],
        "spectral_radius": rho,
        "stable": bool(stable),
        "damping": [{"wn_rad_s": w, "zeta": z} for w, z in damp],
        "min_damping": min(zetas) if zetas else None,
        "rise_time_s": None if info is None else info["rise_time_s"],
        "settling_time_s": None if info is None else info["settling_time_s"],
        "overshoot_pct": None if info is None else info["overshoot_pct"],
        "gain_margin_db": _finite_or_none(gm_min),
        "phase_margin_deg": _finite_or_none(pm_min),
        "margins_per_axis": {k: {"gain_margin_db": _finite_or_none(gm), "phase_margin_deg": _finite_or_none(pm),
                                 "disk_margin": _finite_or_none(disks[k][0]),
                                 "disk_gain_margin_db": _finite_or_none(disks[k][1]),
                                 "disk_phase_margin_deg": _finite_or_none(disks[k][2])}
                             for k, (gm, pm) in margins.items()},
        "disk_margin": _finite_or_none(min(v[0] for v in disks.values())),
        "map_error": None if design.map_error is None else np.asarray(design.map_error, dtype=float).tolist(),
        "map_keys": design.map_keys,
        "rig_delay_s": rig_delay_s,
        "delay_frames": int(design.latency_frames) + rig_delay_s / T,
        "max_stable_latency_frames": models.max_stable_latency(mats.J, mats.K, T, stage, LATENCY_SEARCH_FRAMES),
        "ideal_poles": [[float(p.real), float(p.imag)] for p in ideal],
    }


def delayed_stage(design: DesignInputs, stage, tau_s: float):
    """The stage of a design with its command delayed by ``tau_s`` (s): ``(stage, whole_frames)``.

    ``tau_s = (d + alpha) T``: ``d`` whole frames (returned, for :func:`models.servo_loop`'s shift
    register) and the fraction ``alpha`` inside the stage model. The physical model: the modified
    z-transform of its continuous PID loop with the hold starting ``alpha T`` (plus its PID tick)
    late, exact for that model (:func:`microservo.analysis.stage_model.discrete_stage`). An identified
    model or the ideal integrator: the held command split at ``alpha T``,
    ``G(z) ((1 - alpha) + alpha z^-1)`` (:func:`models.split_hold`), exact for the integrator.
    """
    T = design.T_s
    whole = int(math.floor(tau_s / T + 1e-9))
    alpha = max(0.0, tau_s / T - whole)
    if alpha < 1e-9:
        return stage, whole
    if isinstance(stage, StageModel) and stage.kind == "physical":
        params = stage_model.fmu_parameters(design.stage_params)
        ticks = stage_model.INPUT_DELAY_TICKS + alpha * T * params["pid_rate_hz"]
        if ticks / params["pid_rate_hz"] >= T:  # the PID tick carries the hold into the next frame
            whole, ticks = whole + 1, ticks - T * params["pid_rate_hz"]
        systems = tuple(stage_model.discrete_stage(T, a, params, ticks) for a in stage.dofs)
        return StageModel("physical", stage.dofs, systems), whole
    base = [models.ideal_stage(T)] * len(design.dofs) if stage is None else list(stage)
    systems = tuple(models.split_hold(g, alpha) for g in base)
    if stage is None:
        return StageModel("ideal", tuple(design.dofs), systems), whole
    return StageModel(stage.kind, stage.dofs, systems, stage.identification), whole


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


def held_velocity_response(sys, T: float, v: float = 1e-3, on_frames: int = 10, frames: int = 30) -> np.ndarray:
    """Position (m) of a stage model at frame times ``0..frames`` for ``v`` m/s held over frames ``0..on_frames-1``, then 0."""
    k = np.arange(frames + 1)
    return np.squeeze(control.forced_response(sys, T=k * T, U=np.where(k < on_frames, v, 0.0)).outputs)


def stage_label(stage) -> str:
    """What ``stage`` (as :func:`figures` takes it) is, in words."""
    if stage is None:
        return "ideal integrator T/(z-1)"
    return stage.label if isinstance(stage, StageModel) else "given per-axis models"


def step_input(J: np.ndarray) -> np.ndarray:
    """Reference direction of the step: every feature's x coordinate moved by 1 px.

    That is the image of a stage translation along the first controlled axis for any
    feature set (a rigid image shift), and for one feature a step on one coordinate.
    """
    r = np.zeros(J.shape[0])
    r[0::2] = 1.0
    return r


def step_response(sys: control.StateSpace, J: np.ndarray, T: float, step_px: float = 1.0,
                  n_frames: int = STEP_HORIZON_FRAMES):
    """Predicted response of feature 1's x (px) to a ``step_px`` step of :func:`step_input`.

    Returns ``(t_s, x_px)`` at the frame times ``0, T, ..., n_frames T``.
    """
    r = step_input(J) * step_px
    siso = control.ss(sys.A, sys.B @ r[:, None], sys.C[[0], :], sys.D[[0], :] @ r[:, None], dt=sys.dt)
    t = np.arange(n_frames + 1) * T
    resp = control.step_response(siso, T=t)
    return resp.time, np.squeeze(resp.outputs)


def step_figures(sys: control.StateSpace, J: np.ndarray, T: float) -> dict:
    """``control.step_info`` (2 % settling band) of the predicted unit step, in s and %.

    A response that has not settled within ``STEP_HORIZON_FRAMES`` gets settling_time_s None.
    """
    t, y = step_response(sys, J, T, 1.0)
    yfinal = float(np.squeeze(sys.C[[0], :] @ np.linalg.solve(np.eye(sys.nstates) - sys.A, sys.B @ step_input(J))
                              + sys.D[[0], :] @ step_input(J))) if sys.nstates else float(y[-1])
    if not (np.isfinite(yfinal) and yfinal):  # Q = 0: the step never moves the stage; no rise, no settling
        return {"rise_time_s": None, "settling_time_s": None, "overshoot_pct": 0.0, "final_value": yfinal}
    settled = np.all(np.abs(y[-10:] - yfinal) <= SETTLING_BAND * abs(yfinal))
    try:
        info = control.step_info(y, T=t, yfinal=yfinal, SettlingTimeThreshold=SETTLING_BAND)
    except IndexError:  # the response never reaches its rise band within the horizon: a slow design, not a bug
        peak = float(np.max(y)) if len(y) else 0.0
        over = (peak - yfinal) / abs(yfinal) * 100.0 if yfinal else 0.0
        return {"rise_time_s": None, "settling_time_s": None, "overshoot_pct": max(0.0, over), "final_value": yfinal}
    return {
        "rise_time_s": float(info["RiseTime"]),
        "settling_time_s": float(info["SettlingTime"]) if settled else None,
        "overshoot_pct": float(info["Overshoot"]) if info["Overshoot"] > 1e-9 else 0.0,  # rounding, not overshoot
        "final_value": yfinal,
    }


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


def mount_hint(design: DesignInputs) -> str | None:
    """Why a design with a mounted camera and the optics' model map fails, and what to do; None otherwise."""
    o = design.optics
    if o is None or design.calibration is not None or (o.camera_rotation_rad == 0 and o.camera_flip == "none"):
        return None
    return components.mount_sentence(o)




def run_preflight(scenario) -> list[str]:
    """The check ``microservo run`` makes before a run: only a design predicted unstable is a problem
    (thin margins are for ``analyze`` to report)."""
    return preflight(scenario, min_gain_margin_db=0.0, min_phase_margin_deg=0.0)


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


def sweep(base: DesignInputs, objectives: Iterable[str] = OBJECTIVES, q_values: Sequence | None = None,
          l_values: Sequence | None = None, stage=None) -> list[dict]:
    """:func:`figures` for every objective x Q x L (None: the base design's value).

    Each row is the figures dict; a row whose design is unstable has ``stable`` False.
    """
    rows = []
    stage_cache = stage_for(base) if stage is None else stage
    for obj in objectives:
        for q in (q_values if q_values is not None else [base.q]):
            for l in (l_values if l_values is not None else [base.l]):
                rows.append(figures(base.replace(objective=obj, q=q, l=l), stage_cache))
    return rows


def pole_locus(base: DesignInputs, objective: str, q_values: Sequence, stage=None) -> np.ndarray:
    """Closed-loop poles (complex, shape (len(q_values), n_poles)) of a design as Q varies."""
    stage = stage_for(base) if stage is None else stage
    out = [closed_loop(base.replace(objective=objective, q=q), stage).poles() for q in q_values]
    return np.array([np.sort_complex(p) for p in out])


TABLE_HEADERS = ["objective", "Q 1/px2", "l", "d", "|z|max", "stable", "settle s", "OS %", "GM dB", "PM deg",
                 "d_max"]


def table_rows(rows: Sequence[dict]) -> list[list]:
    """Rows for ``microservo.cosim.output.terminal.format_table(TABLE_HEADERS, ...)`` from figures dicts."""
    out = []
    for r in rows:
        q = r["q_per_px2"] if not isinstance(r["q_per_px2"], list) else "matrix"
        l = r["l"] if not isinstance(r["l"], list) else "per dof"
        out.append([r["objective"], q, l, r["latency_frames"], round(r["spectral_radius"], 6),
                    "yes" if r["stable"] else "NO (unstable)", r["settling_time_s"], r["overshoot_pct"],
                    r["gain_margin_db"] if r["gain_margin_db"] is not None else "inf",
                    r["phase_margin_deg"] if r["phase_margin_deg"] is not None else "inf",
                    r["max_stable_latency_frames"]])
    return out


def format_table(rows: Sequence[dict]) -> str:
    """A fixed-width text table of figures rows (one line per design)."""
    return _format_table(TABLE_HEADERS, table_rows(rows))


SWEEP_KEYS = ("objective", "q_per_px2", "l", "latency_frames", "spectral_radius", "stable", "settling_time_s",
              "overshoot_pct", "gain_margin_db", "phase_margin_deg", "max_stable_latency_frames")


def sweep_table(scenario, objectives, q_factors, l_values, stage_dynamics: bool = True,
                stage_model: str = "auto") -> list[dict]:
    """:func:`figures` (the :data:`SWEEP_KEYS`) of every objective x (factor x the objective's Q) x l."""
    rows = []
    stage = None
    for name in objectives:
        base = design_from_scenario(scenario, name, stage_dynamics, stage_model)
        stage = stage_for(base) if stage is None else stage
        q0 = np.asarray(design_matrices(base).Q)
        q_values = [f * (q0[0, 0] if np.allclose(q0, q0[0, 0] * np.eye(len(q0))) else q0) for f in q_factors]
        for row in sweep(base, [name], q_values, l_values, stage):
            rows.append({k: row[k] for k in SWEEP_KEYS})
    return rows


@dataclass(frozen=True)
class Analysis:
    """What :func:`analyze` finds: ``data`` (the JSON record: the stage model
    (:meth:`StageModel.summary`), per objective the :func:`figures` and the preflight problems,
    the pole map), and for the figures ``loci`` (objective -> (q_values, poles)), ``steps``
    (objective -> predicted (t_s, x_px), stable designs only), ``first`` (the first objective's
    design inputs) and ``stage`` (the :class:`StageModel`, None for the ideal integrator)."""

    data: dict
    loci: dict
    steps: dict
    first: DesignInputs
    stage: StageModel | None = None


def analyze(scenario, objectives, q_values, stage_dynamics: bool = True, stage_model: str = "auto") -> Analysis:
    """The linear analysis of ``scenario``'s design at each objective, and its pole map over ``q_values``.

    ``stage_model`` is one of :data:`STAGE_MODELS`; the stage is modelled (identified) once for all objectives.
    """
    designs = {name: design_from_scenario(scenario, name, stage_dynamics, stage_model) for name in objectives}
    stage = stage_for(next(iter(designs.values())))
    results, loci, steps = {}, {}, {}
    for name, d in designs.items():
        results[name] = figures(d, stage)
        loci[name] = (q_values, pole_locus(d, name, q_values, stage))
        sys = closed_loop(d, stage)
        if results[name]["stable"]:
            steps[name] = step_response(sys, design_matrices(d).J, d.T_s, d.step_px, n_frames=15)
        results[name]["preflight_problems"] = problems_of(results[name])
    first = next(iter(designs.values()))
    data = {
        "tool": "microservo analyze",
        "scenario_source": getattr(scenario, "source", None),
        "seed": int(scenario.run.seed),
        "T_s": first.T_s,
        "stage_model": results[next(iter(results))]["stage_model"],
        "stage": stage.summary() if stage is not None else {"kind": "ideal", "label": stage_label(None)},
        "settling_band": SETTLING_BAND,
        "step_px": first.step_px,
        "preflight_thresholds": {"min_gain_margin_db": MIN_GAIN_MARGIN_DB,
                                 "min_phase_margin_deg": MIN_PHASE_MARGIN_DEG},
        "objectives": results,
        "pole_map": {"q_values_per_px2": list(map(float, q_values)),
                     "poles": {k: [[[float(z.real), float(z.imag)] for z in row] for row in v[1]]
                               for k, v in loci.items()}},
    }
    return Analysis(data, loci, steps, first, stage)
