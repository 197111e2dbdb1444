"""Inverse-compositional Lucas-Kanade: sub-pixel template alignment by Gauss-Newton on the SSD.

The warp ``W(x; p)`` maps template coordinates ``x`` (relative to the template's
centre) into an image: a translation, ``p = (t_x, t_y)``, ``W = x + t``, or a rigid
motion, ``p = (t_x, t_y, theta)``, ``W = R(theta) x + t``. Inverse-compositional LK
(Baker and Matthews 2004) minimises

.. math:: \\sum_x [I(W(x; p)) - T(x)]^2

by linearising the template side at ``p = 0``: each iteration takes

.. math:: \\Delta p = H^{-1} \\sum_x [\\nabla T \\, \\partial W/\\partial p]^T [I(W(x; p)) - T(x)],
          \\qquad H = \\sum_x [\\nabla T \\, \\partial W/\\partial p]^T [\\nabla T \\, \\partial W/\\partial p],

and updates ``W <- W o W(dp)^-1``. The steepest-descent images
``SD = grad T dW/dp`` and the gain ``G = H^-1 SD^T`` depend on the template only
and are computed once (:func:`prepare_gain`); an iteration is one warp of the
image and one product ``G e``.

With ``dW/dp`` at ``p = 0`` equal to ``[[1, 0, -v], [0, 1, u]]`` for a template
point ``(u, v)``, the steepest-descent images are ``g_x``, ``g_y`` and
``-v g_x + u g_y``. For the rigid update the composition gives
``theta' = theta - d_theta`` and ``t' = t - R(theta') dt``; for a translation it
is ``t' = t - dt``.

**Similarity warp.** ``p = (t_x, t_y, a, b)``, ``W = [[1 + a, -b], [b, 1 + a]] x + t``: a
rotation and a scale (``dW/dp`` at 0 adds ``u g_x + v g_y`` for ``a``); the state is kept as
the matrix ``M`` and the update is ``M' = M D^-1``, ``t' = t - M' d`` for ``W(dp) = D x + d``
(:func:`refine_warp`, which also does the rigid warp with the matrix ``D = R(d_theta)``).

**Gain and bias** (``appearance``). The image may be the template seen under another lamp:
``I(W(x; p)) = (1 + g) T(x) + b``. The project-out method (Hager and Belhumeur 1998; Baker
and Matthews 2004, part 3) minimises the error left after the best gain and bias are
fitted: the steepest-descent images are projected orthogonal to the span of ``{1, T}``
(:func:`prepare_gain` with ``appearance=True``), so ``dp = G e`` ignores gain and bias, and
the error's coefficients on that span give ``g`` and ``b``. As the image's gradients are
``(1 + g)`` times the template's, the update is divided by ``1 + g`` (clamped to
:data:`GAIN_RANGE`). The residual reported is the projected error's mean square divided by
``(1 + g)^2`` (grey levels^2 of the template), and ``1 + g`` is returned: a flat occluder
or an inverted patch fits with a gain near 0 or below, which the tracker reports as lost.

Units: positions in pixels as (column, row), (0, 0) the centre of the top-left
pixel of the image sampled; angles in radians from +column towards +row;
residuals are mean squared differences per template pixel (grey levels^2).
Images are sampled bilinearly. All features in a call iterate together, each
with its own template, gain and image patch.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from microservo.native import lk_translation as _compiled

__all__ = ["template_grid", "central_gradients", "prepare_gain", "appearance_basis", "refine_translation",
           "refine_rigid", "refine_warp", "GAIN_RANGE", "WARP_PARAMS"]

#: Least and largest image/template gain ``1 + g`` that the update is divided by (appearance mode).
GAIN_RANGE = (0.25, 4.0)
#: Parameters of each warp: translation (t_x, t_y), rigid (+ theta), similarity (+ a, b).
WARP_PARAMS = {"translation": 2, "rigid": 3, "similarity": 4}


def template_grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Template pixel coordinates relative to the template's centre, row-major, px.

    Returns
    -------
    u, v : ndarray (size * size,)
        Column and row offsets, from ``-(size - 1) / 2`` to ``(size - 1) / 2``.
    """
    h = (size - 1) / 2.0
    v, u = np.mgrid[0:size, 0:size].astype(np.float64) - h
    return u.ravel(), v.ravel()


