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

What Table 1's Q values imply
-----------------------------
For a pure translation (one axis, J = m/s px/m) the closed-loop error obeys
``e(k+1) = p e(k)`` with ``p = L / (T^2 J^2 Q + L)`` (:func:`translation_pole`).
With T = 1/30 s, s = 87.5 um and Table 1's Q = 90, 75, 100, 75 at 20X, 100X,
200X, 500X, T^2 J^2 Q = 5.2e9, 1.1e11, 5.8e11, 2.7e12 px^2 s^2/m^2: J^2 spans a
factor 625 and the Q adjustments (0.75-1.0 relative) compensate none of it, so one
L cannot give the same pole at all four objectives (L = 1e8 gives p = 0.019,
9e-4, 1.7e-4, 4e-5). The paper's near-equal ~0.1 s settling therefore means
L << T^2 J^2 Q at every objective: the loop is nearly deadbeat (p ~ 0) everywhere
and settling is set by the latency, the stage dynamics and its velocity limits (a
deadbeat 50 px step asks 6.6 mm/s at 20X, 0.26 mm/s at 500X: the paper's "mm/s
range"). Were J in px/um instead, T^2 J^2 Q would be 5e-3 ... 2.7 and an L of
order 1 would make 20X far slower than 500X, which the paper does not report.

The paper's units: L weighs the command in image units
------------------------------------------------------
There is one reading of the paper under which one L *does* give the same pole at
every objective with Table 1's Q: the control energy is measured in the image,
on the feature velocity the command produces, ``(J u)^T (J u)`` summed over the
features, i.e. ``L = l J^T J`` (:func:`image_space_weight`; ``l`` in s^2). Then
eq. 17 becomes a scaled pseudo-inverse law, ``u = -(T q / (T^2 q + l)) J^+ e``
for Q = q I, and every error mode has the pole ``p = l / (T^2 q + l)``, free of
magnification and feature count. With T = 1/30 s and l = 0.02 s^2, Table 1's
Q = 90, 75, 100, 75 give p = 0.167, 0.194, 0.153, 0.194: a first-order
(critically damped) response that enters the 2 % band at the third frame,
0.1 s, at all four objectives -- the paper's Figure 5 -- and Q's "relatively
small adjustments" move p only by a few hundredths. microservo's scenarios give
``controller.l`` in these units.

Velocity limit
--------------
``v_max`` (per dof, m/s or rad/s) is applied by scaling the whole vector,
``u <- u / max(1, max_i |u_i| / v_max_i)``, so the commanded direction in
dof space is kept (per-axis clipping would bend a diagonal move).

The tracker deadband lives in :mod:`microservo.controllers.deadband`; apply it to the error
and pass that to :func:`control_from_error`.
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
    ratio = np.max(np.abs(u) / v)
    return u / ratio if ratio > 1.0 else u


def control_from_error(law: ControlledActiveVision, J, error_px) -> np.ndarray:
    """Eq. (17) from a feature error ``e = x(k) - x_D(k+1)`` (px, (M, 2) or (2M,)): ``u = -K e``,
    velocity-limited (:func:`limit_velocity`). Returns shape (n,), m/s (rad/s)."""
    J = _jacobian(J)
    e = _features("error_px", error_px, J.shape[0])
    return limit_velocity(-(law.gain(J) @ e), law.v_max)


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


def discrete_model(x, J, u, T) -> np.ndarray:
    """Eq. (15): ``x(k+1) = x(k) + T J u(k)`` (px); ``x`` as (M, 2) or (2M,), shape kept."""
    J = _jacobian(J)
    xa = np.asarray(x, dtype=float)
    flat = _features("x", xa, J.shape[0])
    u = np.asarray(u, dtype=float)
    if u.shape != (J.shape[1],):
        raise InputError(f"u has shape {u.shape}; allowed: ({J.shape[1]},) to match J")
    return (flat + _check_period(T) * (J @ u)).reshape(xa.shape)


def closed_loop_matrix(J, K, T) -> np.ndarray:
    """Error transition of the ideal loop (eq. 15 plant, no latency): ``e(k+1) = (I - T J K) e(k)``.

    Shape (2M, 2M). Its eigenvalues are the closed-loop poles; for M features under
    a pure translation they are :func:`translation_pole` per axis (with J^2 summed over
    the features) and 1 for the 2M - n feature combinations the dofs cannot move.
    """
    J = _jacobian(J)
    K = np.asarray(K, dtype=float)
    if K.shape != (J.shape[1], J.shape[0]):
        raise InputError(f"K has shape {K.shape}; allowed: ({J.shape[1]}, {J.shape[0]}) to match J")
    return np.eye(J.shape[0]) - _check_period(T) * (J @ K)


def translation_pole(J_px_per_m, Q, L, T):
    """Closed-loop error pole of one translation axis: ``p = L / (T^2 J^2 Q + L)``.

    ``J_px_per_m`` = m/s (px/m), ``Q`` (dimensionless), ``L`` (px^2 s^2/m^2), ``T`` (s);
    numpy-broadcast. For M features with the same row, use ``J^2 -> M J^2``.
    """
    a = np.asarray(T, float) ** 2 * np.asarray(J_px_per_m, float) ** 2 * np.asarray(Q, float)
    return np.asarray(L, float) / (a + np.asarray(L, float))


def control_weight_for_pole(pole, J_px_per_m, Q, T):
    """Inverse of :func:`translation_pole`: the ``L = p T^2 J^2 Q / (1 - p)`` giving pole ``p`` in (0, 1)."""
    p = np.asarray(pole, float)
    if np.any(~(p > 0) | ~(p < 1)):
        raise InputError(f"pole={p.tolist()!r}; allowed: 0 < pole < 1 (L must be positive, the loop stable)")
    return p * np.asarray(T, float) ** 2 * np.asarray(J_px_per_m, float) ** 2 * np.asarray(Q, float) / (1 - p)
