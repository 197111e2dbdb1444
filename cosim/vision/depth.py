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

Interpolated peaks are clamped to ``[z_{i-1}, z_{i+1}]``. :func:`depth_maps` gives the maps of
several interpolations of one stack from one pass (what they share computed once).

Reliability from the stack's own noise (``noise`` given; :func:`depth_from_stack` does it)
----------------------------------------------------------------------------------------
The noise of every pixel's focus curve is the stack's noise model
(:func:`microservo.cosim.vision.focus.focus_noise`: ``var(F) = var_floor + var_slope F``,
measured from the frames themselves). A pixel is kept when

* its peak is inside the stack: the maximum is not the first or the last frame, and
* the peak stands above the curve's lowest point on **each** side of it by at least
  ``min_confidence`` standard deviations of that difference (default
  :data:`DEFAULT_MIN_CONFIDENCE` = 8, chosen on the tuned natural textures of bench/): the *confidence*
  ``c = min_side (F_peak - min F_side) / sqrt(var(F_peak) + var(min F_side))``.
  A curve of noise alone (no texture, or a focus outside the stack on one side) stays
  near 2-3 (the range of K noise samples); a textured window through its focus reaches
  tens to thousands. Pixels within ``border_px`` of the edge are masked as below, and
* the curve has no second peak: walking away from the maximum it never rises again by
  :data:`SECOND_PEAK_SIGMA` standard deviations to half the maximum's height above its
  minimum (texture just outside the window blurs into it out of focus and makes a second
  focus; such a curve gets confidence 0).

A sloped surface (``border_px > 0``). A window measures the texture-weighted mean of the
surface it sees, so on a slope ``∇z`` (metres per pixel, the least-squares plane of the kept
depths within one window of the pixel: :func:`surface_gradient`) a window whose texture lies
off its centre by ``o`` (``centroid_offset_px``, from
:func:`microservo.cosim.vision.focus.texture_centroid_offset`) is biased by ``∇z . o``; that is
subtracted from the depth.

Every pixel's expected depth error ``sigma_m`` adds three terms in quadrature:

* the noise of its three peak samples propagated through the interpolation:
  ``Σ_j (∂z*/∂g_j)² var(g_j)`` with ``g = ln F`` (gaussian, ``var(ln F) = var(F) / F²``) or
  ``F`` (parabolic), the vertex's derivatives in closed form; argmax:
  ``(z_{i+1} - z_{i-1}) / sqrt(48)`` (a uniform error over one step);
* the centroid correction itself, ``|∇z| |o|`` (it is trusted to within its own size);
* ``k |∇z| w`` for the window's other mixing of depths, ``w`` the window side and ``k``
  :data:`WINDOW_SLOPE_COEFFICIENT`.

Reliability by contrast thresholds (no ``noise``)
-------------------------------------------------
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

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from microservo.cosim.vision.focus import (
    FocusNoise,
    as_stack,
    focus_measure,
    focus_noise,
    frame_threads,
    noise_probe,
    on_threads,
    texture_centroid_offset,
    texture_energy,
)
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
#: Default significance of a kept peak (module docstring, "Reliability from the stack's own noise"),
#: in standard deviations of the drop from the peak to the lowest point on each side.
DEFAULT_MIN_CONFIDENCE = 8.0
#: The share ``k`` of the surface's rise across a window, ``k |∇z| w``, that a pixel's expected error
#: keeps beyond the centroid correction (module docstring); fitted once on the tuned natural textures
#: of bench/natural_textures.py (moment matching of the error against the noise and centroid terms).
WINDOW_SLOPE_COEFFICIENT = 0.08
#: Radius (in windows) of the neighbourhood in which the surface's slope is fitted.
SLOPE_RADIUS_WINDOWS = 1.0
#: A curve that rises again by this many standard deviations, walking away from its maximum, to at
#: least this fraction of the maximum's height above the curve's minimum, has a second peak (texture
#: just outside the window blurs into it out of focus): it is not kept.
SECOND_PEAK_SIGMA = 3.0
SECOND_PEAK_FRACTION = 0.5
#: Confidence thresholds at which the coverage-versus-error curve is tabulated.
CONFIDENCE_LEVELS = (2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 15.0, 20.0, 30.0, 50.0, 100.0)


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
        Contrast threshold that was applied (NaN when none was: the noise rule alone).
    fallback_count : int
        Pixels where Gaussian interpolation fell back to parabolic (non-positive neighbour).
    confidence : ndarray (H, W) float32 or None
        With a noise model: the peak's significance (module docstring); 0 where the peak is
        at an end of the stack or within the border.
    sigma_all_m : ndarray (H, W) float64 or None
        With a noise model: the expected depth error of every pixel's estimate, metres
        (NaN where there is no interior peak); :attr:`sigma_m` keeps the reliable ones.
    depth_all_m : ndarray (H, W) float64 or None
        The estimate of every pixel with an interior peak, reliable or not (NaN elsewhere).
    min_confidence : float
        The confidence threshold applied (NaN without a noise model).
    noise : FocusNoise or None
        The noise model used.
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
    confidence: np.ndarray | None = None
    sigma_all_m: np.ndarray | None = None
    depth_all_m: np.ndarray | None = None
    min_confidence: float = float("nan")
    noise: FocusNoise | None = None

    @property
    def coverage(self) -> float:
        """Fraction of pixels with a reliable depth."""
        return float(self.reliable.mean()) if self.reliable.size else 0.0

    @property
    def sigma_m(self) -> np.ndarray | None:
        """Expected depth error of the reliable pixels, metres (NaN where masked); None without a noise model."""
        if self.sigma_all_m is None:
            return None
        return np.where(self.reliable, self.sigma_all_m, np.nan)

    def coverage_curve(self, levels=CONFIDENCE_LEVELS) -> list[dict]:
        """Coverage and expected error for confidence thresholds (needs a noise model).

        For each threshold ``c``: the fraction of pixels with an interior peak of confidence
        ``>= c`` outside the border (``coverage``), the root mean square of their ``sigma``
        (``expected_rms_m``, what their error should be) and its mean (``mean_sigma_m``).
        The map's own threshold is one of the rows when it is in ``levels``.
        """
        if self.confidence is None:
            return []
        base = np.isfinite(self.sigma_all_m) & (self.confidence > 0)
        out = []
        for c in levels:
            keep = base & (self.confidence >= c)
            s = self.sigma_all_m[keep]
            out.append({"min_confidence": float(c), "coverage": float(keep.mean()) if keep.size else 0.0,
                        "expected_rms_m": float(np.sqrt(np.mean(s * s))) if s.size else float("nan"),
                        "mean_sigma_m": float(np.mean(s)) if s.size else float("nan")})
        return out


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


