"""The predicted closed loop of a design (eq. 15 closed by eq. 17) and its figures: poles, damping, step, margins."""
from __future__ import annotations

import math

import control
import numpy as np

from microservo.analysis import models
from microservo.analysis.design import DesignInputs, design_matrices
from microservo.analysis.design_stage import delayed_stage, stage_for, stage_label

#: Settling band of control.step_info (2 %).
SETTLING_BAND = 0.02
#: Largest latency (frames) that max_stable_latency_frames searches.
LATENCY_SEARCH_FRAMES = 30
#: Horizon of the predicted step (frames); a response not settled by then has no settling time.
STEP_HORIZON_FRAMES = 300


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

    ``stage``: as :func:`models.servo_loop` takes it (a
    :class:`~microservo.analysis.design_stage.StageModel`, per-axis models, or None for
    :func:`stage_for` of the design). Keys: objective, q, l, latency_frames, stage_model (the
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
