"""Plain implementations of depth from focus and the fft focus measure, kept for the tests and benchmarks.

:func:`depth_from_focus_reference` computes :func:`microservo.cosim.vision.depth.depth_from_focus` by
reductions along the K axis of the (K, H, W) measures (``np.argmax``, ``np.partition``,
``np.minimum.accumulate``), everything redone per interpolation. The production path
(:func:`microservo.cosim.vision.depth.depth_maps`) gives the same maps bit for bit; tests check it on
seeded stacks and ``bench/bench_dfd.py`` times both.

:func:`focus_measure_fft_reference` is the ``"fft"`` focus measure by ``scipy.fft.rfft2`` of every
Hann-windowed patch, the mean removed in the frequency domain, beside the separable transform of
:func:`microservo.cosim.vision.focus._fft_grid_stack`. The two agree to float32 rounding, not to the bit (the
sums run in another order); tests/test_dfd_fast.py bounds the difference on seeded stacks.
:func:`fft_grid_blas` is that transform by float32 matrix products through numpy's BLAS (sums in the BLAS's
order); ``bench/bench_dfd.py`` times it beside the production grid.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from microservo.controllers.focus_servo import parabola_vertex
from microservo.cosim.vision.depth import (
    INTERPOLATIONS,
    SECOND_PEAK_FRACTION,
    SECOND_PEAK_SIGMA,
    SLOPE_RADIUS_WINDOWS,
    WINDOW_SLOPE_COEFFICIENT,
    DepthMap,
    _checked_inputs,
    _vertex_gradient,
)
from microservo.cosim.vision.focus import (
    FocusNoise,
    _check_window,
    _fft_measure,
    _fft_patch_energy,
    _real_dft_basis,
    as_stack,
)
from microservo.errors import InputError


def surface_gradient_reference(depth_m: np.ndarray, mask: np.ndarray, radius_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Gradient ``(dz/dcolumn, dz/drow)`` of a depth map (metres per pixel): the least-squares plane
    through the ``mask`` pixels of the ``(2 radius_px + 1)``-square around each pixel; 0 where fewer
    than 3 of them (or a degenerate set) are there."""
    h, w = depth_m.shape
    k = (2 * int(radius_px) + 1,) * 2
    m = mask.astype(np.float64)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    d = np.where(mask, np.nan_to_num(depth_m - np.nanmean(depth_m[mask]) if mask.any() else depth_m), 0.0)

    def box(a):
        return cv2.boxFilter(a, cv2.CV_64F, k, normalize=False, borderType=cv2.BORDER_CONSTANT)

    # local coordinates (about each pixel) keep the sums small: x' = x - x0 is the kernel's offset
    n, sx, sy, sd = box(m), box(m * xx) - xx * box(m), box(m * yy) - yy * box(m), box(m * d)
    sxx = box(m * xx * xx) - 2 * xx * box(m * xx) + xx * xx * n
    syy = box(m * yy * yy) - 2 * yy * box(m * yy) + yy * yy * n
    sxy = box(m * xx * yy) - xx * box(m * yy) - yy * box(m * xx) + xx * yy * n
    sxd = box(m * xx * d) - xx * sd
    syd = box(m * yy * d) - yy * sd
    with np.errstate(divide="ignore", invalid="ignore"):
        cxx, cyy, cxy = sxx - sx * sx / n, syy - sy * sy / n, sxy - sx * sy / n
        cxd, cyd = sxd - sx * sd / n, syd - sy * sd / n
        det = cxx * cyy - cxy * cxy
        gx = (cyy * cxd - cxy * cyd) / det
        gy = (cxx * cyd - cxy * cxd) / det
        ok = (n >= 3) & (det > 1e-9 * cxx * cyy) & np.isfinite(gx) & np.isfinite(gy)
    return np.where(ok, gx, 0.0), np.where(ok, gy, 0.0)


