r"""The closed loop of any stage, per axis, identified from its own response: a discrete model at the vision period.

A stage (:class:`microservo.fmus.interface.Stage`: the built-in StageServo or your own FMU) is
excited one controlled dof at a time through the master's own command path,
:class:`microservo.cosim.loop.drive.StageDrive`: a velocity command ``u`` (m/s; rad/s for THETA)
held over each sample of ``h`` s (the vision period ``T``, or ``T/N``), the other dofs commanded
0. A velocity-commanded stage takes ``u``; a position-commanded one gets the set-point the drive
integrates, ``s(k) = s(k-1) + h u(k)``. The model is the map from ``u`` to the stage's true
position (m; rad), the pose the camera images, so it is the model of the loop that runs: the
stage ``G_s(z)`` of eq. 15 (``h / (z - 1)`` for the ideal stage).

Conventions
-----------
``u[k]`` is held over ``[k h, (k+1) h)``; ``y[k]`` is the position read at ``(k+1) h``, the
end of that sample. Every record starts with ``n_rest >= 1`` zero commands, so ``y[0]`` is the
rest position, and a fit sees zero history (rest) before ``k = 0``.

Model
-----
Both command paths integrate the command (the stage's own set-point integrator, or the drive's),
so the model is fitted on the increment ``d(t) = y(t) - y(t-1)``::

    A(q) d(t) = B(q) u(t - nk),   A = 1 + a_1 q^-1 + ... + a_na q^-na,   B = b_0 + ... + b_(nb-1) q^-(nb-1)

and the position model is ``G(z) = z^-nk B / A / (1 - z^-1)``: the integrator (the factor
``z - 1`` of the denominator) is exact by construction, never fitted. ``D(1) / h``, with
``D = B / A``, is the stage's velocity gain (1 for a stage that moves as commanded).

Estimator: least-squares ARX, then Steiglitz-McBride iterations (ARX on ``u`` and ``d``
prefiltered by ``1 / A`` of the previous iterate, which removes ARX's pole bias under output
noise), then for the chosen orders an output-error refinement (``scipy.optimize.least_squares``
on the free-run residual), kept only if the validation fit does not drop.

Fit (NRMSE)
-----------
``fit = 1 - ||s - s_hat||_2 / ||s - mean(s)||_2`` (MATLAB's "fit percent" / 100: 1 is perfect,
0 no better than the mean, it can be negative), ``s_hat`` the model's free-run simulation from
rest (not a one-step prediction). Reported per axis on the estimation and on the validation
record, for the increment (over the fit mask, the mean taken per constant-bias segment, since
the bias would otherwise dominate the norm) and for the position ``y - y[0]`` (whole record).

Order rule
----------
Every ``na = 0..na_max`` (6), ``nb = 1..nb_max`` (6) with ``nk`` fixed (1: the reading at the
end of a sample sees that sample's command) is fitted on the estimation record and simulated
on the validation record (another seed); candidates with a pole of ``1 / A`` on or outside the
unit circle are rejected. Chosen: among the candidates whose validation increment fit is
within ``tolerance`` (0.005) of the best, the fewest parameters ``na + nb``; ties go to the
smaller ``na``.

Excitation
----------
``n_rest`` zeros, then a bias speed ``B`` with a perturbation of level ``L`` on top: a step
``+L``, a step ``-L``, then a random binary sequence ``+-L`` (a fresh sign every ``hold``
samples) from ``numpy.random.default_rng(seed)``. ``B > L``, so the speed keeps its sign and
Coulomb friction is a constant force the stage's servo absorbs; the bias reverses only where
the nominal position ``h cumsum(u)`` would leave ``guard * travel`` of rest, and ``settle_s``
after the start and after each reversal are commanded at the bare bias and masked out of the
fit. The command changes by at most ``2 L`` a sample, so a set-point slew limit barely lags it.
``B = bias_fraction * speed`` (3 % of the speed budget), lowered so that a pass across the
travel lasts at least ``MIN_PASS_S``; ``L = level_ratio * B`` (a third).

A scenario's stage
------------------
:func:`identified_stage` identifies the stage a scenario builds
(:func:`microservo.cosim.components.build_stage`) once per process for each (FMU file content,
parameters, mapping, command, dofs, T).
"""
from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import control
import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from microservo.analysis import stage_model
from microservo.cosim import components
from microservo.cosim.loop.drive import StageDrive
from microservo.errors import InputError
from microservo.fmus.axes import AXIS_INDEX
from microservo.fmus.build import fmu_file, fmu_path
from microservo.fmus.interface import Stage

