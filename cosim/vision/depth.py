"""Dense depth from a focal stack: the focus curve's peak per pixel (section 4, Figure 6).

For every pixel, the focus measures ``F_k`` of its window in the K frames of a stack
(:func:`microservo.cosim.vision.focus.focus_measure`) form a *focus curve* over the stage positions
``z_k``. The depth of the pixel is the stage z at which that curve peaks:

``"argmax"``
    ``z_i`` with ``i = argmax_k F_k`` (resolution one step).
``"parabolic"``
    vertex of the parabola through ``(z_{i-1}, F_{i-1}), (z_i, F_i), (z_{i+1}, F_{i+1})``:
    ``z* = z_i - 1/2 [d_0^2 (F_i - F_{i+1}) - d_1^2 (F_i - F_{i-1})] / [d_0 (F_i - F_{i+1}) - d_1 (F_i - F_{i-1})]``
    with ``d_0 = z_i - z_{i-1}``, ``d_1 = z_i - z_{i+1}`` (any spacing; for a uniform step
    Δ it is ``z_i + Δ/2 (F_{i-1} - F_{i+1}) / (F_{i-1} - 2 F_i + F_{i+1})``).
``"gaussian"``
    Nayar & Nakagawa's Gaussian interpolation: the same vertex formula applied to
    ``ln F``, i.e. the mean of the Gaussian ``F(z) = F_p exp(-(z - z*)^2 / (2 s^2))`` through
    the three points. Exact when the focus curve is Gaussian. Where a neighbour is
    not positive (ln undefined) the parabolic vertex is used instead.

Interpolated peaks are clamped to ``[z_{i-1}, z_{i+1}]``.

Reliability
-----------
A pixel is unreliable (``reliable`` False, ``depth_m`` NaN) when
* its peak is at the first or last frame (the true focus may lie outside the stack),
* its curve is too flat: ``contrast = F_peak / median_k F_k < min_contrast``, the
  median being the upper middle value for an even K (a textureless window sees only
  read noise, whose measure does not depend on z, so its contrast stays near 1; see
  :data:`DEFAULT_MIN_CONTRAST`),
* it lies within ``border_px`` of the image edge (its window does not fit), or
* it has no texture at all: ``F_peak <= min_peak`` (an exactly uniform window gives
  ``F = 0`` in every frame).

Depth and surface height
------------------------
``depth_m`` is the **stage Z** of best focus, in the coordinates of ``z_m``. With the
camera's convention (:mod:`microservo.controllers.projection`: a part point at height ``h`` is
at ``Z_C = -(h + Z - focus_z)``), a point at height ``h`` is in focus when the stage
is at ``Z = focus_z - h``; so ``h = focus_z - depth`` (:func:`height_from_depth`):
the higher the surface, the lower the stage z of best focus. The files written by
:func:`write_depth_outputs` give z relative to the first frame (first frame at 0).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from microservo.controllers.focus_servo import parabola_vertex
from microservo.cosim.vision.focus import as_stack, focus_measure
from microservo.errors import InputError

INTERPOLATIONS: tuple[str, ...] = ("gaussian", "parabolic", "argmax")

#: Default peak/median contrast, per focus measure, below which a focus curve counts
#: as flat. Read noise alone (no texture, sigma = 2 grey levels, 15 px window, 16-30
#: frames) gives contrasts with medians 1.1-1.3 and maxima over 40 000 windows of
#: 2.2 (fft), 1.8 (tenengrad), 1.5 (variance, normalised variance) and 1.3 (sml:
#: an L1 measure, whose contrasts are all smaller); each default sits 20-40 % above
#: that maximum. Textured windows of the file serration in focus reach tens (sml: 2-3).
DEFAULT_MIN_CONTRAST: dict[str, float] = {"fft": 3.0, "tenengrad": 2.5, "variance": 2.0,
                                          "normalized_variance": 2.0, "sml": 1.6}
#: Threshold used when the measure is not named.
FALLBACK_MIN_CONTRAST = 3.0


@dataclass(frozen=True)
class DepthMap:
    """Per-pixel depth of best focus.

    Attributes
    ----------
    depth_m : ndarray (H, W) float64
        Stage z of best focus, metres, in the coordinates of ``z_m``; NaN where unreliable.
    reliable : ndarray (H, W) bool
        True where the focus curve has an interior, contrasted peak.
    peak_measure : ndarray (H, W) float32
        ``max_k F_k`` (units of the focus measure).
    contrast : ndarray (H, W) float32
        ``F_peak / median_k F_k`` (upper median for even K; inf where the median is 0
        and the peak is not).
    peak_index : ndarray (H, W) int
        Frame index of the curve's maximum.
    z_m : ndarray (K,)
        Stage z of each frame, metres.
    interpolation : str
    min_contrast : float
        Contrast threshold that was applied.
    fallback_count : int
        Pixels where Gaussian interpolation fell back to parabolic (non-positive neighbour).
    """

    depth_m: np.ndarray
    reliable: np.ndarray
    peak_measure: np.ndarray
    contrast: np.ndarray
    peak_index: np.ndarray
    z_m: np.ndarray
    interpolation: str
    min_contrast: float = FALLBACK_MIN_CONTRAST
    fallback_count: int = 0

    @property
    def coverage(self) -> float:
        """Fraction of pixels with a reliable depth."""
        return float(self.reliable.mean()) if self.reliable.size else 0.0


def check_z_positions(z_m, n_frames: int, *, name: str = "z_m") -> np.ndarray:
    """Validate stage positions of a stack: length ``n_frames``, finite, strictly increasing.

    Raises :class:`microservo.cosim.vision.InputError` naming a wrong length or a step of zero
    or negative size (with the index where it occurs).
    """
    z = np.asarray(z_m, dtype=float).ravel()
    if z.size != n_frames:
        raise InputError(
            f"{name}: has {z.size} z value{'s' if z.size != 1 else ''} but the stack has "
            f"{n_frames} frames; give one z per frame")
    if not np.isfinite(z).all():
        raise InputError(f"{name}: contains NaN or infinite values")
    steps = np.diff(z)
    if steps.size and (steps <= 0).any():
        i = int(np.argmax(steps <= 0))
        raise InputError(
            f"{name}: step {i} -> {i + 1} is {steps[i]:.6g} m (z {z[i]:.6g} -> {z[i + 1]:.6g}); "
            "z must increase strictly from frame to frame (step > 0)")
    return z


def uniform_z_positions(n_frames: int, step_m: float, start_m: float = 0.0) -> np.ndarray:
    """``z_k = start + k step`` for k = 0..n-1; the step must be positive and finite."""
    step = float(step_m)
    if not np.isfinite(step) or step <= 0:
        raise InputError(f"z step = {step_m!r} m: must be a positive, finite length")
    return start_m + step * np.arange(int(n_frames), dtype=float)


def depth_from_focus(measures, z_m, interpolation: str = "gaussian", *, method: str | None = None,
                     min_contrast: float | None = None, min_peak: float = 0.0, border_px: int = 0) -> DepthMap:
    """Depth of best focus per pixel from focus measures of a stack.

    Parameters
    ----------
    measures : array (K, H, W)
        Focus measure of every pixel's window in each frame (:func:`microservo.cosim.vision.focus.focus_measure`),
        K >= 3.
    z_m : array (K,)
        Stage z of each frame, metres, strictly increasing (any spacing).
    interpolation : {"gaussian", "parabolic", "argmax"}
        Peak estimator (module docstring).
    method : str, optional
        The focus measure that made ``measures``; picks the default ``min_contrast``
        (:data:`DEFAULT_MIN_CONTRAST`, else :data:`FALLBACK_MIN_CONTRAST`).
    min_contrast : float, optional
        Pixels whose ``F_peak / median F`` is below this are masked (too flat).
    min_peak : float
        Pixels whose ``F_peak <= min_peak`` are masked (no texture).
    border_px : int
        Pixels closer than this to the image edge are masked (pass ``window_px // 2``:
        there the window is mirrored, not centred on its pixel).

    Returns
    -------
    DepthMap

    Examples
    --------
    An exactly Gaussian focus curve peaking between frames is recovered exactly:

    >>> z = np.arange(10) * 8.6e-6
    >>> f = np.exp(-(z - 31.0e-6) ** 2 / (2 * (9e-6) ** 2))[:, None, None]
    >>> round(float(depth_from_focus(f, z).depth_m[0, 0]) * 1e6, 6)
    31.0
    """
    if interpolation not in INTERPOLATIONS:
        raise InputError(
            f"interpolation={interpolation!r}: allowed: {', '.join(INTERPOLATIONS)}")
    f = np.asarray(measures)
    if f.ndim == 2:
        f = f[None]
    if f.ndim != 3:
        raise InputError(f"measures: shape {f.shape} is not (K, H, W)")
    k = f.shape[0]
    if k < 3:
        raise InputError(
            f"stack: has {k} image{'s' if k != 1 else ''}; depth from focus needs at least 3 "
            "frames (a peak between two neighbours)")
    if not np.isfinite(f).all():
        raise InputError("measures: contain NaN or infinite values")
    if min_contrast is None:
        min_contrast = DEFAULT_MIN_CONTRAST.get(method, FALLBACK_MIN_CONTRAST)
    if not (np.isfinite(min_contrast) and min_contrast >= 1.0):
        raise InputError(f"min_contrast={min_contrast!r}: must be a finite number >= 1")
    z = check_z_positions(z_m, k)
    f = f.astype(np.float32, copy=False)

    idx = np.argmax(f, axis=0)
    peak = np.take_along_axis(f, idx[None], axis=0)[0]
    med = np.partition(f, k // 2, axis=0)[k // 2]  # the (upper) median; one partition, no mean of two
    with np.errstate(divide="ignore", invalid="ignore"):
        contrast = np.where(med > 0, peak / med, np.where(peak > 0, np.inf, 0.0)).astype(np.float32)
    interior = (idx > 0) & (idx < k - 1)
    reliable = interior & (contrast >= min_contrast) & (peak > min_peak)
    b = int(border_px)
    if b < 0:
        raise InputError(f"border_px={border_px!r}: must be >= 0 pixels")
    if b:
        reliable[:b] = reliable[-b:] = False
        reliable[:, :b] = reliable[:, -b:] = False

    fallback = 0
    if interpolation == "argmax":
        depth = z[idx]
    else:
        i = np.clip(idx, 1, k - 2)
        f0 = np.take_along_axis(f, (i - 1)[None], axis=0)[0].astype(float)
        f1 = np.take_along_axis(f, i[None], axis=0)[0].astype(float)
        f2 = np.take_along_axis(f, (i + 1)[None], axis=0)[0].astype(float)
        z0, z1, z2 = z[i - 1], z[i], z[i + 1]
        par = parabola_vertex(z0, z1, z2, f0, f1, f2)
        if interpolation == "parabolic":
            depth = par
        else:
            pos = (f0 > 0) & (f1 > 0) & (f2 > 0)
            with np.errstate(divide="ignore", invalid="ignore"):
                lg = parabola_vertex(z0, z1, z2, np.log(np.where(pos, f0, 1.0)), np.log(np.where(pos, f1, 1.0)),
                             np.log(np.where(pos, f2, 1.0)))
            depth = np.where(pos, lg, par)
            fallback = int((~pos & reliable).sum())
        depth = np.where(interior, depth, z[idx])
    depth = np.where(reliable, depth, np.nan)
    return DepthMap(depth_m=depth.astype(float), reliable=reliable, peak_measure=peak, contrast=contrast,
                    peak_index=idx, z_m=z, interpolation=interpolation,
                    min_contrast=float(min_contrast), fallback_count=fallback)


def height_from_depth(depth_m, focus_z_m: float = 0.0) -> np.ndarray:
    """Surface height ``h = focus_z - z_best`` (metres) from the stage z of best focus
    (camera convention, module docstring)."""
    return float(focus_z_m) - np.asarray(depth_m, dtype=float)


def depth_errors(depth_m, truth_m, mask=None) -> dict:
    """Error statistics of a depth map against ground truth over ``mask`` (default: finite pixels).

    Returns ``{"n", "rms_m", "bias_m", "median_abs_m", "p95_abs_m"}`` (metres; NaN when n = 0).
    """
    d = np.asarray(depth_m, float)
    t = np.asarray(truth_m, float)
    if d.shape != t.shape:
        raise InputError(f"truth_m: shape {t.shape} differs from the depth map's {d.shape}")
    m = np.isfinite(d) & np.isfinite(t)
    if mask is not None:
        m &= np.asarray(mask, bool)
    e = (d - t)[m]
    if e.size == 0:
        nan = float("nan")
        return {"n": 0, "rms_m": nan, "bias_m": nan, "median_abs_m": nan, "p95_abs_m": nan}
    return {"n": int(e.size), "rms_m": float(np.sqrt(np.mean(e ** 2))), "bias_m": float(e.mean()),
            "median_abs_m": float(np.median(np.abs(e))), "p95_abs_m": float(np.percentile(np.abs(e), 95))}


# --------------------------------------------------------------------------- writers


def depth_from_stack(frames, z_m, *, optics, method: str, interpolation: str, window_px: int,
                     min_contrast: float | None = None):
    """Focus measure (:func:`microservo.cosim.vision.focus.focus_measure`) then depth map
    (:func:`depth_from_focus`) of one stack of frames at the stage z ``z_m`` (m)."""
    stack = as_stack(frames, min_frames=3)
    measures = focus_measure(stack, method, window_px=window_px, optics=optics)
    return depth_from_focus(measures, z_m, interpolation, method=method, min_contrast=min_contrast,
                            border_px=window_px // 2)