def curve_shape_reference(f: np.ndarray, idx: np.ndarray, noise: FocusNoise):
    """Per curve with its maximum at ``idx``: the lowest value before and after it (inf where that side
    is empty), and whether it has a second peak: walking away from the maximum, a rise from the lowest
    point passed so far of at least :data:`SECOND_PEAK_SIGMA` standard deviations of that difference, to a
    height above the curve's minimum of at least :data:`SECOND_PEAK_FRACTION` of the maximum's."""
    k = f.shape[0]
    i_lo, i_hi = np.clip(idx - 1, 0, k - 1), np.clip(idx + 1, 0, k - 1)
    inf = np.float32(np.inf)
    before = np.minimum.accumulate(f, axis=0)  # min of f[0..j]
    after = np.minimum.accumulate(f[::-1], axis=0)[::-1]  # min of f[j..k-1]
    left = np.where(idx > 0, np.take_along_axis(before, i_lo[None], axis=0)[0], inf)
    right = np.where(idx < k - 1, np.take_along_axis(after, i_hi[None], axis=0)[0], inf)
    peak = np.take_along_axis(f, idx[None], axis=0)[0]
    floor = np.minimum(np.minimum(left, right), peak)
    tall = floor + np.float32(SECOND_PEAK_FRACTION) * (peak - floor)
    # only curves with another tall point (not the maximum or its neighbours) can have a second peak
    n_tall = (f >= tall).sum(axis=0)
    nb = ((idx > 0) & (np.take_along_axis(f, i_lo[None], axis=0)[0] >= tall)).astype(int)
    nb += (idx < k - 1) & (np.take_along_axis(f, i_hi[None], axis=0)[0] >= tall)
    cand = n_tall - 1 - nb > 0
    second = np.zeros(idx.shape, bool)
    if cand.any():
        g_all, i_c, t_c = f[:, cand].astype(np.float64), idx[cand], tall[cand]
        kc = np.arange(k)[:, None]
        found = np.zeros(len(i_c), bool)
        for forward in (False, True):  # before the maximum (walking down in k), then after it
            g = g_all if forward else g_all[::-1]
            start = i_c if forward else k - 1 - i_c
            low = np.minimum.accumulate(np.where(kc < start, np.inf, g), axis=0)
            with np.errstate(invalid="ignore"):
                rise = (g - low) / np.sqrt(noise.sigma(g) ** 2 + noise.sigma(low) ** 2)
            found |= ((kc > start) & (rise >= SECOND_PEAK_SIGMA) & (g >= t_c)).any(axis=0)
        second[cand] = found
    return left, right, second