#: Vision period, s (the paper's 30 Hz camera).
T_DEFAULT_S = 1.0 / 30.0
#: Samples per record (20 s at 30 Hz).
N_SAMPLES = 600
#: Seed of the estimation record; the validation record takes ``seed + 1``.
SEED = 1
#: Speed budget per axis (m/s; rad/s) for a stage without a ``<axis>.v_max`` parameter: the
#: scenario's default servo command limit (``controller.v_max_mm_s``, 10 mm/s), 0.5 rad/s for THETA.
DEFAULT_SPEED = {"x": 10e-3, "y": 10e-3, "z": 10e-3, "theta": 0.5}
#: Allowed excursion from rest per axis (m; rad) when none is given: +-1 mm (+-0.05 rad), which a
#: stage with a few millimetres of stroke has on either side of where it starts.
DEFAULT_TRAVEL = {"x": 1e-3, "y": 1e-3, "z": 1e-3, "theta": 0.05}
#: A validation fit (NRMSE of the increment) below this is not a model of the stage.
MIN_NRMSE = 0.9
#: Without a given travel, a poor fit is retried this many times with the travel and the speed
#: budget divided by :data:`SHRINK_FACTOR` (a short-stroke stage hits its stops at the default).
SHRINK_ATTEMPTS, SHRINK_FACTOR = 3, 4.0
#: Bias speed as a fraction of the speed budget, and the perturbation level as a fraction of the bias.
BIAS_FRACTION = 0.03
LEVEL_RATIO = 1.0 / 3.0
#: Seconds masked out of the fit after the start and after each reversal of the bias.
SETTLE_S = 0.2
#: Length of each of the two perturbation steps, s (capped at an eighth of the record).
STEP_S = 1.0 / 3.0
#: Shortest pass from one travel bound to the other, s (caps the bias on a short travel).
MIN_PASS_S = 2.0
#: The nominal position stays within this fraction of the travel (margin for the stage's lag).
GUARD = 0.8
#: The order rule (module docstring).
NA_MAX, NB_MAX, NK, TOLERANCE = 6, 6, 1, 0.005
#: Steiglitz-McBride passes at most.
SM_ITERATIONS = 8


# ----------------------------------------------------------------------------- excitation

@dataclass(frozen=True)
class Excitation:
    """A held velocity command sequence for one axis (module docstring, "Excitation").

    Attributes
    ----------
    u : numpy.ndarray, shape (n,)
        Command per sample, m/s (rad/s), held over ``[k h, (k+1) h)``.
    h : float
        Sample period, s.
    seed : int
        Seed of the random binary part.
    bias, level : float
        Bias speed and perturbation level, m/s (rad/s).
    travel : float
        Allowed excursion from rest, m (rad).
    nominal_position : numpy.ndarray, shape (n,)
        ``h cumsum(u)``, the position the commands ask for relative to rest, m (rad).
    fit_mask : numpy.ndarray of bool, shape (n,)
        The samples fitted and scored: False at rest and over ``settle`` samples after the
        start and each reversal.
    """

    u: np.ndarray
    h: float
    seed: int
    bias: float
    level: float
    travel: float
    nominal_position: np.ndarray
    fit_mask: np.ndarray