def _vertex_gradient(z0, z1, z2, g0, g1, g2):
    """Derivatives of :func:`microservo.controllers.focus_servo.parabola_vertex` in ``g0, g1, g2`` (closed form)."""
    d0, d1 = z1 - z0, z1 - z2
    a, b = g1 - g2, g1 - g0
    num = d0 * d0 * a - d1 * d1 * b
    den = d0 * a - d1 * b
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # a flat curve: unbounded (inf)
        inv = 1.0 / (den * den)
        # z* = z1 - num / (2 den): dz*/dg = -(num' den - num den') / (2 den^2)
        grads = [-0.5 * (dn * den - num * dd) * inv for dn, dd in ((d1 * d1, d1), (d0 * d0 - d1 * d1, d0 - d1),
                                                                   (-d0 * d0, -d0))]
    ok = den > 0
    return [np.where(ok, g, 0.0) for g in grads]


def _plane_terms(mask: np.ndarray, radius_px: int, workspace: dict | None = None) -> dict:
    """The parts of :func:`surface_gradient`'s least-squares planes that depend on the mask alone (shared
    by the depth maps of one mask: the interpolations of one stack). Every (H, W) float64 array is made
    in place (a fresh one page-faults on its first touch), in ``workspace`` if given (its arrays reused
    by the next call with it: the terms returned are valid until then): the same operations in the same
    order, so the same bits."""
    h, w = mask.shape
    k = (2 * int(radius_px) + 1,) * 2
    ws = {} if workspace is None else workspace
    if ws.get("shape") != (h, w):
        ws.clear()
        ws["shape"] = (h, w)

    def new(name):
        return ws[name] if name in ws else ws.setdefault(name, np.empty((h, w)))

    m = new("m")
    np.copyto(m, mask)  # mask.astype(float64)
    xx = np.arange(w, dtype=np.float64)[None, :]  # pixel coordinates, broadcast
    yy = np.arange(h, dtype=np.float64)[:, None]

    def box(a, dst=None):
        return cv2.boxFilter(a, cv2.CV_64F, k, dst=dst, normalize=False, borderType=cv2.BORDER_CONSTANT)

    def box_into(a, name):
        return _into(box(a, dst=new(name)), ws, name)

    buf = new("buf")
    mul = functools.partial(np.multiply, out=buf)
    # local coordinates (about each pixel) keep the sums small: x' = x - x0 is the kernel's offset
    mx, my = np.multiply(m, xx, out=new("mx")), np.multiply(m, yy, out=new("my"))
    n, bx, by = box_into(m, "n"), box_into(mx, "bx"), box_into(my, "by")
    sx = np.subtract(bx, mul(xx, n), out=new("sx"))  # bx - xx n
    sy = np.subtract(by, mul(yy, n), out=new("sy"))
    sxx = box_into(mul(mx, xx), "sxx")  # box(mx xx) - 2 xx bx + xx xx n
    sxx -= mul(2 * xx, bx)
    sxx += mul(xx * xx, n)
    syy = box_into(mul(my, yy), "syy")  # box(my yy) - 2 yy by + yy yy n
    syy -= mul(2 * yy, by)
    syy += mul(yy * yy, n)
    sxy = box_into(mul(mx, yy), "sxy")  # box(mx yy) - xx by - yy bx + xx yy n
    sxy -= mul(xx, by)
    sxy -= mul(yy, bx)
    sxy += np.multiply(xx * yy, n, out=bx)  # bx is not needed any more
    with np.errstate(divide="ignore", invalid="ignore"):
        cxx, cyy, cxy = sxx, syy, sxy  # sxx - sx sx / n, syy - sy sy / n, sxy - sx sy / n
        cxx -= np.divide(mul(sx, sx), n, out=buf)
        cyy -= np.divide(mul(sy, sy), n, out=buf)
        cxy -= np.divide(mul(sx, sy), n, out=buf)
        det = np.multiply(cxx, cyy, out=new("det"))  # cxx cyy - cxy cxy
        det -= mul(cxy, cxy)
        well_posed = (n >= 3) & (det > np.multiply(mul(1e-9, cxx), cyy, out=buf))  # 1e-9 cxx cyy
    grad = ws.setdefault("grad", {})  # surface_gradient's own arrays
    grad["buf"] = by  # by: a spare (H, W)
    return {"mx": mx, "my": my, "xx": xx, "yy": yy, "box": box, "n": n, "sx": sx, "sy": sy, "cxx": cxx,
            "cyy": cyy, "cxy": cxy, "det": det, "well_posed": well_posed, "ws": grad}