def depth_from_focus_reference(measures, z_m, interpolation: str = "gaussian", *, method: str | None = None,
                     min_contrast: float | None = None, min_peak: float = 0.0, border_px: int = 0,
                     noise: FocusNoise | None = None, min_confidence: float | None = None,
                     centroid_offset_px=None) -> DepthMap:
    """:func:`microservo.cosim.vision.depth.depth_from_focus` by its definition, without the shared one-pass
    core: argmax, partition and ``minimum.accumulate`` along the K axis, per interpolation."""
    if interpolation not in INTERPOLATIONS:
        raise InputError(
            f"interpolation={interpolation!r}: allowed: {', '.join(INTERPOLATIONS)}")
    f, z, min_contrast, min_confidence, use_contrast = _checked_inputs(measures, z_m, method, noise,
                                                                       min_confidence, min_contrast)
    k = f.shape[0]

    idx = np.argmax(f, axis=0)
    peak = np.take_along_axis(f, idx[None], axis=0)[0]
    med = np.partition(f, k // 2, axis=0)[k // 2]  # the (upper) median; one partition, no mean of two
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
        left, right, second = curve_shape_reference(f, idx, noise)
        var_pk = noise.sigma(peak) ** 2
        with np.errstate(invalid="ignore", divide="ignore"):
            c_l = (peak - left) / np.sqrt(var_pk + noise.sigma(np.where(np.isfinite(left), left, 0.0)) ** 2)
            c_r = (peak - right) / np.sqrt(var_pk + noise.sigma(np.where(np.isfinite(right), right, 0.0)) ** 2)
        confidence = np.where(interior & inner & ~second,
                              np.nan_to_num(np.minimum(c_l, c_r), nan=0.0, posinf=np.inf), 0.0)
        confidence = confidence.astype(np.float32)
        reliable &= confidence >= min_confidence

    fallback = 0
    sigma_all = None
    if interpolation == "argmax":
        depth = z[idx]
        if noise is not None:
            i = np.clip(idx, 1, k - 2)
            sigma_all = (z[i + 1] - z[i - 1]) / np.sqrt(48.0)
    else:
        i = np.clip(idx, 1, k - 2)
        f0 = np.take_along_axis(f, (i - 1)[None], axis=0)[0].astype(float)
        f1 = np.take_along_axis(f, i[None], axis=0)[0].astype(float)
        f2 = np.take_along_axis(f, (i + 1)[None], axis=0)[0].astype(float)
        z0, z1, z2 = z[i - 1], z[i], z[i + 1]
        par = parabola_vertex(z0, z1, z2, f0, f1, f2)
        if noise is not None:
            v = [noise.sigma(fj) ** 2 for fj in (f0, f1, f2)]
            gp = _vertex_gradient(z0, z1, z2, f0, f1, f2)
            var_par = sum(g * g * vj for g, vj in zip(gp, v))
        if interpolation == "parabolic":
            depth = par
            if noise is not None:
                sigma_all = np.sqrt(var_par)
        else:
            pos = (f0 > 0) & (f1 > 0) & (f2 > 0)
            with np.errstate(divide="ignore", invalid="ignore"):
                l0, l1, l2 = (np.log(np.where(pos, fj, 1.0)) for fj in (f0, f1, f2))
            lg = parabola_vertex(z0, z1, z2, l0, l1, l2)
            depth = np.where(pos, lg, par)
            fallback = int((~pos & reliable).sum())
            if noise is not None:
                gl = _vertex_gradient(z0, z1, z2, l0, l1, l2)
                with np.errstate(divide="ignore", invalid="ignore"):
                    var_lg = sum(g * g * vj / np.where(pos, fj * fj, 1.0) for g, vj, fj in zip(gl, v, (f0, f1, f2)))
                sigma_all = np.sqrt(np.where(pos, var_lg, var_par))
        depth = np.where(interior, depth, z[idx])
    depth_all = None
    if noise is not None:
        depth_all = np.where(interior & inner, depth, np.nan).astype(float)
        if b > 0:
            window = 2 * b + 1
            gx, gy = surface_gradient_reference(depth_all, reliable, max(1, int(round(SLOPE_RADIUS_WINDOWS * window))))
            slope = np.hypot(gx, gy)
            var_mix = (WINDOW_SLOPE_COEFFICIENT * slope * window) ** 2
            if centroid_offset_px is not None:
                ox, oy = (np.nan_to_num(np.asarray(v, float)) for v in centroid_offset_px)
                if ox.shape != depth_all.shape or oy.shape != depth_all.shape:
                    raise InputError(f"centroid_offset_px: shapes {ox.shape}, {oy.shape} differ from the "
                                     f"measures' {depth_all.shape}")
                corr = gx * ox + gy * oy
                depth_all = depth_all - corr
                depth = np.where(interior, depth - corr, depth)
                var_mix = var_mix + (slope * np.hypot(ox, oy)) ** 2
            sigma_all = np.sqrt(sigma_all ** 2 + var_mix)
        sigma_all = np.where(interior & inner, sigma_all, np.nan).astype(float)
    depth = np.where(reliable, depth, np.nan)
    return DepthMap(depth_m=depth.astype(float), reliable=reliable, peak_measure=peak, contrast=contrast,
                    peak_index=idx, z_m=z, interpolation=interpolation,
                    min_contrast=float(min_contrast) if use_contrast else float("nan"), fallback_count=fallback,
                    confidence=confidence, sigma_all_m=sigma_all, depth_all_m=depth_all,
                    min_confidence=float(min_confidence) if noise is not None else float("nan"), noise=noise)


def fft_grid_reference(arr: np.ndarray, window_px: int, stride_px: int, band, chunk_patches: int = 40000) -> np.ndarray:
    """The ``"fft"`` band energy of every patch on the stride grid of each frame of a float32 stack (K, H, W)
    -> (K, n_rows, n_cols): ``scipy.fft.rfft2`` of the patches of a frame at a time (in chunks of about
    ``chunk_patches``)."""
    w, s = window_px, stride_px
    k, h_img, w_img = arr.shape
    n_rows, n_cols = (h_img - w) // s + 1, (w_img - w) // s + 1
    out = np.empty((k, n_rows, n_cols), np.float32)
    rows_per_chunk = max(1, chunk_patches // max(1, n_cols))
    for i, frame in enumerate(arr):
        view = np.lib.stride_tricks.sliding_window_view(frame, (w, w))[::s, ::s]
        for r0 in range(0, n_rows, rows_per_chunk):
            out[i, r0:r0 + rows_per_chunk] = _fft_patch_energy(view[r0:r0 + rows_per_chunk], w, band)
    return out


#: Most multiply-adds (m n k) of one matrix product of the ``"fft"`` grid: OpenBLAS runs a product of up to
#: 2^18 (4 x its 65536 threshold) on one thread, and a threaded one of these skinny shapes stalls when other
#: processes hold the cores (10-50x slower on a shared machine); one thread also keeps the sums' order fixed.
_GEMM_MNK = 1 << 18


#: Most multiply-adds (m n k) of one matrix product of :func:`fft_grid_blas`: OpenBLAS runs a product of up to
#: 2^18 (4 x its 65536 threshold) on one thread, and a threaded one of these skinny shapes stalls when other
#: processes hold the cores (10-50x slower on a shared machine).
_GEMM_MNK = 1 << 18


def fft_grid_blas(arr: np.ndarray, window_px: int, stride_px: int, band) -> np.ndarray:
    """:func:`microservo.cosim.vision.focus._fft_grid_stack` by BLAS: the same
    separable transform as float32 matrix products (numpy's BLAS, every product within :data:`_GEMM_MNK`),
    in this thread. Within float32 rounding of the kernel's sums (their order differs), (K, n_rows, n_cols)."""
    k0, h0, w0 = arr.shape
    out = np.empty((k0, (h0 - window_px) // stride_px + 1, (w0 - window_px) // stride_px + 1), np.float32)
    w, s = window_px, stride_px
    t, t_t, wt, u_mat = _real_dft_basis(w, (float(band[0]), float(band[1])))
    k, h_img, w_img = arr.shape
    n_rows, n_cols = out.shape[1:]
    n_groups = -(-n_cols * w ** 3 // _GEMM_MNK)  # patch columns in groups whose second product fits
    per_group = -(-n_cols // n_groups)
    seg_rows = max(1, _GEMM_MNK // (n_cols * w * w))  # image rows per first product
    chunk = max(1, _GEMM_MNK // (n_groups * per_group * w * w))  # patch rows per second product
    z1 = np.zeros((h_img, n_groups * per_group * w), np.float32)  # rows' coefficients, groups padded by 0
    z1_cols = z1.reshape(h_img, n_groups * per_group, w)
    it = z1.itemsize
    # (patch row, group, (patch column, b), image row within the patch): each group a (jb w, w) matrix
    windows = np.lib.stride_tricks.as_strided(
        z1, shape=(n_rows, n_groups, per_group * w, w),
        strides=(s * z1.strides[0], per_group * w * it, it, z1.strides[0]), writeable=False)
    ybuf = np.empty((chunk, n_groups, per_group * w, w), np.float32)
    for i in range(k):
        seg = np.ascontiguousarray(
            np.lib.stride_tricks.sliding_window_view(arr[i], w, axis=1)[:, :(n_cols - 1) * s + 1:s])
        for r0 in range(0, h_img, seg_rows):
            blk = seg[r0:r0 + seg_rows]
            z1_cols[r0:r0 + seg_rows, :n_cols] = (blk.reshape(-1, w) @ t_t).reshape(blk.shape)
        for i0 in range(0, n_rows, chunk):
            c = min(chunk, n_rows - i0)
            y = np.matmul(windows[i0:i0 + c], t_t, out=ybuf[:c]).reshape(-1, w * w)  # (patch, (b, a))
            y -= y[:, :1] * u_mat[None, :]  # the weighted mean: Y_00 U (the product is taken first)
            y *= y
            out[i, i0:i0 + c] = (y @ wt).reshape(c, n_groups * per_group)[:, :n_cols]
    return out


def focus_measure_fft_reference(stack, *, window_px: int = 15, stride_px: int | None = None, optics=None,
                                band_cyc_per_px=None) -> np.ndarray:
    """:func:`microservo.cosim.vision.focus.focus_measure` ``(stack, "fft", ...)`` with the patch grid of
    :func:`fft_grid_reference` (the same padding and interpolation to every pixel), (K, H, W) float32."""
    arr = as_stack(stack)
    w = _check_window(window_px, arr.shape[1:])
    return _fft_measure(arr, w, stride_px, optics, band_cyc_per_px, fft_grid_reference)


def blend_levels_reference(self, m_window, z_stage, x0, y0, w, h) -> np.ndarray:
    """``Camera._blend_levels`` of camera ``self`` by its definition (the same pixels, bit for bit):
    every level of the frame's range resampled over the whole block and weighted there.

    Depth-dependent blur from a stack of levels σ_l = σ_diff · r^l, r = LEVEL_RATIO (PUPIL_LEVEL_RATIO).

    Each pixel blends the two levels that bracket its σ (from its own dz), with the
    weight that makes the blend's variance the pixel's: ``w = (σ² - σ_l²) / (σ_{l+1}² - σ_l²)``.
    """
    height = self._sample((self._height, 0), m_window, x0, y0, w, h)
    dz = -(np.float64(z_stage) + height.astype(np.float64) - self.focus_z_m)
    var = np.asarray(self.optics.blur_sigma_m(dz), dtype=np.float64) ** 2
    s0 = self._sigma_focus_m
    ratio = self._level_ratio
    lvl = np.floor(np.log(np.maximum(var / (s0 * s0), 1.0)) / (2.0 * math.log(ratio))).astype(np.int64)
    v_lo = (s0 * ratio ** lvl) ** 2
    frac = np.clip((var - v_lo) / (v_lo * (ratio ** 2 - 1.0)), 0.0, 1.0).astype(np.float32)
    out = np.zeros((h, w), np.float32)
    for l in range(int(lvl.min()), int(lvl.max()) + 2):
        wgt = np.where(lvl == l, 1.0 - frac, 0.0) + np.where(lvl == l - 1, frac, 0.0)
        if not wgt.any():
            continue
        arr = self._sample(self._level(("stack", l), s0 * ratio ** l), m_window, x0, y0, w, h)
        out += wgt.astype(np.float32) * arr
    return out