def random_binary(n: int, hold: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` samples of +-1, a fresh fair sign from ``rng`` every ``hold`` samples."""
    signs = rng.choice(np.array([-1.0, 1.0]), size=-(-n // hold))
    return np.repeat(signs, hold)[:n]


def biased_commands(perturbation: np.ndarray, n: int, n_rest: int, bias: float, level: float, h: float,
                    bound: float, settle: int) -> tuple[np.ndarray, np.ndarray]:
    """Commands ``dir(k) bias + level p(j)`` whose sign changes only at the travel bounds; ``(u, fit_mask)``.

    ``dir = +-1`` reverses (towards rest) where the nominal position ``h cumsum(u)`` would leave
    ``+-bound`` at the largest speed ``bias + level``. After the start and each reversal the
    command is the bare bias for ``settle`` samples (masked); then the perturbation ``p``
    (+-1, consumed in order) resumes.
    """
    u = np.zeros(n)
    mask = np.zeros(n, dtype=bool)
    p, d, quiet, j = 0.0, 1.0, settle, 0
    for k in range(n_rest, n):
        if abs(p + d * (bias + level) * h) > bound:
            d, quiet = -d, settle
        if quiet > 0:
            u[k] = d * bias
            quiet -= 1
        else:
            u[k] = d * bias + level * perturbation[j]
            mask[k] = True
            j += 1
        p += u[k] * h
    return u, mask


def design_excitation(speed: float, travel: float, h: float = T_DEFAULT_S, n: int = N_SAMPLES, seed: int = SEED,
                      bias_fraction: float = BIAS_FRACTION, level_ratio: float = LEVEL_RATIO, hold: int = 1,
                      n_rest: int = 2, settle_s: float = SETTLE_S) -> Excitation:
    """The excitation of one axis (module docstring): bias, two steps and a random binary sequence.

    Parameters
    ----------
    speed : float
        Speed budget, the largest command the stage takes, m/s (rad/s); ``bias + level`` stays below it.
    travel : float
        Allowed excursion from rest, m (rad).
    h : float
        Sample period, s (``T`` or ``T/N``).
    n : int
        Samples.
    seed : int
        Seed of ``numpy.random.default_rng`` for the random binary part.
    bias_fraction, level_ratio : float
        ``B = bias_fraction * speed`` (lowered to keep a pass across the travel ``>= MIN_PASS_S``),
        ``L = level_ratio * B``; ``0 < level_ratio < 1``.
    hold : int
        Samples per sign of the random binary part.
    n_rest : int
        Zero commands at the start (>= 1).
    settle_s : float
        Masked seconds after the start and after each reversal.

    Raises
    ------
    InputError
        A non-positive or non-finite budget, travel or period, a ratio out of range, or a
        record too short for its parts.
    """
    for name, v in (("speed", speed), ("travel", travel), ("h", h), ("bias_fraction", bias_fraction)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise InputError(f"{name} = {v!r}: must be a finite number > 0 (SI units)")
    if not 0 < level_ratio < 1:
        raise InputError(f"level_ratio = {level_ratio!r}: must be between 0 and 1 (the bias keeps the speed's sign)")
    if n_rest < 1 or hold < 1:
        raise InputError(f"n_rest = {n_rest!r}, hold = {hold!r}: both must be whole numbers >= 1")
    bound = GUARD * travel
    bias = min(bias_fraction * speed, 2.0 * bound / MIN_PASS_S)
    level = level_ratio * bias
    if bias + level > speed * (1 + 1e-12):
        raise InputError(f"bias_fraction = {bias_fraction!r}: bias + level = {bias + level:g} exceeds the speed "
                         f"budget {speed:g}")
    settle = max(1, math.ceil(settle_s / h - 1e-9))
    if (bias + level) * h * (settle + 2) > 2.0 * bound:
        raise InputError(f"settle_s = {settle_s!r}: longer than a pass across the travel +-{bound:g} at {bias:g}")
    step_len = max(1, min(round(STEP_S / h), (n - n_rest) // 8))
    n_free = n - n_rest - settle
    if n_free < 2 * step_len + 16:
        raise InputError(f"n = {n!r}: too short for {n_rest} rest, {settle} settling, two steps of {step_len} and "
                         "16 random samples")
    rng = np.random.default_rng(seed)
    perturbation = np.concatenate([np.repeat([1.0, -1.0], step_len), random_binary(n_free, hold, rng)])
    u, mask = biased_commands(perturbation, n, n_rest, bias, level, h, bound, settle)
    nominal = np.cumsum(u) * h
    if np.max(np.abs(nominal)) > bound * (1 + 1e-12):  # the reversals keep it inside; a guard against edits
        raise InputError(f"travel = {travel!r}: the nominal position reaches {np.max(np.abs(nominal)):g}")
    for a in (u, nominal, mask):
        a.flags.writeable = False
    return Excitation(u, float(h), int(seed), float(bias), float(level), float(travel), nominal, mask)


# ----------------------------------------------------------------------------- fit

def increments(y: np.ndarray) -> np.ndarray:
    """``d[k] = y[k] - y[k-1]`` with ``y[-1] = y[0]`` (rest): the signal the model is fitted on, m."""
    y = np.asarray(y, dtype=float)
    return np.diff(y - y[0], prepend=0.0)


def _lagged(x: np.ndarray, lag: int) -> np.ndarray:
    out = np.zeros_like(x)
    if lag < len(x):
        out[lag:] = x[:len(x) - lag]
    return out


def arx_regressors(u: np.ndarray, d: np.ndarray, na: int, nb: int, nk: int) -> np.ndarray:
    """Rows ``[-d(t-1) .. -d(t-na), u(t-nk) .. u(t-nk-nb+1)]``, array index ``k = t - 1`` (rest before 0)."""
    cols = [-_lagged(d, i) for i in range(1, na + 1)] + [_lagged(u, nk - 1 + j) for j in range(nb)]
    return np.column_stack(cols)


def fit_arx(u, d, na: int, nb: int, nk: int = NK, mask=None) -> tuple[np.ndarray, np.ndarray]:
    """Least squares of the equation error ``A d - B u(t - nk)`` over the rows ``mask`` selects; ``(a, b)``, ``a[0] = 1``."""
    if na < 0 or nb < 1 or nk < 1:
        raise InputError(f"orders na = {na}, nb = {nb}, nk = {nk}: need na >= 0, nb >= 1, nk >= 1")
    d = np.asarray(d, dtype=float)
    phi = arx_regressors(np.asarray(u, dtype=float), d, na, nb, nk)
    if mask is not None:
        phi, d = phi[mask], d[mask]
    scale = np.linalg.norm(phi, axis=0)  # u (m/s) and d (m) differ by orders of magnitude
    scale[scale == 0] = 1.0
    theta = np.linalg.lstsq(phi / scale, d, rcond=None)[0] / scale
    return np.concatenate([[1.0], theta[:na]]), theta[na:]


def simulate_increments(a, b, nk: int, u) -> np.ndarray:
    """Free-run ``d = q^-nk B / A u`` from rest, array index."""
    return lfilter(np.concatenate([np.zeros(nk - 1), b]), a, np.asarray(u, dtype=float))


def is_stable(a) -> bool:
    """Every root of ``A`` (pole of ``1 / A``) strictly inside the unit circle."""
    return len(a) == 1 or bool(np.max(np.abs(np.roots(a))) < 1.0)


def fit_sm(u, d, na: int, nb: int, nk: int = NK, mask=None, iterations: int = SM_ITERATIONS):
    """Steiglitz-McBride from :func:`fit_arx`: refit ``A (d / A_i) = B (u / A_i)`` until ``A`` settles.

    Stops at an unstable iterate (keeping the last stable one) or after ``iterations``.
    """
    a, b = fit_arx(u, d, na, nb, nk, mask)
    if na == 0 or not is_stable(a):
        return a, b
    for _ in range(iterations):
        a_new, b_new = fit_arx(lfilter([1.0], a, u), lfilter([1.0], a, d), na, nb, nk, mask)
        if not is_stable(a_new):
            break
        done = np.max(np.abs(a_new - a)) < 1e-10
        a, b = a_new, b_new
        if done:
            break
    return a, b


def fit_oe(u, d, a0, b0, nk: int = NK, mask=None):
    """Output error: minimise ``||d - simulate_increments(a, b, nk, u)||`` over ``mask`` from ``(a0, b0)``.

    ``na = 0`` is returned unchanged (FIR: least squares is already output error); an
    unstable iterate gets a large constant residual, an unstable result the start.
    """
    na = len(a0) - 1
    if na == 0:
        return a0, b0
    d = np.asarray(d, dtype=float)
    mask = np.ones(len(d), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    bscale = max(float(np.max(np.abs(b0))), 1e-300)
    sd = float(np.std(d[mask])) + 1e-300
    big = np.full(int(mask.sum()), 10.0 * np.linalg.norm(d[mask]) / sd / math.sqrt(mask.sum()))

    def resid(theta):
        a = np.concatenate([[1.0], theta[:na]])
        if not is_stable(a):
            return big
        return (d - simulate_increments(a, theta[na:] * bscale, nk, u))[mask] / sd

    res = least_squares(resid, np.concatenate([a0[1:], b0 / bscale]), method="trf", x_scale="jac",
                        max_nfev=200 * (len(a0) + len(b0)))
    a = np.concatenate([[1.0], res.x[:na]])
    return (a, res.x[na:] * bscale) if is_stable(a) else (a0, b0)


def segment_means(s: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``s`` replaced by the mean of each contiguous run of ``mask`` (0 elsewhere)."""
    out = np.zeros(len(s))
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(mask, dtype=int), [0]])))
    for start, stop in zip(edges[::2], edges[1::2]):
        out[start:stop] = np.mean(s[start:stop])
    return out


def nrmse(s, s_hat, mask=None, per_segment: bool = False) -> float:
    """``1 - ||s - s_hat|| / ||s - mean(s)||`` over the samples ``mask`` selects (module docstring).

    ``per_segment``: the mean is that of each contiguous run of the mask. ``-inf`` for a
    non-finite ``s_hat``.

    Raises
    ------
    InputError
        ``s`` constant over the mask (the stage did not move).
    """
    s, s_hat = np.asarray(s, dtype=float), np.asarray(s_hat, dtype=float)
    m = np.ones(len(s), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    ref = segment_means(s, m) if per_segment else np.full(len(s), np.mean(s[m]))
    den = np.linalg.norm((s - ref)[m])
    if den == 0:
        raise InputError("the stage's response is constant over the record: it did not move as commanded "
                         "(check the stage's inputs and outputs)")
    if not np.all(np.isfinite(s_hat[m])):
        return -math.inf
    return float(1.0 - np.linalg.norm((s - s_hat)[m]) / den)


@dataclass(frozen=True)
class Candidate:
    """One order pair of the search: validation and estimation increment fits (``-inf`` if unstable)."""

    na: int
    nb: int
    fit_estimation: float
    fit_validation: float
    stable: bool


def select_orders(u_est, d_est, u_val, d_val, mask_est=None, mask_val=None, na_max: int = NA_MAX,
                  nb_max: int = NB_MAX, nk: int = NK, tolerance: float = TOLERANCE) -> tuple[Candidate, tuple]:
    """The order rule (module docstring): ``(chosen, every candidate)``.

    Raises
    ------
    InputError
        No candidate is stable.
    """
    cands = []
    for na in range(na_max + 1):
        for nb in range(1, nb_max + 1):
            a, b = fit_sm(u_est, d_est, na, nb, nk, mask_est)
            stable = is_stable(a)
            fe = nrmse(d_est, simulate_increments(a, b, nk, u_est), mask_est, True) if stable else -math.inf
            fv = nrmse(d_val, simulate_increments(a, b, nk, u_val), mask_val, True) if stable else -math.inf
            cands.append(Candidate(na, nb, fe, fv, stable))
    best = max(c.fit_validation for c in cands)
    if not math.isfinite(best):
        raise InputError("no stable model fits the stage's response: check that the stage moves as commanded")
    chosen = min((c for c in cands if c.fit_validation >= best - tolerance), key=lambda c: (c.na + c.nb, c.na))
    return chosen, tuple(cands)


def transfer_function(a, b, nk: int, h: float) -> control.TransferFunction:
    """``G(z) = z^-nk B / A / (1 - z^-1)`` in positive powers of z (denominator with the exact factor ``z - 1``), ``dt = h``."""
    num = np.concatenate([np.zeros(nk), b])
    den = np.convolve(a, [1.0, -1.0])
    n = max(len(num), len(den))  # coefficients of z^-0 .. z^-(n-1) are those of z^(n-1) .. z^0
    return control.tf(np.pad(num, (0, n - len(num))), np.pad(den, (0, n - len(den))), dt=h)


# ----------------------------------------------------------------------------- one axis

@dataclass(frozen=True)
class Record:
    """One excitation run: commands ``u`` (m/s), true positions ``y`` (m) at the end of each sample, the fit mask."""

    u: np.ndarray
    y: np.ndarray
    mask: np.ndarray
    seed: int


@dataclass(frozen=True)
class AxisFit:
    """The identified model of one axis and how well it fits.

    Attributes
    ----------
    axis : str
    h : float
        Sample period, s.
    sys : control.TransferFunction
        ``dt = h``; input the velocity command (m/s, rad/s), output the true position (m, rad).
    na, nb, nk : int
        The chosen orders of the increment model.
    a, b : numpy.ndarray
        Coefficients of ``A`` (leading 1) and ``B``.
    method : str
        "arx" (``na = 0``), "sm" or "oe" (the output-error refinement was kept).
    velocity_gain : float
        ``D(1) / h``.
    nrmse : dict
        ``{"estimation" | "validation": {"increment": .., "position": ..}}`` (module docstring).
    estimation, validation : Record
    candidates : tuple of Candidate
        The order search; ``best_fit`` its best validation fit, ``tolerance`` the rule's.
    """

    axis: str
    h: float
    sys: control.TransferFunction
    na: int
    nb: int
    nk: int
    a: np.ndarray
    b: np.ndarray
    method: str
    velocity_gain: float
    nrmse: dict
    estimation: Record
    validation: Record
    candidates: tuple
    best_fit: float
    tolerance: float

    def simulate(self, u) -> np.ndarray:
        """Free-run positions (m) from rest at the end of each sample of the held commands ``u``."""
        return np.cumsum(simulate_increments(self.a, self.b, self.nk, u))

    def summary(self) -> dict:
        """JSON-ready: orders, method, velocity gain, NRMSE, seeds, coefficients, poles."""
        return {"axis": self.axis, "h_s": self.h, "orders": {"na": self.na, "nb": self.nb, "nk": self.nk},
                "method": self.method, "velocity_gain": self.velocity_gain, "nrmse": self.nrmse,
                "seeds": {"estimation": self.estimation.seed, "validation": self.validation.seed},
                "a": self.a.tolist(), "b": self.b.tolist(),
                "poles": [[float(p.real), float(p.imag)] for p in np.sort_complex(self.sys.poles())],
                "samples": len(self.estimation.u), "tolerance": self.tolerance, "best_fit": self.best_fit}


def fit_axis(estimation: Record, validation: Record, h: float, axis: str = "x", na_max: int = NA_MAX,
             nb_max: int = NB_MAX, nk: int = NK, tolerance: float = TOLERANCE, refine: bool = True) -> AxisFit:
    """Identify one axis from an estimation and a validation record (module docstring: model, rule, NRMSE).

    Raises
    ------
    InputError
        Records of unequal lengths, not starting at rest (``u[0] != 0``), or that the rule cannot fit.
    """
    for name, r in (("estimation", estimation), ("validation", validation)):
        if np.shape(r.u) != np.shape(r.y) or np.ndim(r.u) != 1 or np.shape(r.mask) != np.shape(r.u):
            raise InputError(f"{name} record: u {np.shape(r.u)}, y {np.shape(r.y)} and mask {np.shape(r.mask)} "
                             "must be 1-D of one length")
        if r.u[0] != 0.0:
            raise InputError(f"{name} record: u[0] = {r.u[0]!r}; a record must start at rest (u[0] = 0)")
    u_e, u_v = np.asarray(estimation.u, float), np.asarray(validation.u, float)
    d_e, d_v = increments(estimation.y), increments(validation.y)
    m_e, m_v = np.asarray(estimation.mask, bool), np.asarray(validation.mask, bool)
    chosen, cands = select_orders(u_e, d_e, u_v, d_v, m_e, m_v, na_max, nb_max, nk, tolerance)
    a, b = fit_sm(u_e, d_e, chosen.na, chosen.nb, nk, m_e)
    method = "sm" if chosen.na > 0 else "arx"
    if refine and chosen.na > 0:
        a_oe, b_oe = fit_oe(u_e, d_e, a, b, nk, m_e)
        if (nrmse(d_v, simulate_increments(a_oe, b_oe, nk, u_v), m_v, True)
                >= nrmse(d_v, simulate_increments(a, b, nk, u_v), m_v, True)):
            a, b, method = a_oe, b_oe, "oe"
    scores = {}
    for key, u, r, d, m in (("estimation", u_e, estimation, d_e, m_e), ("validation", u_v, validation, d_v, m_v)):
        d_hat = simulate_increments(a, b, nk, u)
        scores[key] = {"increment": nrmse(d, d_hat, m, True),
                       "position": nrmse(np.asarray(r.y, float) - r.y[0], np.cumsum(d_hat))}
    return AxisFit(axis=axis, h=float(h), sys=transfer_function(a, b, nk, h), na=chosen.na, nb=chosen.nb, nk=nk,
                   a=a, b=b, method=method, velocity_gain=float(np.sum(b) / np.sum(a) / h), nrmse=scores,
                   estimation=estimation, validation=validation, candidates=cands,
                   best_fit=max(c.fit_validation for c in cands), tolerance=tolerance)


# ----------------------------------------------------------------------------- the stage

def run_record(stage: Stage, dofs: Sequence[str], command: str, axis: str, excitation: Excitation) -> np.ndarray:
    """Reset ``stage``, drive ``axis`` with ``excitation`` through :class:`StageDrive` (other dofs 0); true positions (m).

    Raises
    ------
    InputError
        The stage moved farther from rest than the excitation's travel.
    """
    stage.reset()
    drive = StageDrive(stage, dofs, command)
    i, idx = list(dofs).index(axis), AXIS_INDEX[axis]
    u_vec = np.zeros(len(dofs))
    y = np.empty(len(excitation.u))
    for k, uk in enumerate(excitation.u):
        u_vec[i] = uk
        y[k] = drive.step_frame(excitation.h, 1, u_vec).last.x_true[idx]
    span = float(np.max(np.abs(y - y[0])))
    if not span <= excitation.travel:
        raise InputError(f"travel = {excitation.travel:g} (axis {axis}): {stage.name} moved {span:g} from rest while "
                         "identified; allow more travel or lower the speed budget")
    return y


def _stage_speed(stage: Stage, axis: str) -> float:
    """The stage's own ``<axis>.v_max`` parameter (start value), else :data:`DEFAULT_SPEED`."""
    info = stage.parameters().get(f"{axis}.v_max")
    return float(info.start) if info is not None else DEFAULT_SPEED[axis]


def _per_axis(value, axis: str, default):
    if value is None:
        return default
    return float(value[axis]) if isinstance(value, dict) else float(value)


@dataclass(frozen=True)
class StageIdentification:
    """What :func:`identify_stage` found: one :class:`AxisFit` per controlled dof.

    Attributes
    ----------
    stage_name, command : str
        The stage and how its axes were commanded.
    T, h : float
        Vision period and sample period (``T / samples_per_frame``), s.
    dofs : tuple of str
    axes : dict
        dof -> AxisFit.
    speed, travel, bias, level : dict
        dof -> the budget and the excitation's amplitudes (m/s; m).
    seconds_runs, seconds_fit : float
        Wall time of the stage runs and of the fits, s.
    """

    stage_name: str
    command: str
    T: float
    h: float
    dofs: tuple
    axes: dict
    speed: dict
    travel: dict
    bias: dict
    level: dict
    seconds_runs: float
    seconds_fit: float

    @property
    def systems(self) -> tuple:
        """Per dof, the model ``u -> position`` (``control.TransferFunction``, ``dt = h``)."""
        return tuple(self.axes[d].sys for d in self.dofs)

    def summary(self) -> dict:
        """JSON-ready record (per axis :meth:`AxisFit.summary` with the excitation's amplitudes)."""
        return {"stage": self.stage_name, "command": self.command, "T_s": self.T, "h_s": self.h,
                "samples_per_frame": round(self.T / self.h), "seconds": self.seconds_runs + self.seconds_fit,
                "axes": {d: {**self.axes[d].summary(), "speed_budget": self.speed[d], "travel": self.travel[d],
                             "bias": self.bias[d], "level": self.level[d]} for d in self.dofs}}


def identify_stage(stage: Stage | Callable[[], Stage], dofs: Sequence[str] = ("x", "y"), command: str = "velocity",
                   T: float = T_DEFAULT_S, samples_per_frame: int = 1, speed=None, travel=None,
                   n: int = N_SAMPLES, seed: int = SEED, validation_seed: int | None = None) -> StageIdentification:
    """Identify each controlled dof of a stage from its own response (module docstring).

    Parameters
    ----------
    stage : Stage or callable returning one
        A stage is used and reset (left open); a factory's stage is closed at the end.
    dofs : sequence of str
        The controlled dofs (``controller.dofs``), identified one at a time.
    command : {"velocity", "position"}
        How the drive commands the stage (``stage.command``).
    T : float
        Vision period, s.
    samples_per_frame : int
        ``N``: the model's sample period is ``h = T / N`` (the command held over each ``h``).
    speed : float, dict or None
        Speed budget (m/s; rad/s), one for every dof or dof -> value; None: the stage's
        ``<axis>.v_max`` parameter where it has one (its start value in ``stage.parameters()``;
        give ``speed`` for a stage built with another), else :data:`DEFAULT_SPEED`.
    travel : float, dict or None
        Allowed excursion from rest (m; rad); None: :data:`DEFAULT_TRAVEL`.
    n : int
        Samples per record.
    seed, validation_seed : int
        Seeds of the estimation and validation excitations (default ``seed + 1``).

    Raises
    ------
    InputError
        A bad argument, a dof or command the stage does not have, a stage that leaves the
        travel or does not move.
    """
    if isinstance(samples_per_frame, bool) or not isinstance(samples_per_frame, int) or samples_per_frame < 1:
        raise InputError(f"samples_per_frame = {samples_per_frame!r}: must be a whole number >= 1")
    if not (isinstance(T, (int, float)) and math.isfinite(T) and T > 0):
        raise InputError(f"T = {T!r} s: the vision period must be > 0")
    h = float(T) / samples_per_frame
    dofs = tuple(dofs)
    validation_seed = seed + 1 if validation_seed is None else validation_seed
    own = isinstance(stage, type) or not isinstance(stage, Stage)  # a class is a factory
    st = stage() if own else stage
    try:
        StageDrive(st, dofs, command)  # checks the dofs and the command before anything runs
        fits, speeds, travels, biases, levels = {}, {}, {}, {}, {}
        t_runs = t_fit = 0.0
        for axis in dofs:
            speeds[axis] = _per_axis(speed, axis, _stage_speed(st, axis))
            travels[axis] = _per_axis(travel, axis, DEFAULT_TRAVEL[axis])
            given = travel is not None
            for attempt in range(SHRINK_ATTEMPTS + 1):
                exc = [design_excitation(speeds[axis], travels[axis], h, n, s) for s in (seed, validation_seed)]
                t0 = time.perf_counter()
                recs = [Record(e.u, run_record(st, dofs, command, axis, e), e.fit_mask, e.seed) for e in exc]
                t1 = time.perf_counter()
                fits[axis] = fit_axis(recs[0], recs[1], h, axis)
                t_runs, t_fit = t_runs + t1 - t0, t_fit + time.perf_counter() - t1
                if fits[axis].nrmse["validation"]["increment"] >= MIN_NRMSE or given or attempt == SHRINK_ATTEMPTS:
                    break
                # a stage whose stroke is shorter than the excitation hits its stops: a poor fit; go smaller
                travels[axis] /= SHRINK_FACTOR
                speeds[axis] /= SHRINK_FACTOR
            if fits[axis].nrmse["validation"]["increment"] < MIN_NRMSE:
                raise InputError(
                    f"{st.name}, axis {axis}: its response does not fit a linear model (validation NRMSE "
                    f"{fits[axis].nrmse['validation']['increment']:.3f} < {MIN_NRMSE}) with a travel of "
                    f"+-{travels[axis] * 1e6:.4g} µm at up to {speeds[axis] * 1e3:.4g} mm/s; give the stage's range as "
                    "stage.travel_um and its speed as stage.max_speed_mm_s")
            biases[axis], levels[axis] = exc[0].bias, exc[0].level
        st.reset()
    finally:
        if own:
            st.close()
    return StageIdentification(stage_name=st.name, command=command, T=float(T), h=h, dofs=dofs, axes=fits,
                               speed=speeds, travel=travels, bias=biases, level=levels, seconds_runs=t_runs,
                               seconds_fit=t_fit)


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
    """:func:`identify_stage` of ``scenario``'s stage, cached in memory.

    The key is the FMU file's content (sha256), the stage parameters
    (``microservo.cosim.components.stage_params``), the FMU mapping and command, ``dofs`` and ``T``.
    """
    st = scenario.stage
    own = st.ssp or st.fmu
    path = fmu_file(Path(scenario.base_dir) / own) if own else Path(fmu_path())
    params = components.stage_params(scenario)
    key = (_file_hash(path), tuple(sorted((k, repr(v)) for k, v in params.items())), st.command,
           st.travel_um, st.max_speed_mm_s,
           tuple(tuple(sorted(m.items())) for m in (st.inputs, st.outputs, st.encoder_outputs)), tuple(dofs), float(T))
    if key not in _IDENTIFIED:
        speed = travel = None
        if not own:  # the built-in stage: its own velocity limits, with the scenario's overrides
            p = stage_model.fmu_parameters(params)
            speed = {d: p[f"{d}.v_max"] for d in dofs}
        if st.max_speed_mm_s > 0:
            speed = {d: st.max_speed_mm_s * 1e-3 for d in dofs}
        if st.travel_um > 0:
            travel = {d: st.travel_um * 1e-6 for d in dofs}
        _IDENTIFIED[key] = identify_stage(lambda: components.build_stage(scenario), dofs, st.command,
                                          T, speed=speed, travel=travel)
    return _IDENTIFIED[key]
