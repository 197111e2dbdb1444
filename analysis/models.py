"""python-control models of the discretized visual-servo loop (eqs. 15 and 17).

All systems are discrete with sampling time ``T`` (the vision period, s). Signals
and units:

* ``u`` -- stage velocity command, m/s (or rad/s for THETA), one entry per controlled
  degree of freedom (``n`` of them);
* ``p`` -- stage true pose deviation, m (rad), ``n`` entries;
* ``x`` -- measured feature positions, px, ``2M`` entries (``x_1, y_1, ..., x_M, y_M``);
* ``J`` -- stage Jacobian, shape ``(2M, n)``, px/m (px per (m/s) of velocity);
* ``K`` -- eq. (17) gain, shape ``(n, 2M)``, m/s per px: ``u(k) = -K (x(k) - x_D(k+1))``.

Loop timing (the master implements exactly this): at frame ``k`` the camera images the
true pose, the controller computes ``u(k)`` and the stage's velocity input over
``[kT, (k+1)T]`` is ``u(k - d)`` with ``d = latency_frames``. With an ideal stage and
``d = 0`` this is eq. (15), ``x(k+1) = x(k) + T J u(k)``.

The state of the closed loop is the stage state (the pose itself for the ideal stage),
plus ``d n`` delay-line states, so the realisation is minimal: its poles are the
closed-loop poles. (A state ``x`` of dimension ``2M > n`` would add ``2M - n`` poles
at exactly ``z = 1`` for feature motions no rigid stage motion can produce.)

Examples
--------
One feature, pure translation, ``J = diag(j, -j)``: the closed loop has the pole
``p = L / (T^2 j^2 Q + L)`` on each axis.

>>> import numpy as np
>>> T, j, q, l = 1 / 30, 2.0e5, 90.0, 1.0e8
>>> J = np.diag([j, -j])
>>> K = np.linalg.solve(T**2 * J.T @ (q * J) + l * np.eye(2), T * J.T * q)
>>> sys = servo_loop(J, K, T)
>>> bool(np.allclose(sorted(sys.poles().real), 2 * [l / (T**2 * j**2 * q + l)]))
True
"""
from __future__ import annotations

import math
import warnings

import control
import numpy as np

from microservo.errors import InputError


def _check_T(T: float) -> float:
    T = float(T)
    if not np.isfinite(T) or T <= 0:
        raise InputError(f"T = {T!r} s: the vision period must be a positive finite number of seconds")
    return T


def _check_latency(latency_frames) -> int:
    if isinstance(latency_frames, bool) or int(latency_frames) != latency_frames or latency_frames < 0:
        raise InputError(f"latency_frames = {latency_frames!r}: must be a whole number of frames >= 0")
    return int(latency_frames)


def ideal_stage(T: float) -> control.StateSpace:
    """The ideal stage of eq. (15): a held velocity integrated over one period, ``T / (z - 1)``.

    Input: velocity command (m/s); output: true position (m); ``dt = T``.
    """
    T = _check_T(T)
    return control.ss([[1.0]], [[T]], [[1.0]], [[0.0]], dt=T)


def delay(n: int, latency_frames: int, T: float) -> control.StateSpace:
    """``z^-d`` on each of ``n`` channels as a shift register (``d n`` states), ``dt = T``.

    ``d = 0`` gives the static identity.
    """
    T = _check_T(T)
    d = _check_latency(latency_frames)
    if d == 0:
        return control.ss([], [], [], np.eye(n), dt=T)
    # state w = (w_1 .. w_d) with w_i(k) = u(k - i); output w_d.
    A = np.kron(np.eye(d, k=-1), np.eye(n))
    B = np.vstack([np.eye(n)] + [np.zeros((n, n))] * (d - 1))
    C = np.hstack([np.zeros((n, n))] * (d - 1) + [np.eye(n)])
    return control.ss(A, B, C, np.zeros((n, n)), dt=T)


def _stage_block(stage, n: int, T: float) -> control.StateSpace:
    """Block-diagonal stage model for ``n`` axes from one SISO model or a sequence of ``n``."""
    if stage is None:
        stages = [ideal_stage(T)] * n
    elif isinstance(stage, control.LTI):
        stages = [stage] * n
    else:
        stages = list(stage)
    if len(stages) != n:
        raise InputError(f"stage: {len(stages)} axis models given for {n} controlled degrees of freedom")
    for i, s in enumerate(stages):
        if s.ninputs != 1 or s.noutputs != 1:
            raise InputError(f"stage[{i}]: must be single-input single-output (velocity -> position), "
                             f"got {s.ninputs} in, {s.noutputs} out")
        if not s.isdtime() or not np.isclose(s.dt, T):
            raise InputError(f"stage[{i}]: dt = {s.dt!r}; must be discrete with dt = T = {T!r} s "
                             "(discretise it with control.c2d(sys, T, 'zoh'))")
    ss_stages = [control.ss(s) for s in stages]
    return control.append(*ss_stages) if n > 1 else ss_stages[0]