def central_gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference gradients of the interior of ``image`` (1 px border dropped).

    ``g_x = (I[r, c + 1] - I[r, c - 1]) / 2``, ``g_y = (I[r + 1, c] - I[r - 1, c]) / 2``,
    grey levels per pixel, each of shape ``(H - 2, W - 2)``.
    """
    gx = 0.5 * (image[1:-1, 2:] - image[1:-1, :-2])
    gy = 0.5 * (image[2:, 1:-1] - image[:-2, 1:-1])
    return gx, gy


def appearance_basis(template: np.ndarray) -> np.ndarray:
    """Orthonormal basis ``(2, t * t)`` of the span of ``{1, T}`` (bias, gain) of a template (any shape):
    the constant image and the mean-removed template, each of unit norm. A flat template has
    no gain direction: its second row is then zero."""
    t = np.asarray(template, np.float64).ravel()
    one = np.full(t.size, 1.0 / math.sqrt(t.size))
    tc = t - t.mean()
    nrm = float(np.sqrt(tc @ tc))
    return np.stack([one, tc / nrm if nrm > 0 else np.zeros_like(tc)])


def prepare_gain(grad_x: np.ndarray, grad_y: np.ndarray, rotation: bool = False, *, warp: str | None = None,
                 appearance: np.ndarray | None = None) -> np.ndarray:
    """Gauss-Newton gain ``G = H^-1 SD^T`` of a square template from its gradients.

    Parameters
    ----------
    grad_x, grad_y : ndarray (t, t)
        Template gradients (grey levels / px), e.g. from :func:`central_gradients`.
    rotation : bool
        Rigid warp (``t_x, t_y, theta``) instead of a translation (when ``warp`` is not given).
    warp : {"translation", "rigid", "similarity"}, optional
        The warp (module docstring); overrides ``rotation``.
    appearance : ndarray (2, t * t), optional
        :func:`appearance_basis` of the template: the steepest-descent images are projected
        orthogonal to it (gain and bias; module docstring).

    Returns
    -------
    ndarray (k, t * t), float64
        ``k = 2`` (translation), 3 (rigid) or 4 (similarity); ``dp = G @ e`` for the error image
        ``e = I(W(x; p)) - T(x)`` flattened row-major.

    Raises
    ------
    numpy.linalg.LinAlgError
        ``H`` is singular (a template without texture in some direction).
    """
    warp = warp or ("rigid" if rotation else "translation")
    if warp not in WARP_PARAMS:
        raise ValueError(f"warp={warp!r}; one of {', '.join(WARP_PARAMS)}")
    gxr, gyr = grad_x.ravel(), grad_y.ravel()
    cols = [gxr, gyr]
    if warp != "translation":
        u, v = template_grid(grad_x.shape[0])
        if warp == "similarity":
            cols.append(u * gxr + v * gyr)
        cols.append(-v * gxr + u * gyr)
    sd = np.stack(cols, axis=1)  # steepest-descent images, dW/dp at p = 0
    if appearance is not None:
        sd = sd - appearance.T @ (appearance @ sd)
    return np.linalg.solve(sd.T @ sd, sd.T)


def refine_translation(patches: np.ndarray, templates: np.ndarray, gains: np.ndarray, centres,
                       iterations: int, tolerance_px: float, border_px: int = 0,
                       first_step_px: float | None = None, first_residual: float = math.inf,
                       appearance: np.ndarray | None = None):
    """Translation IC-LK of ``N`` templates, each in its own image patch.

    The warped image is one bilinear ``t x t`` sub-pixel patch per feature and
    iteration (``cv2.getRectSubPix``, single-precision weights). A feature stops
    once its update moves it less than ``tolerance_px``, or when the template
    with its bilinear neighbours would reach within ``border_px`` of its patch's
    edge (it is then not inside).

    Parameters
    ----------
    patches : ndarray (N, H, W), float32 (other dtypes are converted)
        Image patch of each feature (pre-smoothed like its template).
    templates : ndarray (N, t * t), float
        Templates, row-major.
    gains : ndarray (N, 2, t * t)
        Gains from :func:`prepare_gain`.
    centres : ndarray (N, 2)
        Starting template centres in patch coordinates (px).
    iterations : int
        Iterations at most.
    tolerance_px : float
        Convergence threshold on the update's length (px).
    border_px : int
        Pixels along each patch edge that must not be read (e.g. where a
        smoothing filter saw the patch border).
    first_step_px : float, optional
        When given, a feature whose first update exceeds this on either axis, or
        whose residual at its start exceeds ``first_residual``, stops after that
        first update, unconverged unless the update was under ``tolerance_px``.
    first_residual : float
        See ``first_step_px`` (grey levels^2).
    appearance : ndarray (N, 2, t * t), optional
        Each template's :func:`appearance_basis`, with ``gains`` prepared with it: gain
        and bias are fitted (module docstring) and the gains ``1 + g`` are returned too.

    Returns
    -------
    centres : ndarray (N, 2)
        Template centres after the last update (px, patch coordinates).
    residuals : ndarray (N,)
        Mean squared difference at the last warp sampled (grey levels^2); NaN
        where not inside.
    inside : ndarray of bool (N,)
    converged : ndarray of bool (N,)
        The last update was under ``tolerance_px``.
    gain : ndarray (N,)
        Only with ``appearance``: ``1 + g`` at the last warp sampled (NaN where not inside).
    """
    n, t = _check_translation_args(patches, templates, gains, centres)
    patches = np.asarray(patches, dtype=np.float32)
    if n == 0:
        empty = (np.empty((0, 2)), np.empty(0), np.empty(0, bool), np.empty(0, bool))
        return empty if appearance is None else empty + (np.empty(0),)
    if appearance is None and _compiled.available():  # one C call (microservo.native.lk_translation)
        got = _compiled.refine(patches, templates, gains, centres, iterations, tolerance_px, border_px,
                               first_step_px, first_residual)
        if got is not None:
            return got
    half = (t - 1) / 2.0
    lo = border_px  # first readable pixel of a patch
    hi_x = patches.shape[2] - 1 - border_px - t  # last top-left floor() whose +1 neighbour is readable
    hi_y = patches.shape[1] - 1 - border_px - t
    c = np.array(centres, dtype=float)  # a copy
    inside = np.ones(n, bool)
    conv = np.zeros(n, bool)
    res = np.full(n, np.nan)
    active = list(range(n))  # features still iterating
    tol2 = tolerance_px ** 2
    warped = np.empty((n, t, t), np.float32)
    flat_w = warped.reshape(n, -1)
    size = (t, t)
    if appearance is not None:
        return _refine_translation_appearance(patches, templates, gains, c, iterations, tolerance_px, lo, hi_x,
                                              hi_y, half, first_step_px, first_residual, appearance, warped)
    n_px = templates.shape[1]
    get_sub_pix, cv_32f = cv2.getRectSubPix, cv2.CV_32F
    for it in range(iterations):
        cl = c.tolist()
        k = []
        for j in active:
            x, y = cl[j]
            if _readable(x - half, lo, hi_x) and _readable(y - half, lo, hi_y):
                get_sub_pix(patches[j], size, (x, y), warped[j], cv_32f)
                k.append(j)
            else:
                inside[j] = False
        if not k:
            break
        if len(k) == n:
            e = flat_w - templates
            dp = np.matmul(gains, _f64(e)[:, :, None])[:, :, 0]
            r = np.einsum("np,np->n", e, e) / n_px
            res[:] = r
            c -= dp
        else:
            ka = np.array(k)
            e = flat_w[ka] - templates[ka]
            dp = np.matmul(gains[ka], _f64(e)[:, :, None])[:, :, 0]
            r = np.einsum("np,np->n", e, e) / n_px
            res[ka] = r
            c[ka] -= dp
        # the stopping rules on floats: |dp|^2 as einsum("nk,nk->n") sums it (dx dx + dy dy), the
        # first-update test by abs and max, which are exact
        if it == 0 and first_step_px is not None:
            active = []
            for j, (dx, dy), rj in zip(k, dp.tolist(), r.tolist()):
                if dx * dx + dy * dy < tol2:
                    conv[j] = True
                elif not (max(abs(dx), abs(dy)) > first_step_px or rj > first_residual):
                    active.append(j)
        else:
            active = []
            for j, (dx, dy) in zip(k, dp.tolist()):
                if dx * dx + dy * dy < tol2:
                    conv[j] = True
                else:
                    active.append(j)
        if not active:
            break
    res[~inside] = np.nan
    return c, res, inside, conv


def _check_translation_args(patches, templates, gains, centres) -> tuple[int, int]:
    """``(N, t)`` of :func:`refine_translation`'s arguments, or ValueError naming the one whose shape does not
    fit: ``patches`` (N, H, W) at least ``t + 2`` px on a side, ``templates`` (N, t t), ``gains`` (N, 2, t t),
    ``centres`` (N, 2)."""
    p, tm, g, c = (np.shape(a) for a in (patches, templates, gains, centres))
    n = tm[0] if len(tm) == 2 else -1
    t = math.isqrt(tm[1]) if len(tm) == 2 else 0
    if n < 0 or t * t != tm[1] or t < 1:
        raise ValueError(f"templates have shape {tm}; (N, t*t) row-major square templates are required")
    for name, shape, want in (("gains", g, (n, 2, t * t)), ("centres", c, (n, 2))):
        if tuple(shape) != want:
            raise ValueError(f"{name} have shape {shape}; {want} for {n} templates of {t} x {t} px are required")
    if len(p) != 3 or p[0] != n or p[1] < t + 2 or p[2] < t + 2:
        raise ValueError(f"patches have shape {p}; ({n}, H, W) with H, W >= {t + 2} for {n} templates of {t} x {t} "
                         "px are required")
    return n, t


def _readable(top_left: float, lo: int, hi: int) -> bool:
    """Whether a sample whose top-left corner is at ``top_left`` (px) lies within ``[lo, hi]`` after floor(); a
    NaN or infinite position (a patch of NaN pixels moves the warp there) is not."""
    return math.isfinite(top_left) and lo <= math.floor(top_left) <= hi


def _f64(a: np.ndarray) -> np.ndarray:
    """``a`` as float64: itself when it is (float64 templates make the error float64), else a copy."""
    return a if a.dtype == np.float64 else a.astype(np.float64)


def _photometric(e: np.ndarray, appearance: np.ndarray, tnorm: np.ndarray, n_px: int):
    """Gain ``1 + g`` and the normalised residual of error images ``e`` (M, P) (module docstring)."""
    lam = np.einsum("mkp,mp->mk", appearance, e)
    gain = 1.0 + lam[:, 1] / tnorm
    left = np.maximum(np.einsum("mp,mp->m", e, e) - lam[:, 0] ** 2 - lam[:, 1] ** 2, 0.0)
    g_safe = np.clip(gain, *GAIN_RANGE)
    return gain, g_safe, left / n_px / (g_safe * g_safe)


def _template_norms(templates: np.ndarray, appearance: np.ndarray) -> np.ndarray:
    """``||T - mean T||`` of each template, from its basis: ``T . a_2`` (0 for a flat one, kept > 0)."""
    return np.maximum(np.einsum("np,np->n", templates.astype(np.float64), appearance[:, 1]), 1e-12)


def _refine_translation_appearance(patches, templates, gains, c, iterations, tolerance_px, lo, hi_x, hi_y, half,
                                   first_step_px, first_residual, appearance, warped):
    """:func:`refine_translation` with gain and bias fitted (its ``appearance`` case)."""
    n, t = len(templates), warped.shape[1]
    flat_w = warped.reshape(n, -1)
    inside = np.ones(n, bool)
    conv = np.zeros(n, bool)
    res = np.full(n, np.nan)
    gain_out = np.full(n, np.nan)
    tnorm = _template_norms(templates, appearance)
    active = list(range(n))
    tol2 = tolerance_px ** 2
    for it in range(iterations):
        cl = c.tolist()
        k = []
        for j in active:
            x, y = cl[j]
            if _readable(x - half, lo, hi_x) and _readable(y - half, lo, hi_y):
                cv2.getRectSubPix(patches[j], (t, t), (x, y), warped[j], cv2.CV_32F)
                k.append(j)
            else:
                inside[j] = False
        if not k:
            break
        ka = np.array(k)
        e = (flat_w[ka] - templates[ka]).astype(np.float64)
        gain, g_safe, r = _photometric(e, appearance[ka], tnorm[ka], e.shape[1])
        dp = np.matmul(gains[ka], e[:, :, None])[:, :, 0] / g_safe[:, None]
        res[ka] = r
        gain_out[ka] = gain
        c[ka] -= dp
        moving = (np.einsum("nk,nk->n", dp, dp) >= tol2).tolist()
        for j, mv in zip(k, moving):
            if not mv:
                conv[j] = True
        if it == 0 and first_step_px is not None:
            far = ((np.abs(dp).max(axis=1) > first_step_px) | (r > first_residual)).tolist()
            moving = [mv and not fa for mv, fa in zip(moving, far)]
        active = [j for j, mv in zip(k, moving) if mv]
        if not active:
            break
    res[~inside] = np.nan
    gain_out[~inside] = np.nan
    return c, res, inside, conv, gain_out


def refine_warp(patches: np.ndarray, templates: np.ndarray, gains: np.ndarray, centres, matrices,
                iterations: int, tolerance_px: float, border_px: int = 0, first_step_px: float | None = None,
                first_residual: float = math.inf, warp: str = "similarity", appearance: np.ndarray | None = None):
    """Rigid or similarity IC-LK, ``W(x; p) = M x + t``, of ``N`` templates, each in its own patch.

    The arguments and stopping rules are those of :func:`refine_rigid`, with ``gains`` of
    shape ``(N, k, t * t)`` for ``warp`` (:data:`WARP_PARAMS`) and the state given as the
    2x2 matrices ``M`` (``matrices``, (N, 2, 2): ``s R(theta)``) instead of angles; with
    ``appearance`` as in :func:`refine_translation`.

    Returns
    -------
    centres, matrices, residuals, inside, converged, gain
        ``matrices`` (N, 2, 2) after the last update; ``gain`` ``1 + g`` (ones without
        ``appearance``; NaN where not inside).
    """
    c = np.array(centres, dtype=float)
    mat = np.array(matrices, dtype=float).reshape(-1, 2, 2)
    n = len(templates)
    u, v = template_grid(math.isqrt(templates.shape[1]))
    ph, pw = patches.shape[1:]
    flat = patches.ravel()
    lo = border_px
    hi_x, hi_y = pw - 2 - border_px, ph - 2 - border_px
    inside = np.ones(n, bool)
    res = np.full(n, np.nan)
    gain_out = np.ones(n) if appearance is None else np.full(n, np.nan)
    conv = np.zeros(n, bool)
    tnorm = _template_norms(templates, appearance) if appearance is not None else None
    k = np.arange(n)
    tol2 = tolerance_px ** 2
    tmpl64 = templates.astype(np.float64)
    for it in range(iterations):
        m = mat[k]
        x = c[k, 0, None] + m[:, 0, 0, None] * u + m[:, 0, 1, None] * v
        y = c[k, 1, None] + m[:, 1, 0, None] * u + m[:, 1, 1, None] * v
        good = (x.min(1) >= lo) & (np.floor(x.max(1)) <= hi_x) & (y.min(1) >= lo) & (np.floor(y.max(1)) <= hi_y)
        if not good.all():
            inside[k[~good]] = False
            k, x, y = k[good], x[good], y[good]
            if not len(k):
                break
        x0, y0 = np.floor(x), np.floor(y)
        ax, ay = x - x0, y - y0
        q = (k[:, None] * ph + y0.astype(np.intp)) * pw + x0.astype(np.intp)
        i00, i01, i10, i11 = flat[q], flat[q + 1], flat[q + pw], flat[q + pw + 1]
        top = i00 + ax * (i01 - i00)
        e = top + ay * (i10 + ax * (i11 - i10) - top) - tmpl64[k]
        dp = np.matmul(gains[k], e[:, :, None])[:, :, 0]
        if appearance is None:
            res[k] = np.einsum("np,np->n", e, e) / e.shape[1]
        else:
            gain, g_safe, r = _photometric(e, appearance[k], tnorm[k], e.shape[1])
            dp = dp / g_safe[:, None]
            res[k] = r
            gain_out[k] = gain
        # W <- W o W(dp)^-1: M' = M D^-1, t' = t - M' d
        if warp == "rigid":
            cs, sn = np.cos(dp[:, 2]), np.sin(dp[:, 2])
            d_inv = np.stack([np.stack([cs, sn], -1), np.stack([-sn, cs], -1)], -2)
        else:
            a, b = 1.0 + dp[:, 2], dp[:, 3]
            det = a * a + b * b
            d_inv = np.stack([np.stack([a, b], -1), np.stack([-b, a], -1)], -2) / det[:, None, None]
        mat[k] = np.matmul(mat[k], d_inv)
        c[k] -= np.einsum("nij,nj->ni", mat[k], dp[:, :2])
        moving = dp[:, 0] ** 2 + dp[:, 1] ** 2 >= tol2
        conv[k[~moving]] = True
        if it == 0 and first_step_px is not None:
            moving &= (np.abs(dp[:, :2]).max(axis=1) <= first_step_px) & (res[k] <= first_residual)
        if not moving.any():
            break
        k = k[moving]
    res[~inside] = np.nan
    gain_out[~inside] = np.nan
    return c, mat, res, inside, conv, gain_out


def refine_rigid(patches: np.ndarray, templates: np.ndarray, gains: np.ndarray, centres, angles,
                 iterations: int, tolerance_px: float, border_px: int = 0,
                 first_step_px: float | None = None, first_residual: float = math.inf):
    """Rigid IC-LK, ``W(x; p) = R(theta) x + t``, of ``N`` templates, each in its own patch.

    The arguments and stopping rules are those of :func:`refine_translation`, with
    ``gains`` of shape ``(N, 3, t * t)`` and the update's length and ``first_step_px``
    taken over its translation part. The image is sampled at the rotated template
    grid by bilinear interpolation in double precision; a feature is inside while
    every sample keeps its bilinear neighbours ``border_px`` from its patch's edge.

    Parameters
    ----------
    angles : ndarray (N,)
        Starting rotation of each template (rad).

    Returns
    -------
    centres, angles, residuals, inside, converged
        As for :func:`refine_translation`, with each template's angle (rad) after
        the last update.
    """
    c = np.array(centres, dtype=float)
    a = np.array(angles, dtype=float)
    n = len(templates)
    u, v = template_grid(math.isqrt(templates.shape[1]))
    ph, pw = patches.shape[1:]
    flat = patches.ravel()
    lo = border_px  # floor() range whose bilinear neighbours are readable
    hi_x, hi_y = pw - 2 - border_px, ph - 2 - border_px
    inside = np.ones(n, bool)
    res = np.full(n, np.nan)
    conv = np.zeros(n, bool)
    k = np.arange(n)
    tol2 = tolerance_px ** 2
    for it in range(iterations):
        cs, sn = np.cos(a[k])[:, None], np.sin(a[k])[:, None]
        x = c[k, 0, None] + cs * u - sn * v
        y = c[k, 1, None] + sn * u + cs * v
        good = (x.min(1) >= lo) & (np.floor(x.max(1)) <= hi_x) & (y.min(1) >= lo) & (np.floor(y.max(1)) <= hi_y)
        if not good.all():
            inside[k[~good]] = False
            k, x, y = k[good], x[good], y[good]
            if not len(k):
                break
        x0, y0 = np.floor(x), np.floor(y)
        ax, ay = x - x0, y - y0
        q = (k[:, None] * ph + y0.astype(np.intp)) * pw + x0.astype(np.intp)
        i00, i01, i10, i11 = flat[q], flat[q + 1], flat[q + pw], flat[q + pw + 1]
        top = i00 + ax * (i01 - i00)
        e = top + ay * (i10 + ax * (i11 - i10) - top) - templates[k]
        res[k] = np.einsum("np,np->n", e, e) / e.shape[1]
        dp = np.matmul(gains[k], e[:, :, None])[:, :, 0]
        # W <- W o W(dp)^-1: theta' = theta - dtheta, t' = t - R(theta') dt
        a[k] -= dp[:, 2]
        cs, sn = np.cos(a[k]), np.sin(a[k])
        c[k, 0] -= cs * dp[:, 0] - sn * dp[:, 1]
        c[k, 1] -= sn * dp[:, 0] + cs * dp[:, 1]
        moving = dp[:, 0] ** 2 + dp[:, 1] ** 2 >= tol2
        conv[k[~moving]] = True
        if it == 0 and first_step_px is not None:
            moving &= (np.abs(dp[:, :2]).max(axis=1) <= first_step_px) & (res[k] <= first_residual)
        if not moving.any():
            break
        k = k[moving]
    res[~inside] = np.nan
    return c, a, res, inside, conv
