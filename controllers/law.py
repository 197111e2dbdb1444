r"""Controlled-active-vision visual servo law, eqs. (15)-(17), as a gain matrix and per frame.

Model and law
-------------
Eq. (15), the discretised feature motion: ``x(k+1) = x(k) + T J u(k)``.
Eq. (16), the cost minimised over ``u(k)``:
``F(k+1) = [x(k+1) - x_D(k+1)]^T Q [x(k+1) - x_D(k+1)] + u(k)^T L u(k)``.
Eq. (17), its minimiser: ``u(k) = -K [x(k) - x_D(k+1)]`` with

    K = (T J^T Q T J + L)^-1 T J^T Q            (n x 2M)

Units: x in px, J in px/m (px/rad for a rotation dof), u in m/s (rad/s), T in s.
Only the ratio of L to Q matters (scaling both leaves K unchanged); taking Q as a
dimensionless weight (cost in px^2), L is in px^2 s^2/m^2 (px^2 s^2/rad^2 for theta).

The paper's units: L weighs the command in image units
------------------------------------------------------
For a pure translation (one axis, ``J = m / s`` px/m, M features) the closed-loop error
obeys ``e(k+1) = p e(k)`` with ``p = L / (T^2 M J^2 Q + L)``. ``J^2`` spans a factor 625
from 20X to 500X while Table 1's Q changes by at most 4/3, so one L in stage units
cannot give the same pole at all four objectives: a small L makes every loop nearly
deadbeat (settled in one frame, not the paper's three), and one frame of latency then
leaves the nearly undamped pair ``z^2 - z + (1 - p) = 0``.

The reading that fits the paper measures the control energy in the image, on the
feature velocity the command produces: ``L = l J^T J`` (:func:`image_space_weight`,
``l`` in s^2). Eq. 17 becomes a scaled pseudo-inverse law,
``u = -(T q / (T^2 q + l)) J^+ e`` for ``Q = q I``, and every error mode has the pole

    p = l / (T^2 q + l)

whatever the magnification and the number of features. With ``T = 1/30 s``,
``l = 0.02 s^2`` and Table 1's Q (90, 75, 100, 75) that is p = 0.167, 0.194, 0.153,
0.194: a first-order response inside the 2 % band at the third frame, 0.1 s, at all
four objectives. The scenario's ``controller.l`` is in these units.

Velocity limit
--------------
``v_max`` (per dof, m/s or rad/s) is applied by scaling the whole vector,
``u <- u / max(1, max_i |u_i| / v_max_i)``, so the commanded direction in
dof space is kept (per-axis clipping would bend a diagonal move).

The tracker deadband lives in :mod:`microservo.controllers.deadband`; it is applied to the
error before the law.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from microservo.errors import InputError


def _check_weight(name: str, value, strict: bool):
    """Validate a weight: scalar, 1-D diagonal or symmetric 2-D matrix; PSD (Q) or PD (L)."""
    kind = "positive definite" if strict else "positive semi-definite"
    a = np.array(value, dtype=float)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains non-finite entries; allowed: a finite {kind} weight")
    if a.ndim == 0 or a.ndim == 1:
        if a.size == 0:
            raise InputError(f"{name} is empty; allowed: a scalar, a diagonal vector or a square matrix")
        low = a.min()
        if (strict and low <= 0) or (not strict and low < 0):
            what = "> 0" if strict else ">= 0"
            raise InputError(f"{name} has {'value' if a.ndim == 0 else 'diagonal entry'} {low:g}; "
                              f"allowed: {what} ({kind})")
        if a.ndim == 0:
            return float(a)
    elif a.ndim == 2:
        if a.shape[0] != a.shape[1] or a.shape[0] == 0:
            raise InputError(f"{name} has shape {a.shape}; allowed: a square matrix, a diagonal vector or a scalar")
        scale = np.abs(a).max()
        if not np.allclose(a, a.T, rtol=0, atol=1e-12 * scale):
            raise InputError(f"{name} is not symmetric (max |{name} - {name}^T| = "
                              f"{np.abs(a - a.T).max():g}); allowed: a symmetric {kind} matrix")
        low = np.linalg.eigvalsh(a).min()
        tol = 1e-12 * scale   # rounding of eigvalsh on a PSD matrix
        if (strict and low <= tol) or (not strict and low < -tol):
            raise InputError(f"{name} has eigenvalue {low:g}; allowed: a {kind} matrix "
                              f"(all eigenvalues {'> 0' if strict else '>= 0'})")
    else:
        raise InputError(f"{name} has {a.ndim} dimensions; allowed: a scalar, a diagonal vector or a square matrix")
    a.setflags(write=False)
    return a


def _weight_matrix(name: str, w, n: int) -> np.ndarray:
    """The n x n matrix of a scalar (w I), diagonal vector or matrix weight."""
    a = np.asarray(w, dtype=float)
    if a.ndim == 0:
        return float(a) * np.eye(n)
    if a.shape[0] != n:
        raise InputError(f"{name} has shape {a.shape} but the Jacobian needs {n} x {n}; "
                       f"allowed: a scalar, length-{n} diagonal or {n} x {n} matrix")
    return np.diag(a) if a.ndim == 1 else a


def _weighted(Q, J: np.ndarray) -> np.ndarray:
    """``Q @ J`` for a scalar, diagonal-vector or matrix Q (no identity built for a scalar)."""
    a = np.asarray(Q, dtype=float)
    if a.ndim == 0:
        return float(a) * J
    if a.shape[0] != J.shape[0]:
        raise InputError(f"Q has shape {a.shape} but the Jacobian has {J.shape[0]} rows; allowed: a "
                       f"scalar, length-{J.shape[0]} diagonal or {J.shape[0]} x {J.shape[0]} matrix")
    return a[:, None] * J if a.ndim == 1 else a @ J


def _jacobian(J) -> np.ndarray:
    J = np.asarray(J, dtype=float)
    if J.ndim != 2 or J.shape[0] == 0 or J.shape[1] == 0 or J.shape[0] % 2:
        raise InputError(f"J has shape {J.shape}; allowed: (2M, n) with M >= 1 features and n >= 1 dofs")
    if not np.all(np.isfinite(J)):
        raise InputError("J contains non-finite entries; allowed: a finite image Jacobian")
    return J


def _features(name: str, x, n_rows: int) -> np.ndarray:
    """Flatten (M, 2) or (2M,) feature pixels to (2M,) in the Jacobian's row order."""
    a = np.asarray(x, dtype=float)
    if a.size != n_rows or a.ndim not in (1, 2) or (a.ndim == 2 and a.shape[1] != 2):
        raise InputError(f"{name} has shape {a.shape}; allowed: ({n_rows // 2}, 2) or ({n_rows},) to match J")
    a = a.reshape(-1)
    if not np.all(np.isfinite(a)):
        bad = sorted({int(i) // 2 for i in np.flatnonzero(~np.isfinite(a))})
        raise InputError(f"{name} is non-finite at feature(s) {bad}; allowed: finite pixels (a lost "
                       "feature must stop the loop, not reach the stage)")
    return a


def _check_period(T) -> float:
    try:
        t = float(T)
    except (TypeError, ValueError):
        raise InputError(f"T={T!r} is not a number; allowed: a finite period > 0 s") from None
    if not np.isfinite(t) or t <= 0:
        raise InputError(f"T={t!r} s; allowed: a finite period > 0 s")
    return t


@dataclass(frozen=True, eq=False)
class ControlledActiveVision:
    """The eq. (17) controller's design, validated at construction.

    Parameters
    ----------
    Q : float or array_like
        Feature-error weight: a scalar q (meaning q I), a length-2M diagonal or a
        symmetric positive semi-definite 2M x 2M matrix. Dimensionless.
    L : float or array_like
        Control weight: a scalar l (l I), a length-n diagonal or a symmetric positive
        definite n x n matrix, px^2 s^2/m^2 (see the module docstring).
    T : float
        Vision sampling period, s (> 0).
    v_max : float or array_like, optional
        Velocity limit per dof (m/s, rad/s for theta), > 0 (``inf`` means no limit);
        a scalar applies to every dof. None: no limit.

    Raises
    ------
    InputError
        Naming the weight, its offending eigenvalue or shape, and what is allowed.

    Examples
    --------
    >>> import numpy as np
    >>> law = ControlledActiveVision(Q=75.0, L=1e8, T=1 / 30, v_max=5e-3)
    >>> J = np.array([[100 / 87.5e-6, 0.0], [0.0, -100 / 87.5e-6]])   # one feature, x, y at 100X
    >>> u = control_input(law, J, [[369.5, 239.5]], [[319.5, 239.5]])   # 50 px to the right
    >>> bool(u[0] < 0 and abs(u[1]) < 1e-15)
    True
    """

    Q: object
    L: object
    T: float
    v_max: object = field(default=None)

    def __post_init__(self):
        object.__setattr__(self, "Q", _check_weight("Q", self.Q, strict=False))
        object.__setattr__(self, "L", _check_weight("L", self.L, strict=True))
        object.__setattr__(self, "T", _check_period(self.T))
        if self.v_max is not None:
            v = np.array(self.v_max, dtype=float)
            if v.ndim > 1 or v.size == 0 or np.any(np.isnan(v)) or np.any(v <= 0):
                raise InputError(f"v_max={np.asarray(self.v_max).tolist()!r}; allowed: None, a scalar or a "
                                  "per-dof vector of limits > 0 (inf for none)")
            v.setflags(write=False)
            object.__setattr__(self, "v_max", float(v) if v.ndim == 0 else v)

    def gain(self, J) -> np.ndarray:
        """The eq. (17) gain ``K`` (n x 2M) of this design for the Jacobian ``J``."""
        return gain_matrix(J, self.Q, self.L, self.T)


def image_space_weight(J, l) -> np.ndarray:
    """Control weight measured in the image: ``L = diag(sqrt(l)) J^T J diag(sqrt(l))`` (px^2 s^2/m^2).

    ``l`` (s^2) is a scalar or one value per dof. With a scalar ``l`` and Q = q I the
    eq. 17 loop has the single pole ``l / (T^2 q + l)`` whatever the magnification
    (see the module docstring). J must have full column rank (the dofs must be visible).
    """
    J = _jacobian(J)
    n = J.shape[1]
    lv = np.broadcast_to(np.asarray(l, dtype=float), (n,))
    if not np.all(np.isfinite(lv)) or lv.min() <= 0:
        raise InputError(f"l = {np.asarray(l).tolist()}: allowed: values > 0 (L is positive definite)")
    s = np.sqrt(lv)
    L = (J.T @ J) * np.outer(s, s)
    if np.linalg.matrix_rank(J) < n:
        raise InputError(f"the Jacobian ({J.shape[0]}x{n}) is rank deficient: some controlled dof does not move "
                          f"any feature, so an image-space weight L = l J^T J is singular")
    return L


def gain_matrix(J, Q, L, T) -> np.ndarray:
    """Eq. (17) as a gain: ``K = (T J^T Q T J + L)^-1 T J^T Q``, so ``u = -K (x - x_D)``.

    Parameters
    ----------
    J : array_like, shape (2M, n)
        Image (or stage) Jacobian, px per unit of each dof.
    Q, L : float or array_like
        Weights as in :class:`ControlledActiveVision` (scalar, diagonal vector or matrix);
        not re-validated here beyond shape (the class validates them).
    T : float
        Sampling period, s.

    Returns
    -------
    numpy.ndarray, shape (n, 2M)
        Computed with a linear solve (no explicit inverse). Units: (m/s)/px.
    """
    J = _jacobian(J)
    T = _check_period(T)
    QJ = _weighted(Q, J)                       # Q symmetric: J^T Q = (Q J)^T
    A = T * T * (J.T @ QJ) + _weight_matrix("L", L, J.shape[1])
    return np.linalg.solve(A, T * QJ.T)


def limit_velocity(u, v_max) -> np.ndarray:
    """Scale the whole command so no dof exceeds its limit: ``u / max(1, max_i |u_i|/v_max_i)``.

    Keeps the direction of ``u``; ``v_max`` is None (no limit), a scalar or one limit per dof.
    """
    u = np.asarray(u, dtype=float)
    if v_max is None:
        return u
    v = np.asarray(v_max, dtype=float)
    if v.ndim == 1 and v.shape != u.shape:
        raise InputError(f"v_max has {v.size} limits but u has {u.size} dofs; allowed: a scalar or {u.size} limits")
    ratio = (np.abs(u) / v).max()
    return u / ratio if ratio > 1.0 else u


def control_input(law: ControlledActiveVision, J, x, x_desired_next) -> np.ndarray:
    """Eq. (17): ``u(k) = -(T J^T Q T J + L)^-1 T J^T Q [x(k) - x_D(k+1)]``, velocity-limited.

    Parameters
    ----------
    law : ControlledActiveVision
    J : array_like, shape (2M, n)
        Jacobian at frame k (rows x_1, y_1, x_2, ...), px/m (px/rad).
    x, x_desired_next : array_like, shape (M, 2) or (2M,)
        Measured features x(k) and the desired features x_D(k+1), pixels; a constant
        target is simply passed every frame.

    Returns
    -------
    numpy.ndarray, shape (n,)
        Stage velocity command, m/s (rad/s). Non-finite inputs (a lost feature) raise
        :class:`InputError` instead of producing a NaN command.
    """
    J = _jacobian(J)
    e = _features("x", x, J.shape[0]) - _features("x_desired_next", x_desired_next, J.shape[0])
    return limit_velocity(-(law.gain(J) @ e), law.v_max)