def _as_JK(J, K):
    J = np.atleast_2d(np.asarray(J, dtype=float))
    K = np.atleast_2d(np.asarray(K, dtype=float))
    if J.ndim != 2 or K.shape != (J.shape[1], J.shape[0]):
        raise InputError(f"K has shape {K.shape}; for J of shape {J.shape} it must be {(J.shape[1], J.shape[0])}")
    if not (np.all(np.isfinite(J)) and np.all(np.isfinite(K))):
        raise InputError("J, K: must be finite")
    return J, K


def plant(J, T: float, stage=None, latency_frames: int = 0) -> control.StateSpace:
    """Open-loop plant from the velocity command ``u(k)`` (m/s, n) to the features ``x`` (px, 2M).

    ``P(z) = J G_s(z) z^-d`` with ``G_s`` the stage (velocity command -> true position):
    ``T/(z-1)`` when ``stage`` is None (eq. 15), else the given discrete SISO model
    (one for all axes, or a sequence of one per axis; see :mod:`microservo.analysis.stage_model`).
    """
    T = _check_T(T)
    J = np.atleast_2d(np.asarray(J, dtype=float))
    n = J.shape[1]
    stages = _stage_block(stage, n, T)
    path = control.series(delay(n, latency_frames, T), stages)
    return control.series(path, control.ss([], [], [], J, dt=T))


def servo_loop(J, K, T: float, stage=None, latency_frames: int = 0) -> control.StateSpace:
    """Closed servo loop, eq. (15) closed by eq. (17), from ``x_D`` (px, 2M) to ``x`` (px, 2M).

    ``u(k) = K (x_D(k+1) - x(k))``, applied after ``latency_frames`` frames to the stage;
    ``x = J p``. The result is ``feedback(P K, I)`` with ``P`` from :func:`plant`, a
    ``control.StateSpace`` with ``dt = T`` whose poles are the closed-loop poles.
    """
    J, K = _as_JK(J, K)
    P = plant(J, T, stage, latency_frames)
    forward = control.series(control.ss([], [], [], K, dt=P.dt), P)
    return control.feedback(forward, np.eye(J.shape[0]))


def loop_transfer(J, K, T: float, stage=None, latency_frames: int = 0) -> control.StateSpace:
    """Loop transfer broken at the plant input, ``K P(z)`` (n x n): ``u_out = -K P u_in`` closes it."""
    J, K = _as_JK(J, K)
    P = plant(J, T, stage, latency_frames)
    return control.series(P, control.ss([], [], [], K, dt=P.dt))


def axis_loop(J, K, T: float, axis: int, stage=None, latency_frames: int = 0) -> control.StateSpace:
    """SISO loop transfer at plant input ``axis`` with the other input loops closed.

    ``[(I + G E)^-1 G]_ii`` with ``G = K P`` and ``E`` the identity without its ``i``-th
    one: a loop-at-a-time margin. For one feature under pure translation the axes
    decouple and this is the per-axis loop ``k_i j_i G_s(z) z^-d``.
    """
    G = loop_transfer(J, K, T, stage, latency_frames)
    n = G.ninputs
    if not 0 <= axis < n:
        raise InputError(f"axis = {axis!r}: must be in 0..{n - 1}")
    if n == 1:
        return G
    E = np.eye(n)
    E[axis, axis] = 0.0
    closed = control.feedback(G, E)
    return control.ss(closed.A, closed.B[:, [axis]], closed.C[[axis], :], closed.D[[axis]][:, [axis]], dt=G.dt)


def max_stable_latency(J, K, T: float, stage=None, limit_frames: int = 30) -> int:
    """The largest whole-frame latency ``d <= limit_frames`` for which the loop is stable.

    Latencies ``0..d`` are all stable; returns -1 if even ``d = 0`` is unstable and
    ``limit_frames`` if every latency checked is stable.
    """
    best = -1
    for d in range(int(limit_frames) + 1):
        rho = np.max(np.abs(servo_loop(J, K, T, stage, d).poles()), initial=0.0)
        if rho >= 1.0:
            break
        best = d
    return best


