"""Robustness of the visual-servo loop (eqs. 15, 17): the controller's map error, the rig's delay and jitter.

Calibration error
-----------------
The controller's Jacobian is its map (model or calibrated) through a 2x2 error ``E`` on each
feature's image motion, ``J_ctrl = (I_M kron E) J_map``
(:func:`microservo.cosim.components.map_error_matrix`: ``E = F R(theta) diag(s_x, s_y)``). The gain
``K`` of eq. 17 is built from ``J_ctrl``, the plant is the true ``J``: for one feature in pure
translation with the image-space weight the static loop gain is ``T K J = g E^-1`` (``g = T^2 q /
(T^2 q + l)``), so a rotation turns the loop's eigenvalues by ``theta`` and a scale divides them by
``s``; ``E`` with ``det E < 0`` (a reflection) or a negative scale on both axes (the sign error)
gives an eigenvalue with a negative real part: positive feedback. Errors here compose with the
design's own (``map_error``): the tested error is ``E_test E_design``.

Latency
-------
The rig's delay ``tau = d T + e/2 + readout + compute (+ jitter)`` (``e`` the exposure; its
midpoint is where the image samples a motion linear over the exposure) is ``(d + alpha) T``:
:func:`microservo.analysis.design_stage.delayed_stage` (the modified z-transform of the physical stage
model; the split hold ``G(z)((1 - alpha) + alpha z^-1)`` for an identified stage, exact for the
ideal integrator). Jitter: the worst case is the largest delay of its range (the LTI loop at
``delay_s + jitter_s``, what :func:`microservo.analysis.prediction.figures` analyses), and
:func:`jitter_monte_carlo` simulates the time-varying loop with seeded per-frame delays drawn as
the master draws them (:func:`microservo.cosim.loop.master.jitter_draws`): each frame's command
held from its own instant, propagated exactly through the continuous physical model (matrix
exponentials of each piece) or by the split hold of a discrete one.

Maps, margins and settling here use the closed-loop poles and a numpy simulation of the
predicted step (the response of feature 1's x to a step on every feature's x, the 2 % band of
``control.step_info``: the first frame after the last one outside the band).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np
from scipy.linalg import expm

from microservo.analysis import models, stage_model
from microservo.analysis.design import DesignInputs, design_from_scenario, design_matrices
from microservo.analysis.design_stage import StageModel, delayed_stage, stage_for
from microservo.analysis.fmu_plant import FmuPlant
from microservo.analysis.prediction import SETTLING_BAND, STEP_HORIZON_FRAMES, figures, step_input
from microservo.analysis.preflight_check import map_reason
from microservo.analysis.tracker_noise import measured_noise_px
from microservo.controllers.deadband import apply_deadband
from microservo.cosim import components
from microservo.errors import InputError

#: Default map grids: uniform scale error (log-spaced) and rotation error (deg).
MAP_SCALES = tuple(np.round(np.geomspace(0.25, 4.0, 25), 4))
MAP_ROTATIONS_DEG = tuple(float(v) for v in np.linspace(-90.0, 90.0, 25))
#: Extra delays (frames) at which the maps are drawn: none, half a frame, one frame.
MAP_EXTRA_DELAYS = (0.0, 0.5, 1.0)
#: Bisection steps of the margins (scale: a factor 2^-30; rotation: 180 / 2^30 deg).
BISECT_STEPS = 30
#: Scale error searched for the margins: 1/MAP_ERROR_MAX .. MAP_ERROR_MAX (the scenario's bound).
SCALE_LIMIT = 100.0
#: Delay scan of :func:`max_stable_delay_s`: steps per frame and frames at most.
DELAY_SCAN_PER_FRAME = 10
DELAY_SCAN_FRAMES = 30
#: Draws of the run's prediction with the tracker's measured noise (:func:`predicted_status`'s ``noise_draws``):
#: a run whose settling is one more draw of the same spread falls outside the range of ``N`` draws with
#: probability ``2 / (N + 1)``; odd, so that the median is one draw's.
RUN_NOISE_DRAWS = 21
#: Monte-Carlo jitter runs and their seed.
MC_SAMPLES = 200
MC_SEED = 1


def with_error(design: DesignInputs, E) -> DesignInputs:
    """``design`` with the map error ``E`` composed on its own: ``E @ design.map_error``."""
    E = np.asarray(E, dtype=float)
    own = np.eye(2) if design.map_error is None else np.asarray(design.map_error, dtype=float)
    return design.replace(map_error=E @ own)


def error_matrix(scale: float = 1.0, rotation_deg: float = 0.0, flip: str = "none") -> np.ndarray:
    """A uniform scale, rotation and flip as :func:`microservo.cosim.components.map_error_matrix`."""
    return components.map_error_matrix((scale, scale), math.radians(rotation_deg), flip)


@dataclass(frozen=True)
class Loop:
    """One design's loop parts computed once: the stage with the design's delay and whole frames,
    the true J, the step input and the period (a map then only rebuilds K)."""

    design: DesignInputs
    stage: object
    frames: int
    J: np.ndarray

    @classmethod
    def of(cls, design: DesignInputs, stage=None, extra_delay_s: float = 0.0) -> "Loop":
        stage = stage_for(design) if stage is None else stage
        T = design.T_s
        tau = design.latency_frames * T + design.delay_s + design.jitter_s + extra_delay_s
        st, d = delayed_stage(design, stage, tau) if tau > 0 else (stage, 0)
        return cls(design, st, d, design_matrices(design).J)

    def system(self, E=None) -> control.StateSpace:
        """The closed loop with the map error ``E`` (None: the design's own) composed on the design's."""
        des = self.design if E is None else with_error(self.design, E)
        K = design_matrices(des).K
        return models.servo_loop(self.J, K, self.design.T_s, self.stage, self.frames)

    def radius(self, E=None) -> float:
        """Spectral radius of :meth:`system`."""
        return float(np.max(np.abs(self.system(E).poles()), initial=0.0))

    def settling_s(self, E=None, horizon: int = STEP_HORIZON_FRAMES) -> float | None:
        """Predicted settling time (s) of :meth:`system`'s step (module docstring); None if unstable or unsettled."""
        sys = self.system(E)
        if np.max(np.abs(sys.poles()), initial=0.0) >= 1.0:
            return None
        return step_settling(sys, self.J, self.design.T_s, horizon)[0]


def step_settling(sys: control.StateSpace, J: np.ndarray, T: float, horizon: int = STEP_HORIZON_FRAMES,
                  band: float = SETTLING_BAND) -> tuple[float | None, float]:
    """``(settling_s, overshoot_pct)`` of the unit step of :func:`microservo.analysis.prediction.step_input`,
    simulated with numpy (feature 1's x; the 2 % band of ``control.step_info``)."""
    r = step_input(J)
    A, B, C, D = sys.A, sys.B @ r, sys.C[0], float(sys.D[0] @ r)
    x = np.zeros(A.shape[0])
    y = np.empty(horizon + 1)
    for k in range(horizon + 1):
        y[k] = C @ x + D
        x = A @ x + B
    return settling_of(y, T, band)


def settling_of(y: np.ndarray, T: float, band: float = SETTLING_BAND, final: float = 1.0
                ) -> tuple[float | None, float]:
    """Settling time (s; None when the last 10 samples are not all in the band) and overshoot (%) of a
    response ``y`` at the frame times ``k T`` to a step of ``final``."""
    out = np.nonzero(np.abs(y / final - 1.0) >= band)[0]
    if out.size and out[-1] >= len(y) - 10:
        ts = None
    else:
        ts = 0.0 if out.size == 0 else float((out[-1] + 1) * T)
    over = max(0.0, (float(np.max(y)) - final) / abs(final) * 100.0)
    return ts, (over if over > 1e-9 else 0.0)


def _bisect(stable_at, lo: float, hi: float, steps: int = BISECT_STEPS) -> float:
    """The boundary between ``lo`` (stable) and ``hi`` (unstable) of a one-parameter family."""
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable_at(mid) else (lo, mid)
    return lo


def robust_margins(design: DesignInputs, stage=None) -> dict:
    """The map error and delay a design tolerates (stability), with its delay as designed.

    ``max_rotation_deg``: every rotation error in ``[-that, that]`` is stable (scale 1);
    ``scale_min``/``scale_max``: the uniform scale errors between are stable (no rotation; None
    beyond ``SCALE_LIMIT``: stable at every scale the scenario allows); ``max_extra_delay_s``: the
    largest delay on top of the design's own for which the loop is stable (:func:`max_stable_delay_s`);
    ``flips``: each mirror's spectral radius and reason. A design unstable as it stands has all None.
    """
    loop = Loop.of(design, stage)
    nominal = loop.radius(np.eye(2))
    out = {"nominal_spectral_radius": nominal, "stable": nominal < 1.0}
    if nominal >= 1.0:
        out.update({"max_rotation_deg": None, "scale_min": None, "scale_max": None, "max_extra_delay_s": None,
                    "max_extra_delay_frames": None})
    else:
        def rot_ok(sign):
            return lambda a: loop.radius(error_matrix(1.0, sign * a)) < 1.0
        rot = [180.0 if rot_ok(s)(180.0) else _bisect(rot_ok(s), 0.0, 180.0) for s in (1.0, -1.0)]

        def scale_ok(log_s):
            return loop.radius(error_matrix(math.exp(log_s))) < 1.0
        lim = math.log(SCALE_LIMIT)
        lo = None if scale_ok(-lim) else math.exp(_bisect(scale_ok, 0.0, -lim))
        hi = None if scale_ok(lim) else math.exp(_bisect(scale_ok, 0.0, lim))
        extra = max_stable_delay_s(design, stage)
        out.update({"max_rotation_deg": min(rot), "scale_min": lo, "scale_max": hi, "max_extra_delay_s": extra,
                    "max_extra_delay_frames": None if extra is None else extra / design.T_s})
    flips = {}
    for flip in ("horizontal", "vertical"):
        des = with_error(design, error_matrix(1.0, 0.0, flip))
        rho = Loop.of(des, loop_stage(design, stage)).radius()
        flips[flip] = {"spectral_radius": rho, "stable": rho < 1.0,
                       "reason": None if rho < 1.0 else map_reason(des)}
    out["flips"] = flips
    return out


def loop_stage(design, stage):
    """The undelayed stage of a design (``stage`` itself when given)."""
    return stage_for(design) if stage is None else stage


def max_stable_delay_s(design: DesignInputs, stage=None, limit_frames: int = DELAY_SCAN_FRAMES) -> float | None:
    """The largest extra delay (s) on top of the design's own such that every delay up to it is stable.

    Scanned in steps of ``T / DELAY_SCAN_PER_FRAME`` up to the first unstable one, then bisected;
    ``limit_frames * T`` when everything scanned is stable; None when the design is unstable as it is.
    """
    stage = loop_stage(design, stage)
    T = design.T_s

    def ok(extra):
        return Loop.of(design, stage, extra).radius() < 1.0

    if not ok(0.0):
        return None
    step = T / DELAY_SCAN_PER_FRAME
    prev = 0.0
    for i in range(1, limit_frames * DELAY_SCAN_PER_FRAME + 1):
        if not ok(i * step):
            return _bisect(ok, prev, i * step, 20)
        prev = i * step
    return prev


def calibration_map(design: DesignInputs, stage=None, scales=MAP_SCALES, rotations_deg=MAP_ROTATIONS_DEG,
                    extra_delay_frames: float = 0.0) -> dict:
    """Stability and settling over (uniform scale error, rotation error), the design's delay plus
    ``extra_delay_frames``: JSON-ready, rows = scales, columns = rotations (settling None where unstable
    or unsettled); the nominal point is scale 1, rotation 0."""
    loop = Loop.of(design, loop_stage(design, stage), extra_delay_frames * design.T_s)
    rho = np.empty((len(scales), len(rotations_deg)))
    settle = []
    for i, s in enumerate(scales):
        row = []
        for j, a in enumerate(rotations_deg):
            sys = loop.system(error_matrix(float(s), float(a)))
            rho[i, j] = float(np.max(np.abs(sys.poles()), initial=0.0))
            row.append(step_settling(sys, loop.J, design.T_s)[0] if rho[i, j] < 1.0 else None)
        settle.append(row)
    return {"objective": design.objective, "extra_delay_frames": float(extra_delay_frames),
            "delay_frames": design.latency_frames + (design.delay_s + design.jitter_s) / design.T_s
            + float(extra_delay_frames),
            "scales": [float(s) for s in scales], "rotations_deg": [float(a) for a in rotations_deg],
            "spectral_radius": rho.tolist(), "stable": (rho < 1.0).tolist(), "settling_time_s": settle}


def latency_curve(design: DesignInputs, stage=None, frames: float = 3.0, per_frame: int = 10) -> dict:
    """Spectral radius and predicted settling as the extra delay grows from 0 to ``frames`` (fractional frames)."""
    stage = loop_stage(design, stage)
    delays = np.linspace(0.0, frames, int(round(frames * per_frame)) + 1)
    rho, settle = [], []
    for x in delays:
        loop = Loop.of(design, stage, float(x) * design.T_s)
        sys = loop.system()
        r = float(np.max(np.abs(sys.poles()), initial=0.0))
        rho.append(r)
        settle.append(step_settling(sys, loop.J, design.T_s)[0] if r < 1.0 else None)
    return {"objective": design.objective, "extra_delay_frames": delays.tolist(), "spectral_radius": rho,
            "settling_time_s": settle}


# --- jitter: the time-varying loop ------------------------------------------------------------------------

class _AxisPropagator:
    """One axis's stage over a period with its command changing inside it (module docstring)."""

    def __init__(self, design: DesignInputs, stage, axis: int):
        T = design.T_s
        self.T = T
        self.physical = isinstance(stage, StageModel) and stage.kind == "physical"
        if self.physical:
            params = stage_model.fmu_parameters(design.stage_params)
            c = stage_model.continuous_stage(params, stage.dofs[axis])
            self.A, self.B, self.C = c.A, c.B[:, 0], c.C[0]
            self.tick = stage_model.INPUT_DELAY_TICKS / params["pid_rate_hz"]
            ax = stage_model.axis_model(params, stage.dofs[axis])
            self.v_max, self.a_max = ax.v_max, ax.a_max  # the set-point's clamp and slew (the FMU's jog)
            self._cache: dict = {}
        else:
            g = models.ideal_stage(T) if stage is None else control.ss(stage[axis])
            self.A, self.B, self.C, self.D = g.A, g.B[:, 0], g.C[0], float(g.D[0, 0])
            self.tick = 0.0

    def start(self) -> np.ndarray:
        self.v_sp = 0.0  # the set-point's velocity, slewing towards the command
        return np.zeros(self.A.shape[0])

    def _phi(self, h: float):
        key = round(h, 12)
        if key not in self._cache:
            n = self.A.shape[0]
            M = np.zeros((n + 1, n + 1))
            M[:n, :n], M[:n, n] = self.A * h, self.B * h
            E = expm(M)
            self._cache[key] = (E[:n, :n], E[:n, n])
        return self._cache[key]

    def period(self, x: np.ndarray, pieces) -> np.ndarray:
        """Advance over one period: ``pieces`` = [(duration_s, u), ...] summing to T."""
        if self.physical:
            for h, u in pieces:
                x = self._slewed(x, h, u)
            return x
        u_eff = sum(h * u for h, u in pieces) / self.T
        return self.A @ x + self.B * u_eff

    def _slewed(self, x: np.ndarray, h: float, u: float, ramp_pieces: int = 4) -> np.ndarray:
        """``h`` s of the command ``u``: the set-point's velocity clamped to ``v_max`` and slewed towards it at
        ``a_max`` (the FMU's jog; a ramp integrated as ``ramp_pieces`` constant pieces at their midpoints),
        then held."""
        target = min(max(float(u), -self.v_max), self.v_max) if math.isfinite(self.v_max) and self.v_max > 0 else u
        if self.a_max > 0 and math.isfinite(self.a_max) and self.v_sp != target and h > 0:
            dv = target - self.v_sp
            t_r = min(h, abs(dv) / self.a_max)
            step = math.copysign(self.a_max, dv)
            dt = t_r / ramp_pieces
            Phi, Gam = self._phi(dt)
            for j in range(ramp_pieces):
                x = Phi @ x + Gam * (self.v_sp + step * dt * (j + 0.5))
            self.v_sp = target if t_r < h or abs(self.v_sp + step * t_r - target) < 1e-15 else self.v_sp + step * t_r
            h -= t_r
        else:
            self.v_sp = target
        if h > 0:
            Phi, Gam = self._phi(h)
            x = Phi @ x + Gam * self.v_sp
        return x

    def output(self, x: np.ndarray, u_now: float) -> float:
        return float(self.C @ x) + (0.0 if self.physical else self.D * u_now)


def simulate_delays(design: DesignInputs, stage, delays_s, horizon: int = STEP_HORIZON_FRAMES,
                    step_px: float = 1.0) -> np.ndarray:
    """Feature 1's x (px) at the frame times of the step response with the command of frame k taking
    effect ``delays_s[k]`` after the frame (s, including whole frames), the loop of :func:`models.servo_loop`
    otherwise (no deadband, no limits); :func:`simulate_step` with the step along x."""
    return simulate_step(design, stage, delays_s, horizon, (step_px, 0.0))["x_px"]


def simulate_step(design: DesignInputs, stage, delays_s, horizon: int, step_vec_px, deadband_px: float = 0.0,
                  deadband_mode: str = "set", plant: FmuPlant | None = None, noise_px: float = 0.0,
                  rng: np.random.Generator | None = None) -> dict:
    """The step of ``step_vec_px`` (px, (2,), every feature) under per-frame delays ``delays_s`` (s).

    Returns ``x_px`` (feature 1's x at the frame times), ``error_px`` (the largest feature error
    ``|x - x_D|`` per frame), ``mean_error_px`` (the features' mean error, (K, 2): what
    :func:`microservo.cosim.metrics.step_metrics` reads), ``progress`` (that error along the step as a
    fraction of it, ``1 + e.d / S``) and ``prediction_error_px``: per frame, how far the tracker's prediction
    (the master's: the last position plus the controller's map of the commanded displacement,
    ``J_ctrl int u dt``) is from where the features are a frame later, per axis (the tracker searches
    ``search_radius_px`` per axis around it), the largest over the features and axes.

    The plant: ``plant``, the stage FMU itself (:class:`microservo.analysis.fmu_plant.FmuPlant`, the
    command timing, limits and nonlinearities of the co-simulation's stage; the law's velocity limit
    applied as the master applies it); otherwise per axis the linear model ``stage``. With the physical
    model each axis's set-point velocity is clamped to the FMU's ``v_max`` and slews towards the command
    at its ``a_max`` (the jog the FMU runs; a step of ``dv`` lags by ``dv^2 / (2 a_max)``, five pixels at
    20X), which the linear model of :mod:`microservo.analysis.stage_model` leaves out.
    ``deadband_px`` > 0 applies the controller's deadband to the error as the master does
    (:func:`microservo.controllers.deadband.apply_deadband`, ``deadband_mode``): inside it the command is
    zero, which ends the ringing of an aggressive loop at its first entry.

    ``noise_px`` > 0: the tracker measures each feature's position with an error drawn per frame, feature and
    axis from ``N(0, noise_px^2)`` (``rng``); the law, the deadband and ``mean_error_px``/``progress`` read the
    measured positions, as the run's own metrics read its measured error (``x_px``, ``error_px`` and the
    prediction error stay the true features').
    """
    if noise_px > 0 and rng is None:
        raise InputError(f"noise_px = {noise_px!r}: a seeded rng is required for the tracker's noise")
    mats = design_matrices(design)
    J, K, T, Jc = mats.J, mats.K, design.T_s, mats.J_ctrl
    n = J.shape[1]
    axes = [] if plant is not None else [_AxisPropagator(design, stage, i) for i in range(n)]
    xs = [a.start() for a in axes]
    r = np.tile(np.asarray(step_vec_px, dtype=float), J.shape[0] // 2)
    u_now = np.zeros(n)
    pending: list = []
    y, err, pred = np.empty(horizon + 1), np.empty(horizon + 1), np.zeros(horizon + 1)
    prog, mean_err = np.empty(horizon + 1), np.empty((horizon + 1, 2))
    size = float(np.hypot(*np.asarray(step_vec_px, dtype=float)))
    direction = np.asarray(step_vec_px, dtype=float) / max(size, 1e-300)
    tick = 0.0 if plant is not None else axes[0].tick  # the FMU's PID sees a command at its own next tick
    predicted = None
    for k in range(horizon + 1):
        if plant is not None:
            p = plant.positions()
        else:
            p = np.array([a.output(x, u_now[i]) for i, (a, x) in enumerate(zip(axes, xs))])
        feat = J @ p
        if not np.all(np.isfinite(feat)) or np.max(np.abs(feat)) > 1e9:
            y[k:], err[k:], pred[k:], prog[k:], mean_err[k:] = np.inf, np.inf, np.inf, np.inf, np.inf
            break
        y[k] = feat[0]
        e = (feat - r).reshape(-1, 2)
        err[k] = float(np.max(np.hypot(e[:, 0], e[:, 1])))
        if noise_px > 0:
            e = e + rng.normal(0.0, noise_px, e.shape)
        mean_err[k] = e.mean(axis=0)
        prog[k] = 1.0 + float(mean_err[k] @ direction) / max(size, 1e-300)
        if predicted is not None:
            miss = (feat - predicted).reshape(-1, 2)
            pred[k] = float(np.max(np.abs(miss)))  # per axis: the tracker searches a square around its prediction
        u = -K @ (apply_deadband(e, deadband_px, deadband_mode).ravel() if deadband_px > 0 else e.ravel())
        if plant is not None:
            u = plant.limit(u)
        pending.append((k * T + float(delays_s[k]) + tick, u))
        t0 = k * T
        changes, u_start = [], u_now
        while pending and pending[0][0] < t0 + T * (1.0 - 1e-12):
            te, un = pending.pop(0)
            changes.append((max(0.0, te - t0), un))
        pieces, t, cur = [], 0.0, u_start
        for off, un in changes:
            pieces.append((off - t, cur))
            t, cur = off, un
        pieces.append((T - t, cur))
        moved = sum(h * uu for h, uu in pieces)  # the commanded displacement over the period (ticks aside)
        predicted = feat + Jc @ moved
        if plant is not None:
            plant.advance(T, u_start, changes)
        for i, a in enumerate(axes):
            xs[i] = a.period(xs[i], [(h, uu[i]) for h, uu in pieces])
        u_now = cur
    return {"x_px": y, "error_px": err, "prediction_error_px": pred, "progress": prog, "mean_error_px": mean_err}


def simulate_plant(design: DesignInputs, stage, delays_s, horizon: int, step_vec_px, deadband_px: float = 0.0,
                   deadband_mode: str = "set", noise_px: float = 0.0, rng: np.random.Generator | None = None) -> dict:
    """:func:`simulate_step` on the plant the co-simulation steps: the design's stage FMU
    (:class:`~microservo.analysis.fmu_plant.FmuPlant`) when ``stage`` is a model of it (physical or
    identified), else the linear ``stage`` (an ideal integrator, or systems given by hand); ``noise_px``,
    ``rng``: the tracker's measurement noise (:func:`simulate_step`)."""
    if not isinstance(stage, StageModel):
        return simulate_step(design, stage, delays_s, horizon, step_vec_px, deadband_px, deadband_mode,
                             noise_px=noise_px, rng=rng)
    with FmuPlant(design) as plant:
        return simulate_step(design, stage, delays_s, horizon, step_vec_px, deadband_px, deadband_mode, plant,
                             noise_px, rng)


def capture(design: DesignInputs, stage=None, step_vec_px=(50.0, 0.0), search_radius_px: float = 8.0,
            reach_px: float = 0.0, frames: int = 60) -> dict:
    """The capture verdict of a step, apart from stability: whether the tracker keeps the features.

    Per frame, how far the tracker's prediction misses the features (:func:`simulate_step`'s
    ``prediction_error_px``, the rig's worst-case delay): ``"tracked"`` when every miss stays within
    ``search_radius_px``; ``"reacquired"`` when some go beyond it but stay within ``reach_px`` (the
    wider search of ``features.reach_px``: ``wide_search_frames`` lists them); ``"lost"`` at
    ``lost_frame``, the first frame whose miss passes the reach (the search radius with ``reach_px`` 0).
    An unstable loop's growing error counts as a miss like any other."""
    stage = loop_stage(design, stage)
    T = design.T_s
    delays = np.full(frames + 1, design.latency_frames * T + design.delay_s + design.jitter_s)
    miss = simulate_plant(design, stage, delays, frames, step_vec_px)["prediction_error_px"]
    limit = max(float(search_radius_px), float(reach_px))
    lost = np.nonzero(~(miss <= limit))[0]
    lost_frame = int(lost[0]) if lost.size else None
    wide = [int(k) for k in np.nonzero(miss > search_radius_px)[0] if lost_frame is None or k < lost_frame]
    verdict = "lost" if lost_frame is not None else ("reacquired" if wide else "tracked")
    finite = miss[np.isfinite(miss)]
    return {"verdict": verdict, "lost_frame": lost_frame, "wide_search_frames": wide,
            "max_prediction_error_px": float(finite.max()) if finite.size else None,
            "first_prediction_error_px": float(miss[1]) if len(miss) > 1 and np.isfinite(miss[1]) else None,
            "search_radius_px": float(search_radius_px), "reach_px": float(reach_px)}


def capture_sentence(c: dict, objective: str) -> str | None:
    """The capture verdict as a warning naming the keys to change, or None when the features are tracked."""
    if c["verdict"] == "tracked":
        return None
    if c["verdict"] == "reacquired":
        frames = ", ".join(map(str, c["wide_search_frames"][:6])) + (" ..." if len(c["wide_search_frames"]) > 6 else "")
        return (f"{objective}: the tracker's prediction misses by up to {c['max_prediction_error_px']:.1f} px, beyond "
                f"features.search_radius_px = {c['search_radius_px']:g}; the features are found again within "
                f"features.reach_px = {c['reach_px']:g} (the wider search, at frame(s) {frames})")
    return (f"{objective}: features will be lost at frame {c['lost_frame']}: the tracker's prediction misses by more "
            f"than {max(c['search_radius_px'], c['reach_px']):g} px (features.search_radius_px = "
            f"{c['search_radius_px']:g}, features.reach_px = {c['reach_px']:g}); raise features.reach_px, or correct "
            "the controller's map (controller.jacobian = \"calibrated\", controller.map_*), or lower the gain "
            "(controller.q)")


def predicted_status(design: DesignInputs, stage=None, step_vec_px=(50.0, 0.0), search_radius_px: float = 8.0,
                     diverge_px: float = 200.0, frames: int = 60, seed: int | None = None,
                     deadband_px: float = 0.0, deadband_mode: str = "set", noise_px: float = 0.0,
                     noise_draws: int = 0) -> dict:
    """What the analysis predicts a run of ``frames`` frames ends as: "ok", "diverged" or "lost".

    The loop is :func:`simulate_plant`'s (the stage FMU with an ideal camera and tracker when ``stage``
    models it, the linear ``stage`` otherwise), with the controller's deadband (``deadband_px``,
    ``deadband_mode``); the tracker's noise in draws of their own (below).

    The delays: with ``seed`` None the worst case, constant (``delay_s + jitter_s``); with a seed the
    per-frame draws of the master's run with that seed (:func:`microservo.cosim.loop.master.jitter_draws`).
    A run is "lost" when the tracker's prediction misses by more than ``search_radius_px`` (give the larger
    of the search radius and ``features.reach_px``: a miss within the reach is searched again) before the
    error passes ``diverge_px`` ("diverged"), as a run reports whichever comes first; with a seed the
    simulated loop decides, without one the LTI loop's poles (an unstable loop is "diverged" or "lost",
    a stable one "ok" unless the tracker misses). ``settling_time_s``: the simulated step's as the run
    reports its own (:func:`microservo.cosim.metrics.step_metrics`: the band ``max(2 %, deadband_px)``, settled
    when the last frame is in it), None when it is not.

    ``noise_draws`` > 0 with ``noise_px`` > 0: the same loop again that many times with the tracker's
    measurement noise (:func:`simulate_step`'s ``noise_px``; draw ``i`` seeded by ``[seed or 0, i]``):
    ``noise`` holds each draw's settling time (None: not settled, or the draw lost or diverged), the fraction
    that settles, the range ``[min, max]`` of those that do, the median of all (:func:`noise_spread`) and the
    draws' ``seed``;
    ``settling_time_s`` is then that median and ``ideal_settling_s`` the ideal tracker's. Where the loop comes
    to rest at the edge of the settling band (a deadband as wide as the band, stick-slip of a count or two) a
    sub-pixel difference decides when it settles: a run's settling lies anywhere in the range, and the ideal
    tracker's, the one loop without any noise, need not be typical of it.
    """
    from microservo.cosim.loop.master import jitter_draws

    stage = loop_stage(design, stage)
    T = design.T_s
    base = design.latency_frames * T + design.delay_s
    if seed is None:
        delays = np.full(frames + 1, base + design.jitter_s)
    else:
        delays = base + jitter_draws(_timing(design), frames + 1, seed)
    sim = simulate_plant(design, stage, delays, frames, step_vec_px, deadband_px, deadband_mode)
    miss = sim["prediction_error_px"]
    k_lost = np.nonzero(miss > search_radius_px)[0]
    k_div = np.nonzero(sim["error_px"] > diverge_px)[0]
    first_fail = min([k for k in (k_lost[:1].tolist() + k_div[:1].tolist())], default=None)
    if seed is None:
        rho = Loop.of(design, stage).radius()
        unstable = rho >= 1.0
    else:
        rho = None
        tail = sim["error_px"][-10:]
        unstable = bool(k_div.size or not np.all(np.isfinite(tail)) or tail.max() > 2.0 * sim["error_px"][0])
    if first_fail is not None:
        status = "lost" if k_lost.size and (not k_div.size or k_lost[0] <= k_div[0]) else "diverged"
    else:
        status = "diverged" if unstable else "ok"
    ts = None
    if status == "ok":  # the run's own figure: settled when its last frame is in the band
        ts = _settled_s(sim, T, step_vec_px, deadband_px)
    out = {"status": status, "spectral_radius": rho, "max_prediction_error_px": float(np.max(miss)),
           "settling_time_s": ts, "unstable": bool(unstable)}
    if noise_draws > 0 and noise_px > 0:
        draws = []
        for i in range(int(noise_draws)):
            rng = np.random.default_rng([0 if seed is None else int(seed), i])
            s = simulate_plant(design, stage, delays, frames, step_vec_px, deadband_px, deadband_mode, noise_px, rng)
            fine = not (np.any(s["prediction_error_px"] > search_radius_px) or np.any(s["error_px"] > diverge_px))
            draws.append(_settled_s(s, T, step_vec_px, deadband_px) if fine else None)
        out["noise"] = {**noise_spread(draws, noise_px), "seed": 0 if seed is None else int(seed)}
        out["ideal_settling_s"] = ts
        if status == "ok":
            out["settling_time_s"] = out["noise"]["settling_median_s"]
    return out


def _settled_s(sim: dict, T: float, step_vec_px, deadband_px: float) -> float | None:
    """A simulated step's settling time as a run reports its own (:func:`microservo.cosim.metrics.step_metrics`
    on the measured mean error), None when its last frame is outside the band."""
    from microservo.cosim.metrics import step_metrics

    n = len(sim["mean_error_px"])
    m = step_metrics(np.arange(n) * T, sim["mean_error_px"], step_vec_px, deadband_px)
    return m.settling_time_s if m.settled else None


def noise_spread(draws, noise_px: float) -> dict:
    """The settling times of the noisy draws (s, None = not settled): ``draws``, ``settled_fraction``,
    ``settling_range_s`` = ``[min, max]`` of those that settle (None when none does) and ``settling_median_s``,
    the median of all with a draw that does not settle ranked last (the lower of the middle two for an even
    count: always one draw's time; None when that draw does not settle)."""
    done = sorted(float(d) for d in draws if d is not None)
    mid = (len(draws) - 1) // 2
    return {"noise_px": float(noise_px), "draws": len(draws), "settling_time_s": list(draws),
            "settled_fraction": len(done) / max(1, len(draws)),
            "settling_range_s": [done[0], done[-1]] if done else None,
            "settling_median_s": done[mid] if mid < len(done) else None}


def jitter_monte_carlo(design: DesignInputs, stage=None, samples: int = MC_SAMPLES, seed: int = MC_SEED,
                       horizon: int = STEP_HORIZON_FRAMES) -> dict:
    """Settling percentiles of the step under the design's jitter, ``samples`` seeded draws.

    Run ``i`` draws its delays as the master draws those of a run with seed ``seed + i``
    (:func:`microservo.cosim.loop.master.jitter_draws`), so a co-simulation with that seed meets the
    same delays. The plant is the linear ``stage`` (:func:`simulate_delays`): many draws, each cheap; the run
    predictions of :func:`predicted_status` step the stage FMU. Returns the settling times (s, None = unsettled
    or diverged), their 50/95th
    percentiles and maximum over the runs that settle, the fraction that settle, and the worst case
    (the LTI loop at the largest delay).
    """
    from microservo.cosim.loop.master import jitter_draws  # the master's own draws

    if samples < 1:
        raise InputError(f"samples = {samples!r}: must be >= 1")
    stage = loop_stage(design, stage)
    timing = _timing(design)
    T = design.T_s
    base = design.latency_frames * T + design.delay_s
    settle = []
    for i in range(samples):
        delays = base + jitter_draws(timing, horizon + 1, seed + i)
        y = simulate_delays(design, stage, delays, horizon)
        ok = bool(np.all(np.isfinite(y)) and np.max(np.abs(y)) < 1e6)
        settle.append(settling_of(y, T)[0] if ok else None)
    done = np.array([s for s in settle if s is not None])
    worst = Loop.of(design, stage)
    return {"objective": design.objective, "samples": samples, "seeds": [seed, seed + samples - 1],
            "jitter_s": design.jitter_s, "distribution": design.jitter_distribution,
            "delay_s": design.delay_s, "settling_time_s": settle,
            "settled_fraction": float(len(done) / samples),
            "p50_s": float(np.percentile(done, 50)) if len(done) else None,
            "p95_s": float(np.percentile(done, 95)) if len(done) else None,
            "max_s": float(done.max()) if len(done) else None,
            "worst_case": {"delay_s": design.delay_s + design.jitter_s, "spectral_radius": worst.radius(),
                           "settling_time_s": worst.settling_s()},
            "no_jitter": {"settling_time_s": Loop.of(design.replace(jitter_s=0.0), stage).settling_s()}}


@dataclass(frozen=True)
class _Timing:
    jitter_s: float
    jitter_distribution: str
    late_probability: float


def _timing(design: DesignInputs) -> _Timing:
    return _Timing(design.jitter_s, design.jitter_distribution, design.late_probability)


def robustness(scenario, objectives, stage_dynamics: bool = True, stage_model_choice: str = "auto",
               maps: bool = False, monte_carlo: int = 0, scales=MAP_SCALES, rotations_deg=MAP_ROTATIONS_DEG,
               noise_draws: int = RUN_NOISE_DRAWS) -> dict:
    """Per objective: the robust margins (:func:`robust_margins`), the figures (disk margins included), the
    capture verdict of the scenario's step (:func:`capture`: stability and capture are separate verdicts), what
    the scenario's run ends as and its settling time (``run``, :func:`predicted_status` with the run's seed,
    length and deadband, on the stage FMU; with ``noise_draws`` > 0 its ``noise``: the settling range of that
    many draws with the tracker's noise measured on the scenario's frames at that objective,
    :func:`microservo.analysis.tracker_noise.measured_noise_px`);
    with ``maps`` the calibration maps at :data:`MAP_EXTRA_DELAYS` and the latency curve; with
    ``monte_carlo`` > 0 and jitter in the scenario, :func:`jitter_monte_carlo` of that many runs."""
    out = {}
    stage = None
    for name in objectives:
        d = design_from_scenario(scenario, name, stage_dynamics, stage_model_choice)
        stage = stage_for(d) if stage is None else stage
        f = figures(d, stage)
        entry = {"figures": {k: f[k] for k in ("stable", "spectral_radius", "settling_time_s", "overshoot_pct",
                                               "gain_margin_db", "phase_margin_deg", "disk_margin",
                                               "margins_per_axis", "rig_delay_s", "delay_frames", "map_error")},
                 "margins": robust_margins(d, stage)}
        f_sec = scenario.features
        ang = math.radians(scenario.step.direction_deg)
        step_vec = (scenario.step.px * math.cos(ang), scenario.step.px * math.sin(ang))
        entry["capture"] = capture(d, stage, step_vec, f_sec.search_radius_px, f_sec.reach_px)
        noise = 0.0
        if noise_draws > 0:
            at = scenario if name == scenario.optics.objective else scenario.replace(optics__objective=name)
            noise = measured_noise_px(at)
            noise = noise if math.isfinite(noise) else 0.0
        entry["run"] = predicted_status(d, stage, step_vec, max(f_sec.search_radius_px, f_sec.reach_px),
                                        scenario.controller.diverge_px,
                                        int(round(scenario.run.duration_s * scenario.run.frame_rate_hz)),
                                        scenario.run.seed, scenario.controller.deadband_px,
                                        scenario.controller.deadband_mode, noise, noise_draws)
        if maps:
            entry["maps"] = [calibration_map(d, stage, scales, rotations_deg, extra_delay_frames=x)
                             for x in MAP_EXTRA_DELAYS]
            entry["latency"] = latency_curve(d, stage)
        if monte_carlo and d.jitter_s > 0:
            entry["jitter"] = jitter_monte_carlo(d, stage, monte_carlo)
        out[name] = entry
    return out


MARGIN_HEADERS = ["objective", "stable", "GM dB", "PM deg", "disk α", "disk GM dB", "disk PM deg",
                  "max rot. err deg", "scale min", "scale max", "extra delay ms", "flip", "capture", "run settle s",
                  "run settle range s"]


def margin_rows(rob: dict) -> list[list]:
    """Rows of :data:`MARGIN_HEADERS` from :func:`robustness` (per axis the smallest disk margin)."""
    rows = []
    for name, e in rob.items():
        f, m = e["figures"], e["margins"]
        axis = min(f["margins_per_axis"].values(), key=lambda a: a["disk_margin"] if a["disk_margin"] is not None
                   else math.inf)
        ms = m.get("max_extra_delay_s")
        flips = ", ".join(k for k, v in m["flips"].items() if not v["stable"]) or "stable"
        rows.append([name, "yes" if f["stable"] else "NO", _r(f["gain_margin_db"]), _r(f["phase_margin_deg"]),
                     _r(axis["disk_margin"], 3), _r(axis["disk_gain_margin_db"]), _r(axis["disk_phase_margin_deg"]),
                     _r(m["max_rotation_deg"]), _r(m["scale_min"], 3), "inf" if m["stable"] and m["scale_max"] is None
                     else _r(m["scale_max"], 3), None if ms is None else round(ms * 1e3, 2),
                     f"unstable ({flips})" if flips != "stable" else "stable", _capture_cell(e.get("capture")),
                     _run_cell(e.get("run")), _range_cell(e.get("run"))])
    return rows


def _capture_cell(c: dict | None) -> str | None:
    if c is None:
        return None
    if c["verdict"] == "lost":
        return f"lost at frame {c['lost_frame']}"
    return c["verdict"] + (f" (miss {c['max_prediction_error_px']:.1f} px)" if c["verdict"] == "reacquired" else "")


def _run_cell(p: dict | None) -> str | float | None:
    if p is None:
        return None
    if p["status"] != "ok":
        return p["status"]
    return "not settled" if p["settling_time_s"] is None else round(p["settling_time_s"], 4)


def _range_cell(p: dict | None) -> str | None:
    """The noisy draws' settling range, ``"lo..hi"`` (s), with the fraction that settles when some do not."""
    if p is None or p["status"] != "ok" or not p.get("noise"):
        return None
    n = p["noise"]
    if n["settling_range_s"] is None:
        return "not settled"
    lo, hi = n["settling_range_s"]
    cell = f"{lo:.4g}" if lo == hi else f"{lo:.4g}..{hi:.4g}"
    return cell if n["settled_fraction"] == 1.0 else f"{cell} ({n['settled_fraction']:.0%} settle)"


def _r(v, digits: int = 2):
    return None if v is None else round(float(v), digits)