def surface_gradient(depth_m: np.ndarray, mask: np.ndarray, radius_px: int, *,
                     _terms: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Gradient ``(dz/dcolumn, dz/drow)`` of a depth map (metres per pixel): the least-squares plane
    through the ``mask`` pixels of the ``(2 radius_px + 1)``-square around each pixel; 0 where fewer
    than 3 of them (or a degenerate set) are there."""
    t = _plane_terms(mask, radius_px) if _terms is None else _terms
    xx, yy, box, n, sx, sy = t["xx"], t["yy"], t["box"], t["n"], t["sx"], t["sy"]
    # every (H, W) float64 array in a workspace kept with the mask's terms (a fresh one page-faults on its
    # first touch: that was half the time), the operations those of the formulas in their order: the same
    # bits; with ``_terms`` the gradient returned is that workspace's, overwritten by the next call
    ws = t["ws"]
    shape = mask.shape
    buf = ws["buf"]
    ws_ok = isinstance(depth_m, np.ndarray) and depth_m.dtype == np.float64 and depth_m.shape == shape
    if not ws_ok:
        d = np.where(mask, depth_m - _nanmean(depth_m[mask]) if mask.any() else depth_m, 0.0)
    else:  # np.where(mask, depth_m - mean, 0.0)
        d = ws["d"] if "d" in ws else ws.setdefault("d", np.empty(shape))
        if mask.any():
            np.subtract(depth_m, _nanmean(depth_m[mask]), out=d)
        else:
            np.copyto(d, depth_m)
        off = ~mask
        np.copyto(d, 0.0, where=off)
    if not np.isfinite(d).all():  # np.nan_to_num of the mask's values (0 stays 0 elsewhere)
        d = np.nan_to_num(d, copy=False)

    def new(name):
        return ws[name] if name in ws else ws.setdefault(name, np.empty(shape))

    sd = _into(box(d, dst=new("sd")), ws, "sd")  # the mask's sums of d (d is 0 off the mask)
    sxd = _into(box(np.multiply(t["mx"], d, out=buf), dst=new("sxd")), ws, "sxd")  # box(mx d) - xx sd
    sxd -= np.multiply(xx, sd, out=buf)
    syd = _into(box(np.multiply(t["my"], d, out=buf), dst=new("syd")), ws, "syd")  # box(my d) - yy sd
    syd -= np.multiply(yy, sd, out=buf)
    with np.errstate(divide="ignore", invalid="ignore"):
        cxx, cyy, cxy, det = t["cxx"], t["cyy"], t["cxy"], t["det"]
        cxd, cyd = sxd, syd  # sxd - sx sd / n, syd - sy sd / n
        cxd -= np.divide(np.multiply(sx, sd, out=buf), n, out=buf)
        cyd -= np.divide(np.multiply(sy, sd, out=buf), n, out=buf)
        gx = np.multiply(cyy, cxd, out=new("gx"))  # (cyy cxd - cxy cyd) / det
        gx -= np.multiply(cxy, cyd, out=buf)
        gx /= det
        gy = np.multiply(cxx, cyd, out=new("gy"))  # (cxx cyd - cxy cxd) / det
        gy -= np.multiply(cxy, cxd, out=buf)
        gy /= det
        ok = t["well_posed"] & np.isfinite(gx) & np.isfinite(gy)
    bad = ~ok  # np.where(ok, g, 0.0), in place
    np.copyto(gx, 0.0, where=bad)
    np.copyto(gy, 0.0, where=bad)
    return gx, gy


def _into(out: np.ndarray, ws: dict, name: str) -> np.ndarray:
    """``out`` of an OpenCV call given ``dst=ws[name]``, kept as ``ws[name]`` (OpenCV writes into ``dst``
    when it fits; if it ever made a new array, that one is kept)."""
    ws[name] = out
    return out


def _nanmean(x: np.ndarray) -> float:
    """``np.nanmean`` of a 1-D float array, bit for bit: its sum and count are the mean's when there is no
    NaN (then taken as ``mean``, 15x faster than nanmean's copy and masked sums)."""
    return x.mean() if not np.isnan(x).any() else np.nanmean(x)


def _peak_stats(f: np.ndarray, sides: bool):
    """One pass over the frames of ``f`` (K, H, W) float32: the first index of each curve's maximum
    (as ``np.argmax``), the maximum and, with ``sides``, the lowest value before and after it (inf where
    that side is empty). Frame by frame (whole-frame compare, minimum and copy): a reduction along the
    first axis of a (K, H, W) array would walk it with a stride of a frame. The masked copies are
    OpenCV's (:func:`_copy_where`)."""
    k = f.shape[0]
    f = np.ascontiguousarray(f)
    shape = f.shape[1:]
    peak = f[0].copy()
    idx = np.zeros(shape, _index_dtype(k))  # the narrowest that holds k (as intp at the end)
    fill = np.empty(shape, idx.dtype)  # the frame index, as a frame
    inf = np.full(shape, np.inf, np.float32)
    left = right = None
    if sides:
        left = inf.copy()  # min of f[0..idx-1]
        right = inf.copy()  # min of f[idx+1..j]: restarts at each new maximum
        run = f[0].copy()  # min of f[0..j-1]
    new = np.empty(shape, np.uint8)
    for j in range(1, k):
        fj = f[j]
        np.greater(fj, peak, out=new.view(bool))  # strictly greater: the first maximum, as np.argmax
        if sides:
            _copy_where(left, run, new)
            np.minimum(run, fj, out=run)
            np.minimum(right, fj, out=right)
            _copy_where(right, inf, new)
        _copy_where(peak, fj, new)
        fill.fill(j)
        _copy_where(idx, fill, new)
    return idx.astype(np.intp), peak, left, right


def _copy_where(dst: np.ndarray, src: np.ndarray, mask: np.ndarray) -> None:
    """``np.copyto(dst, src, where=mask)`` of 2-D arrays of one shape and dtype, ``mask`` uint8 (non-zero:
    copy): OpenCV's masked copy (``cv2.copyTo``, the same bytes; 2-5x faster than numpy's on the masks of a
    focus curve's walk), numpy's for what OpenCV does not hold (64-bit integers, empty frames)."""
    if dst.dtype.itemsize == 8 and dst.dtype.kind != "f" or dst.size == 0:
        np.copyto(dst, src, where=mask.view(bool))
        return
    out = cv2.copyTo(src, mask, dst=dst)
    if out is not dst and not np.shares_memory(out, dst):  # never seen: OpenCV wrote a new array
        np.copyto(dst, out)


def _index_dtype(k: int):
    """The narrowest unsigned integer type that holds the frame indices 0..k-1."""
    return np.uint8 if k <= 256 else np.uint16 if k <= 65536 else np.intp


def _upper_median(f: np.ndarray) -> np.ndarray:
    """``np.partition(f, K // 2, axis=0)[K // 2]`` (the upper median of each curve), in row blocks: the
    partition copies each block once with the K axis last instead of the whole stack. The blocks are
    shared among :func:`~microservo.cosim.vision.focus.frame_threads` threads (numpy's partition lets
    go of the GIL); a selection picks one of the values, so any count of threads gives the same bits."""
    k = f.shape[0]
    out = np.empty(f.shape[1:], f.dtype)
    n = frame_threads()
    rows = max(1, min((1 << 16) // max(1, f.shape[2]), -(-f.shape[1] // (4 * n))))  # >= 4 blocks a thread
    starts = list(range(0, f.shape[1], rows))

    def block(r0):
        blk = np.moveaxis(f[:, r0:r0 + rows], 0, -1)
        out[r0:r0 + rows] = np.partition(blk, k // 2, axis=-1)[..., k // 2]

    on_threads(block, starts)
    return out


def _second_peak(f: np.ndarray, idx: np.ndarray, peak, left, right, noise: FocusNoise) -> np.ndarray:
    """Whether each curve (maximum ``peak`` at ``idx``, lowest values ``left`` / ``right`` on each side)
    has a second peak: walking away from the maximum, a rise from the lowest point passed so far of at
    least :data:`SECOND_PEAK_SIGMA` standard deviations of that difference, to a height above the curve's
    minimum of at least :data:`SECOND_PEAK_FRACTION` of the maximum's.

    Only a walk towards a tall point beyond the maximum's neighbours can find one (a neighbour rises from
    nothing lower than itself), so each side is walked, for the curves that have such a point, as far as
    the farthest tall point on it."""
    k = f.shape[0]
    floor = np.minimum(np.minimum(left, right), peak)
    tall = floor + np.float32(SECOND_PEAK_FRACTION) * (peak - floor)
    f = np.ascontiguousarray(f)
    first = np.zeros(idx.shape, _index_dtype(k))  # the first and the last tall point (the maximum is tall)
    last = np.zeros(idx.shape, _index_dtype(k))
    fill = np.empty(idx.shape, first.dtype)
    ge = np.empty(idx.shape, np.uint8)
    for j in range(k):
        np.greater_equal(f[j], tall, out=ge.view(bool))
        fill.fill(j)
        _copy_where(last, fill, ge)
    for j in range(k - 1, -1, -1):
        np.greater_equal(f[j], tall, out=ge.view(bool))
        fill.fill(j)
        _copy_where(first, fill, ge)
    flat = f.reshape(k, -1)
    i_f, t_f = idx.ravel(), tall.ravel()
    second = np.zeros(idx.size, bool)
    for step, far in ((-1, first.ravel().astype(np.intp)), (1, last.ravel().astype(np.intp))):  # before the maximum (walking down in k), after it
        reach = (far - i_f) * step
        act = np.flatnonzero(reach >= 2)
        if not act.size:
            continue
        reach, i_a, t_a = reach[act], i_f[act], t_f[act].astype(np.float64)
        low = flat[i_a, act].astype(np.float64)  # the lowest point walked so far, from the maximum
        var_low = noise.sigma(low) ** 2
        for o in range(1, int(reach.max()) + 1):
            live = reach >= o
            if not live.all():
                act, reach, i_a, t_a, low, var_low = (a[live] for a in (act, reach, i_a, t_a, low, var_low))
            g = flat[i_a + step * o, act].astype(np.float64)
            vg = noise.sigma(g) ** 2
            lower = g < low
            low = np.where(lower, g, low)
            var_low = np.where(lower, vg, var_low)
            with np.errstate(invalid="ignore"):
                rise = (g - low) / np.sqrt(vg + var_low)
            second[act[(rise >= SECOND_PEAK_SIGMA) & (g >= t_a)]] = True
    return second.reshape(idx.shape)


def depth_from_focus(measures, z_m, interpolation: str = "gaussian", *, method: str | None = None,
                     min_contrast: float | None = None, min_peak: float = 0.0, border_px: int = 0,
                     noise: FocusNoise | None = None, min_confidence: float | None = None,
                     centroid_offset_px=None) -> DepthMap:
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
    noise : FocusNoise, optional
        The stack's noise model (:func:`microservo.cosim.vision.focus.focus_noise`): the
        reliability then comes from it (module docstring) and every pixel gets its expected
        error; ``min_contrast`` is then applied only when given.
    min_confidence : float, optional
        With ``noise``: the significance a kept peak needs (default
        :data:`DEFAULT_MIN_CONFIDENCE`), standard deviations.
    centroid_offset_px : (ndarray (H, W), ndarray (H, W)), optional
        With ``noise``: where each window's texture lies
        (:func:`microservo.cosim.vision.focus.texture_centroid_offset`); the depth of a sloped
        surface is then corrected by ``-∇z . o`` (module docstring).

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
    return depth_maps(measures, z_m, (interpolation,), method=method, min_contrast=min_contrast,
                      min_peak=min_peak, border_px=border_px, noise=noise, min_confidence=min_confidence,
                      centroid_offset_px=centroid_offset_px)[interpolation]


def _checked_inputs(measures, z_m, method, noise, min_confidence, min_contrast):
    """:func:`depth_maps`' arguments checked (each refusal names the argument): ``(f, z, min_contrast,
    min_confidence, use_contrast)``, the measures as float32 (K, H, W) with K >= 3, the frames' z (m), the
    contrast threshold (the method's default when None), the confidence threshold (with a noise model) and
    whether the contrast is a criterion (no noise model, or ``min_contrast`` given)."""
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
    if noise is not None and not isinstance(noise, FocusNoise):
        raise InputError(f"noise={noise!r}: must be a FocusNoise (microservo.cosim.vision.focus.focus_noise)")
    if noise is None and min_confidence is not None:
        raise InputError("min_confidence: needs the stack's noise model (noise=focus_noise(...), or depth_from_stack)")
    if noise is not None:
        min_confidence = DEFAULT_MIN_CONFIDENCE if min_confidence is None else min_confidence
        try:
            ok_conf = np.isfinite(float(min_confidence)) and float(min_confidence) >= 0
        except (TypeError, ValueError):
            ok_conf = False
        if not ok_conf:
            raise InputError(f"min_confidence={min_confidence!r}: must be a finite number >= 0 (standard deviations)")
        min_confidence = float(min_confidence)
    use_contrast = noise is None or min_contrast is not None
    if min_contrast is None:
        min_contrast = DEFAULT_MIN_CONTRAST.get(method, FALLBACK_MIN_CONTRAST)
    if not (np.isfinite(min_contrast) and min_contrast >= 1.0):
        raise InputError(f"min_contrast={min_contrast!r}: must be a finite number >= 1")
    z = check_z_positions(z_m, k)
    return f.astype(np.float32, copy=False), z, min_contrast, min_confidence, use_contrast


def depth_maps(measures, z_m, interpolations=INTERPOLATIONS, *, method: str | None = None,
               min_contrast: float | None = None, min_peak: float = 0.0, border_px: int = 0,
               noise: FocusNoise | None = None, min_confidence: float | None = None,
               centroid_offset_px=None, detail: bool = True, workspace: dict | None = None) -> dict[str, DepthMap]:
    """:func:`depth_from_focus` of one stack's measures for several interpolations at once,
    ``{interpolation: DepthMap}`` (the same maps, bit for bit).

    What does not depend on the interpolation is done once: the peak, the contrast, the confidence
    and the reliability (the maps share those arrays: do not modify them in place), the three samples
    around the peak, and the mask's part of the slope fit. ``detail=False`` computes only what the
    depth and its reliability need: ``sigma_all_m`` is then None, and so is ``contrast`` unless it is
    a criterion (no noise model, or ``min_contrast`` given); ``depth_m``, ``reliable`` and the rest are
    the same (for experiments that score many maps). ``workspace``: a dict kept by the caller across
    calls (from one thread) in which the slope fit's scratch arrays are reused (the same maps; fewer fresh
    arrays, whose first touch page-faults).
    """
    interpolations = (interpolations,) if isinstance(interpolations, str) else tuple(interpolations)
    bad = [it for it in interpolations if it not in INTERPOLATIONS]
    if bad or not interpolations:
        raise InputError(
            f"interpolation={(bad or [None])[0]!r}: allowed: {', '.join(INTERPOLATIONS)}")
    f, z, min_contrast, min_confidence, use_contrast = _checked_inputs(measures, z_m, method, noise,
                                                                       min_confidence, min_contrast)
    k = f.shape[0]

    idx, peak, left, right = _peak_stats(f, sides=noise is not None)
    contrast = None
    if detail or use_contrast:
        med = _upper_median(f)  # the (upper) median; one partition, no mean of two
        with np.errstate(divide="ignore", invalid="ignore"):
            contrast = np.where(med > 0, peak / med, np.where(peak > 0, np.inf, 0.0)).astype(np.float32)
    interior = (idx > 0) & (idx < k - 1)
    reliable = interior & (peak > min_peak)
    if use_contrast:
        reliable &= contrast >= np.float32(min(float(min_contrast), float(np.finfo(np.float32).max)))  # 1e300: only inf
    b = int(border_px)
    if b < 0:
        raise InputError(f"border_px={border_px!r}: must be >= 0 pixels")
    inner = np.ones(idx.shape, bool)
    if b:
        inner[:b] = inner[-b:] = False
        inner[:, :b] = inner[:, -b:] = False
    reliable &= inner
    confidence = None
    if noise is not None:
        second = _second_peak(f, idx, peak, left, right, noise)
        var_pk = noise.sigma(peak) ** 2
        with np.errstate(invalid="ignore", divide="ignore"):
            c_l = (peak - left) / np.sqrt(var_pk + noise.sigma(np.where(np.isfinite(left), left, 0.0)) ** 2)
            c_r = (peak - right) / np.sqrt(var_pk + noise.sigma(np.where(np.isfinite(right), right, 0.0)) ** 2)
        confidence = np.where(interior & inner & ~second,
                              np.nan_to_num(np.minimum(c_l, c_r), nan=0.0, posinf=np.inf), 0.0)
        confidence = confidence.astype(np.float32)
        reliable &= confidence >= min_confidence

    errors = noise if detail else None  # the noise model, where the expected errors are wanted
    est = _peak_estimates(f, idx, z, errors, interpolations)
    est["workspace"] = workspace
    maps = {}
    for it in dict.fromkeys(interpolations):
        depth, depth_all, sigma_all, fallback = _finish(est, it, idx, z, noise, errors is not None, interior,
                                                         inner, reliable, b, centroid_offset_px)
        maps[it] = DepthMap(depth_m=depth, reliable=reliable, peak_measure=peak, contrast=contrast,
                            peak_index=idx, z_m=z, interpolation=it,
                            min_contrast=float(min_contrast) if use_contrast else float("nan"),
                            fallback_count=fallback, confidence=confidence, sigma_all_m=sigma_all,
                            depth_all_m=depth_all,
                            min_confidence=float(min_confidence) if noise is not None else float("nan"),
                            noise=noise)
    return maps


#: Pixels per block of the interpolations' float64 arithmetic (its temporaries stay in the cache).
_BLOCK_PX = 8192


def _vertex_and_gradient(t: dict, g0, g1, g2, gradient: bool):
    """:func:`microservo.controllers.focus_servo.parabola_vertex` through ``(z_{i-1}, g0), (z_i, g1),
    (z_{i+1}, g2)`` and, with ``gradient``, :func:`_vertex_gradient` (the same expressions, their common
    terms once; the stage-z terms ``t`` per pixel, from the per-frame tables at ``j = i - 1``)."""
    z0, z1, z2 = t["z0"], t["z1"], t["z2"]
    d0, d1 = t["d0"], t["d1"]
    a, b = g1 - g2, g1 - g0
    num = t["d0d0"] * a - t["d1d1"] * b
    den = d0 * a - d1 * b
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = z1 - 0.5 * num / den
    ok = den > 0
    vertex = np.clip(np.where(ok, zs, z1), z0, z2)
    if not gradient:
        return vertex, None
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # a flat curve: unbounded (inf)
        inv = 1.0 / (den * den)
        grads = [-0.5 * (t[dn] * den - num * t[dd]) * inv for dn, dd in (("d1d1", "d1"), ("dsq", "dd"),
                                                                         ("nd0d0", "nd0"))]
    return vertex, [np.where(ok, g, 0.0) for g in grads]


def _peak_estimates(f: np.ndarray, idx: np.ndarray, z: np.ndarray, noise, interpolations) -> dict:
    """Per interpolation other than argmax, over all pixels (flat): the vertex through the three samples
    around the peak (``"depth"``) and, with a noise model, the variance of their noise propagated
    through it (``"var"``); for gaussian also where all three are positive (``"pos"``). Computed in
    blocks of pixels, parabolic and Gaussian sharing the samples, their noise and the z terms."""
    k = f.shape[0]
    want = [it for it in dict.fromkeys(interpolations) if it != "argmax"]
    if not want:
        return {}
    z0, z1, z2 = z[:-2], z[1:-1], z[2:]
    d0, d1 = z1 - z0, z1 - z2
    t = {"z0": z0, "z1": z1, "z2": z2, "d0": d0, "d1": d1, "d0d0": d0 * d0, "d1d1": d1 * d1,
         "dsq": d0 * d0 - d1 * d1, "dd": d0 - d1, "nd0d0": -d0 * d0, "nd0": -d0}
    n = idx.size
    flat, i_all = np.ascontiguousarray(f).ravel(), np.clip(idx, 1, k - 2).ravel()
    has_noise = noise is not None
    if not has_noise:  # the vertex alone
        t = {key: t[key] for key in ("z0", "z1", "z2", "d0", "d1", "d0d0", "d1d1")}
    out = {it: {"depth": np.empty(n)} for it in want}
    for it in want:
        if has_noise:
            out[it]["var"] = np.empty(n)
    if "gaussian" in out:
        out["gaussian"]["pos"] = np.empty(n, bool)
    for s0 in range(0, n, _BLOCK_PX):
        sl = slice(s0, min(s0 + _BLOCK_PX, n))
        i = i_all[sl]
        at = i * n + np.arange(sl.start, sl.stop)  # f[i, pixel] in the flat stack
        f0, f1, f2 = (flat.take(at + d * n).astype(float) for d in (-1, 0, 1))
        j = i - 1
        tj = {key: a.take(j) for key, a in t.items()}  # the z terms per pixel, for both interpolations
        par, gp = _vertex_and_gradient(tj, f0, f1, f2, has_noise)
        if has_noise:
            v = [noise.sigma(fj) ** 2 for fj in (f0, f1, f2)]
            var_par = sum(g * g * vj for g, vj in zip(gp, v))
        if "parabolic" in out:
            out["parabolic"]["depth"][sl] = par
            if has_noise:
                out["parabolic"]["var"][sl] = var_par
        if "gaussian" in out:
            pos = (f0 > 0) & (f1 > 0) & (f2 > 0)
            with np.errstate(divide="ignore", invalid="ignore"):
                l0, l1, l2 = (np.log(np.where(pos, fj, 1.0)) for fj in (f0, f1, f2))
            lg, gl = _vertex_and_gradient(tj, l0, l1, l2, has_noise)
            o = out["gaussian"]
            o["depth"][sl] = np.where(pos, lg, par)
            o["pos"][sl] = pos
            if has_noise:
                with np.errstate(divide="ignore", invalid="ignore"):
                    var_lg = sum(g * g * vj / np.where(pos, fj * fj, 1.0) for g, vj, fj in zip(gl, v, (f0, f1, f2)))
                o["var"][sl] = np.where(pos, var_lg, var_par)
    return {it: {key: a.reshape(idx.shape) for key, a in o.items()} for it, o in out.items()}


def _finish(est: dict, interpolation: str, idx, z, noise, errors: bool, interior, inner, reliable, b: int,
            centroid_offset_px):
    """One interpolation's ``(depth_m, depth_all_m, sigma_all_m, fallback_count)`` (:func:`depth_maps`):
    its estimates, the slope correction and (with ``errors``) the expected errors. What the
    interpolations share is kept in ``est``."""
    k = z.size
    fallback = 0
    sigma_all = None
    if interpolation == "argmax":
        depth = z[idx]
        if errors:
            i = np.clip(idx, 1, k - 2)
            sigma_all = (z[i + 1] - z[i - 1]) / np.sqrt(48.0)
    else:
        e = est[interpolation]
        depth = e["depth"]
        if errors:
            sigma_all = np.sqrt(e["var"])
        if interpolation == "gaussian":
            fallback = int((~e["pos"] & reliable).sum())
        depth = np.where(interior, depth, z[idx])
    depth_all = None
    if noise is not None:
        valid = est.get("valid")
        if valid is None:
            valid = est["valid"] = interior & inner
        depth_all = np.where(valid, depth, np.nan).astype(float, copy=False)  # a new array: no copy of it
        if b > 0:
            window = 2 * b + 1
            radius = max(1, int(round(SLOPE_RADIUS_WINDOWS * window)))
            if "plane" not in est:
                est["plane"] = _plane_terms(reliable, radius, est["workspace"])
            gx, gy = surface_gradient(depth_all, reliable, radius, _terms=est["plane"])
            if errors:
                slope = np.hypot(gx, gy)
                var_mix = (WINDOW_SLOPE_COEFFICIENT * slope * window) ** 2
            if centroid_offset_px is not None:
                if "offset" not in est:
                    ox, oy = (np.nan_to_num(np.asarray(v, float)) for v in centroid_offset_px)
                    if ox.shape != depth_all.shape or oy.shape != depth_all.shape:
                        raise InputError(f"centroid_offset_px: shapes {ox.shape}, {oy.shape} differ from the "
                                         f"measures' {depth_all.shape}")
                    est["offset"] = (ox, oy, np.hypot(ox, oy) if errors else None)
                ox, oy, o_len = est["offset"]
                # gx ox + gy oy, in the gradient's workspace (not needed after this: the slope is taken)
                corr = np.multiply(gx, ox, out=gx)
                corr += np.multiply(gy, oy, out=gy)
                depth_all -= corr  # depth_all - corr (depth_all is this call's own)
                depth = np.where(interior, np.subtract(depth, corr, out=corr), depth)  # depth - corr
                if errors:
                    var_mix = var_mix + (slope * o_len) ** 2
            if errors:
                sigma_all = np.sqrt(sigma_all ** 2 + var_mix)
        if errors:
            sigma_all = np.where(valid, sigma_all, np.nan).astype(float, copy=False)
    depth = np.where(reliable, depth, np.nan)
    return depth.astype(float, copy=False), depth_all, sigma_all, fallback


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
                     min_contrast: float | None = None, min_confidence: float | None = None,
                     seed: int = 0) -> DepthMap:
    """Focus measure (:func:`microservo.cosim.vision.focus.focus_measure`), the stack's noise model
    (:func:`microservo.cosim.vision.focus.focus_noise`, its added noise seeded by ``seed``) and the
    depth map (:func:`depth_from_focus`, reliability from that noise at ``min_confidence``;
    ``min_contrast`` applied as well when given) of one stack of frames at the stage z ``z_m`` (m)."""
    raw = frames if isinstance(frames, np.ndarray) else np.asarray(frames)
    stack = as_stack(raw, min_frames=3)
    measures = focus_measure(stack, method, window_px=window_px, optics=optics)
    model = stack_model(raw, method, measures=measures, window_px=window_px, optics=optics, seed=seed)
    return depth_from_focus(measures, z_m, interpolation, method=method, min_contrast=min_contrast,
                            border_px=window_px // 2, min_confidence=min_confidence, **model)


def stack_model(frames, method: str, *, measures=None, window_px: int = 15, optics=None, seed: int = 0,
                shared: dict | None = None) -> dict:
    """What :func:`depth_from_focus` learns from the frames beyond their measures, as its keywords:
    ``{"noise": focus_noise(...), "centroid_offset_px": texture_centroid_offset(...)}`` (module docstring;
    ``seed`` seeds the noise model's added noise). ``shared``: :func:`stack_shared` of the frames with
    ``seed``, for several measures of one stack (the same result)."""
    raw = frames if isinstance(frames, np.ndarray) else np.asarray(frames)
    if shared is None:
        shared = {"probe": None, "energy": None}
    # the centroid offsets depend on the window's weights alone: the box's for every measure but fft; with
    # ``shared`` they are computed once per weighting (kept in it, under "centroid")
    cache = shared.setdefault("centroid", {}) if shared.get("energy") is not None else {}
    key = ("fft" if method == "fft" else "box", int(window_px))
    if key not in cache:
        cache[key] = texture_centroid_offset(raw, method, window_px=window_px, energy=shared["energy"])
    return {"noise": focus_noise(raw, method, measures=measures, window_px=window_px, optics=optics, seed=seed,
                                 probe=shared["probe"]),
            "centroid_offset_px": cache[key]}


def stack_shared(frames, *, seed: int = 0) -> dict:
    """The part of :func:`stack_model` that every focus measure of a stack shares: the noise model's
    draws (:func:`microservo.cosim.vision.focus.noise_probe`) and the texture energy
    (:func:`microservo.cosim.vision.focus.texture_energy`)."""
    raw = frames if isinstance(frames, np.ndarray) else np.asarray(frames)
    arr = as_stack(raw)  # converted once for both
    return {"probe": noise_probe(raw, seed=seed, _arr=arr), "energy": texture_energy(arr)}