#: Frequency grid of :func:`margins`: number of log-spaced points and lowest frequency (rad/s).
MARGIN_GRID_POINTS = 1000
MARGIN_GRID_LOW_RAD_S = 1e-3


def margins(loop: control.LTI) -> tuple[float, float]:
    """Gain margin (dB) and phase margin (deg) of a discrete SISO loop ``L(z)`` (negative feedback).

    ``control.stability_margins`` on the loop's frequency response (``control.frd``) over
    ``MARGIN_GRID_POINTS`` log-spaced frequencies up to the Nyquist frequency ``pi/T``;
    ``inf`` when the loop never crosses. Two corrections to calling it on the state-space
    model directly: its polynomial method finds phantom crossings in non-minimal
    realisations (the other axes' states in a loop-at-a-time model, the stage's
    near-cancelled poles), and a phase crossing exactly at ``z = -1``, where an
    integrating loop ``g/(z - 1)`` crosses (gain margin ``2/g``), is added from ``L(-1)``.
    As python-control does, the margins closest to instability are reported.
    """
    if isinstance(loop, control.StateSpace) and loop.nstates == 0 and not np.any(loop.D):
        return math.inf, math.inf  # no loop at all (K = 0)
    nyquist = math.pi / loop.dt
    w = np.logspace(math.log10(MARGIN_GRID_LOW_RAD_S), math.log10(nyquist), MARGIN_GRID_POINTS)
    with warnings.catch_warnings():  # an integrator's pole at z = 1 meets w = 0 in the frequency search
        warnings.simplefilter("ignore", RuntimeWarning)
        gm, pm, *_ = control.stability_margins(control.frd(loop, w))
    gm = math.inf if gm is None or not np.isfinite(gm) else float(gm)
    pm = math.inf if pm is None or not np.isfinite(pm) else float(pm)
    val = complex(np.squeeze(loop(-1.0 + 0j)))
    if np.isfinite(val) and abs(val.imag) <= 1e-9 * max(1.0, abs(val)) and val.real < 0:
        gm_n = 1.0 / -val.real
        if gm == math.inf or abs(math.log(gm_n)) < abs(math.log(gm)):
            gm = gm_n
    gm_db = 20.0 * math.log10(gm) if gm != math.inf else math.inf
    return gm_db, pm


def split_hold(stage: control.LTI, alpha: float) -> control.StateSpace:
    """A discrete stage whose held command starts ``alpha`` of a period late: ``G(z) ((1 - alpha) + alpha z^-1)``.

    Over each period the stage gets the previous command for ``alpha T`` and the new one for the
    rest; for the ideal integrator ``T/(z-1)`` the position at the frame times is exactly this
    (the period's displacement ``T ((1 - alpha) u(k) + alpha u(k-1))``); for a stage with its own
    dynamics it is the first-order (in ``alpha T`` against its time constants) model. ``0 <= alpha < 1``.
    """
    if not 0.0 <= alpha < 1.0:
        raise InputError(f"alpha = {alpha!r}: the fraction of a period must be in [0, 1)")
    T = stage.dt
    mix = control.ss([[0.0]], [[1.0]], [[alpha]], [[1.0 - alpha]], dt=T)  # (1 - alpha) + alpha z^-1
    return control.series(mix, control.ss(stage))


def disk_margin(loop: control.LTI) -> tuple[float, float, float]:
    """Symmetric disk margin of a discrete SISO loop ``L(z)`` (negative feedback): ``(alpha, gain dB, phase deg)``.

    ``control.disk_margins(L, w, skew=0)`` (the balanced sensitivity ``(S - T)/2``, Blight, Dailey &
    Gangsaas; Seiler, Packard & Gahinet) on the grid of :func:`margins`: ``alpha`` the largest
    disk of simultaneous gain and phase variation ``(1 + alpha/2 delta)/(1 - alpha/2 delta)``,
    ``|delta| < 1``, the loop tolerates; the gain (dB, the disk's upper gain) and phase (deg) margins
    that disk implies. ``inf`` for no loop at all. Call it for a stable closed loop only (the disk
    margin assumes the nominal loop stable).
    """
    if isinstance(loop, control.StateSpace) and loop.nstates == 0 and not np.any(loop.D):
        return math.inf, math.inf, math.inf
    nyquist = math.pi / loop.dt
    w = np.logspace(math.log10(MARGIN_GRID_LOW_RAD_S), math.log10(nyquist), MARGIN_GRID_POINTS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        dm, dgm, dpm = control.disk_margins(control.ss(loop), w, skew=0.0)
    return float(dm), float(dgm), float(dpm)  # python-control gives the gain margin in dB, the phase in deg
