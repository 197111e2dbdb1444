"""Focus measures over every window of a focal stack (section 4.2 of the paper).

A focus measure maps an image window to a number that is largest when the window
is in best focus. All measures here share one interface and are vectorised over
all windows of all frames of a stack (OpenCV filters per frame, numpy/scipy FFTs
over all patches of a frame at once).

Two forms
---------
* :func:`focus_measure` gives one value **per image pixel**: the measure of the
  ``window_px`` x ``window_px`` window centred on that pixel (image borders are
  mirrored, OpenCV's ``BORDER_REFLECT_101``). For ``"fft"`` the patches are taken on
  a grid of stride ``stride_px`` (default half a window, the usual 50 % overlap) and
  the per-patch values are interpolated bilinearly to every pixel; ``stride_px=1``
  gives the exact per-pixel value (slow).
* :func:`focus_measure_patches` gives one value **per patch** of a regular grid
  (patch top-left corners ``0, s, 2s, ...``), with the patch centres in pixels.

The measures (``I`` grey level, ``<.>`` the mean over the window, units in brackets)
--------------------------------------------------------------------------------------
``"fft"``  the paper's frequency-based measure (its ref. [11]): band energy of the
    discrete Fourier transform of the Hann-windowed, mean-removed patch,
    ``F = sum_{f_lo <= |f| <= f_hi} |DFT[h (P - <P>_h)](f)|^2 / (w^2 sum h^2)``
    with ``h`` the separable Hann window ``h_n = sin^2(pi (n + 1) / (w + 1))``,
    ``|f| = sqrt(f_x^2 + f_y^2)`` in cycles per image pixel (bin ``k`` of a ``w``-point
    DFT is ``k / w``). By Parseval the normalisation makes ``F`` the window-weighted
    variance of the band-passed patch [grey^2]; white read noise of standard
    deviation ``sigma`` adds about ``sigma^2 x`` (fraction of DFT bins in the band).
    The upper band edge is kept below Nyquist (0.5 cycle/pixel) and inside the
    optical cutoff: the incoherent optical transfer function of an objective of
    numerical aperture NA at wavelength lambda is zero beyond ``f_c = 2 NA / lambda``
    cycles per metre in the object, i.e. ``f_c * p_obj`` cycles per image pixel for an
    object-space pixel ``p_obj``; beyond it a pixel holds only noise. See
    :func:`fft_band`.
``"tenengrad"``  gradient energy ``<G_x^2 + G_y^2>`` with 3x3 Sobel derivatives
    [grey^2 per pixel^2, Sobel scale].
``"variance"``  grey-level variance ``<I^2> - <I>^2`` [grey^2].
``"normalized_variance"``  ``(<I^2> - <I>^2) / <I>`` [grey]; 0 where ``<I> = 0``.
``"sml"``  sum-modified Laplacian (Nayar & Nakagawa 1994, eq. 8 and 9 with step 1):
    ``ML = |2 I - I(x-1, y) - I(x+1, y)| + |2 I - I(x, y-1) - I(x, y+1)|``, and
    ``SML = <ML * [ML >= threshold]>`` (the mean rather than the sum over the window,
    a constant factor) [grey].
"""
from __future__ import annotations

import functools
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from microservo.errors import InputError

METHODS: tuple[str, ...] = ("fft", "tenengrad", "variance", "normalized_variance", "sml")

#: Default lower band edge of the ``"fft"`` measure in DFT bins of the window: the
#: Hann window's main lobe is 2 bins wide, so bins below 2 still hold leaked DC.
DEFAULT_F_LO_BINS = 2.0


@dataclass(frozen=True)
class PatchMeasures:
    """Focus measure per patch of a regular grid.

    Attributes
    ----------
    values : ndarray, shape (K, n_rows, n_cols)
        Measure of each patch in each frame (units of the method, see module docstring).
    centre_rows_px, centre_cols_px : ndarray
        Pixel coordinates of the patch centres ((0, 0) is the centre of the top-left pixel).
    window_px, stride_px : int
        Patch side and grid stride in pixels.
    """

    values: np.ndarray
    centre_rows_px: np.ndarray
    centre_cols_px: np.ndarray
    window_px: int
    stride_px: int


# --------------------------------------------------------------------------- input

def as_stack(stack, *, min_frames: int = 1, name: str = "stack") -> np.ndarray:
    """Validate a focal stack and return it as a float32 array of shape (K, H, W).

    Accepts a (K, H, W) array, a single (H, W) image (K = 1), or a sequence of 2-D
    images of one size. Raises :class:`InputError` for fewer than ``min_frames``
    images, images of different sizes, non-2-D images or non-finite grey levels.
    """
    if isinstance(stack, np.ndarray):
        arr = stack
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3:
            raise InputError(
                f"{name}: shape {arr.shape} is not an image (H, W) or a stack (K, H, W)")
    else:
        frames = [np.asarray(f) for f in stack]
        for i, f in enumerate(frames):
            if f.ndim != 2:
                raise InputError(
                    f"{name}: frame {i} has shape {f.shape}; each frame must be a 2-D grey image")
        shapes = sorted({f.shape for f in frames})
        if len(shapes) > 1:
            first = frames[0].shape
            bad = next(i for i, f in enumerate(frames) if f.shape != first)
            raise InputError(
                f"{name}: images of different sizes: frame 0 is {first[1]}x{first[0]} px but "
                f"frame {bad} is {frames[bad].shape[1]}x{frames[bad].shape[0]} px; all frames "
                "of a focal stack must have one size")
        arr = np.stack(frames) if frames else np.empty((0, 0, 0))
    k = arr.shape[0]
    if k < min_frames:
        raise InputError(
            f"{name}: has {k} image{'s' if k != 1 else ''}; at least {min_frames} are needed")
    if arr.shape[1] < 1 or arr.shape[2] < 1:
        raise InputError(f"{name}: frames of shape {arr.shape[1:]} are empty")
    if arr.dtype.kind == "c":
        raise InputError(f"{name}: complex grey levels (dtype {arr.dtype}) are not allowed")
    out = np.ascontiguousarray(arr, dtype=np.float32)
    if arr.dtype.kind not in "uib" and not np.isfinite(out).all():  # whole numbers cast are finite
        raise InputError(f"{name}: contains NaN or infinite grey levels")
    return out


def _check_window(window_px, shape_hw) -> int:
    if isinstance(window_px, bool) or int(window_px) != window_px:
        raise InputError(f"window_px={window_px!r}: must be an integer number of pixels")
    w = int(window_px)
    if w < 3 or w % 2 == 0:
        raise InputError(f"window_px={w}: must be an odd integer >= 3 (the window is centred on a pixel)")
    if w > min(shape_hw):
        raise InputError(
            f"window_px={w}: larger than the image ({shape_hw[1]}x{shape_hw[0]} px)")
    return w


def _check_method(method: str) -> str:
    if method not in METHODS:
        raise InputError(f"method={method!r}: unknown focus measure; allowed: {', '.join(METHODS)}")
    return method


# --------------------------------------------------------------------------- fft band

def optical_cutoff_cyc_per_px(optics) -> float:
    """Incoherent optical cutoff ``f_c = 2 NA / lambda`` in cycles per image pixel.

    ``optics`` needs ``numerical_aperture``, ``wavelength_m`` and ``object_pixel_m``
    (the pixel pitch referred to the object, metres; a pair ``(p_x, p_y)`` uses the
    smaller, which gives the stricter limit in cycles per pixel). At 100X (NA 0.28, 0.55 um,
    0.875 um object pixel) this is 0.89 cycle/pixel, above Nyquist.
    """
    pixel = np.min(np.atleast_1d(np.asarray(optics.object_pixel_m, dtype=float)))  # (p_x, p_y): the stricter
    return 2.0 * float(optics.numerical_aperture) / float(optics.wavelength_m) * float(pixel)


def fft_band(window_px: int, optics=None, band_cyc_per_px=None) -> tuple[float, float]:
    """Band ``(f_lo, f_hi)`` in cycles per pixel of the ``"fft"`` measure.

    Default: ``f_lo = 2 / w`` (above the Hann main lobe around DC) and
    ``f_hi = min(0.5, f_c)`` with ``f_c`` the optical cutoff (:func:`optical_cutoff_cyc_per_px`,
    only applied when ``optics`` is given). A given band must satisfy
    ``0 <= f_lo < f_hi <= min(Nyquist, f_c)``.
    """
    nyquist = 0.5
    f_c = optical_cutoff_cyc_per_px(optics) if optics is not None else np.inf
    limit = min(nyquist, f_c)
    if band_cyc_per_px is None:
        lo, hi = DEFAULT_F_LO_BINS / window_px, limit
    else:
        try:
            lo, hi = (float(v) for v in band_cyc_per_px)
        except (TypeError, ValueError):
            raise InputError(
                f"band_cyc_per_px={band_cyc_per_px!r}: must be a pair (f_lo, f_hi) in cycles/pixel") from None
        if not (0.0 <= lo < hi):
            raise InputError(
                f"band_cyc_per_px=({lo}, {hi}): need 0 <= f_lo < f_hi (cycles/pixel)")
        if hi > limit + 1e-12:
            why = "Nyquist 0.5" if limit == nyquist else f"the optical cutoff 2 NA/lambda = {f_c:.4f}"
            raise InputError(
                f"band_cyc_per_px=({lo}, {hi}): f_hi must not exceed {why} cycles/pixel "
                "(beyond it a pixel holds only noise)")
    if hi <= lo:
        raise InputError(
            f"fft band ({lo:.4f}, {hi:.4f}) cycles/pixel is empty for window_px={window_px} "
            "(the optical cutoff is below the lowest usable DFT bin); use a larger window")
    return float(lo), float(hi)


def hann_window(window_px: int) -> np.ndarray:
    """Separable 2-D Hann window ``h_m h_n``, ``h_n = sin^2(pi (n + 1) / (w + 1))``, float32 (w, w)."""
    n = np.arange(window_px)
    h = np.sin(np.pi * (n + 1) / (window_px + 1)) ** 2
    return np.outer(h, h).astype(np.float32)


def _rfft_band_weights(window_px: int, band: tuple[float, float]) -> np.ndarray:
    """Weights over the rfft2 half-plane (w, w//2 + 1): band indicator times the
    multiplicity of each bin in the full spectrum (2 for bins with a mirror twin)."""
    w = window_px
    fy = np.fft.fftfreq(w)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.hypot(fx, fy)
    inband = (f >= band[0] - 1e-12) & (f <= band[1] + 1e-12)
    mult = np.full(fx.shape, 2.0)
    mult[:, 0] = 1.0
    if w % 2 == 0:
        mult[:, -1] = 1.0
    return (inband * mult).astype(np.float32)


def _fft_patch_energy(patches: np.ndarray, window_px: int, band) -> np.ndarray:
    """Band energy (module docstring) of patches (..., w, w) -> (...), float32 grey^2.

    The mean removal is done in the frequency domain, using linearity:
    ``DFT[h (P - m)] = DFT[h P] - m DFT[h]`` with ``m = sum(h P) / sum(h)``.
    """
    import scipy.fft  # deliberate lazy import: only the fft measure needs it (0.3-0.5 s a process)

    h = hann_window(window_px)
    x = np.array(patches, dtype=np.float32, order="C")  # one fast contiguous copy of the strided view
    x *= h
    mean = x.sum(axis=(-2, -1)) / float(h.sum())
    spec = scipy.fft.rfft2(x, workers=-1)
    spec -= mean[..., None, None] * scipy.fft.rfft2(h).astype(np.complex64)
    power = np.abs(spec)
    power *= power
    wts = _rfft_band_weights(window_px, band)
    norm = window_px * window_px * float((h.astype(np.float64) ** 2).sum())
    return (np.einsum("...ij,ij->...", power, wts) / norm).astype(np.float32)


@functools.lru_cache(maxsize=16)
def _real_dft_basis(window_px: int, band: tuple[float, float]):
    """The ``"fft"`` measure as a separable real transform (:func:`_fft_grid_stack`), float32, read-only.

    ``T`` (w, w): the rows ``h_n cos(2 pi k n / w)`` for k = 0..(w-1)/2 and ``h_n sin(2 pi k n / w)`` for
    k = 1..(w-1)/2 (``h`` the 1-D Hann window), so that ``Y = T P T^T`` holds the real and imaginary parts
    of the Hann-windowed patch's DFT on one quadrant of bins. The band energy of the full spectrum is
    ``sum_ab wt_ab (Y - m U)_ab^2``: a bin (k_y, k_x) and its mirror images contribute
    ``c(k_y) c(k_x) (cc^2 + cs^2 + sc^2 + ss^2)`` with c(0) = 1, c(k > 0) = 2 (the conjugate pairs of the
    full spectrum), ``wt`` the band indicator times that multiplicity over the module docstring's
    normalisation; ``Y_00 U`` removes the weighted mean (``Y_00 = sum h P`` is the mean times ``(sum h)^2``,
    ``U = (T 1)(T 1)^T / (sum h)^2`` the window's transform over its sum, ``U_00 = 1``).
    Returns ``T``, ``T^T`` and ``wt``, ``U`` flattened in the order (column, row) = (b, a)."""
    w = window_px
    n = np.arange(w)
    h = np.sin(np.pi * (n + 1) / (w + 1)) ** 2
    half = (w - 1) // 2
    ks = np.r_[np.arange(half + 1), np.arange(1, half + 1)]
    ang = 2.0 * np.pi * ks[:, None] * n[None, :] / w
    t = np.r_[np.cos(ang[:half + 1]), np.sin(ang[half + 1:])] * h[None, :]
    f = np.hypot(ks[:, None] / w, ks[None, :] / w)
    inband = (f >= band[0] - 1e-12) & (f <= band[1] + 1e-12)  # as _rfft_band_weights
    mult = np.where(ks == 0, 1.0, 2.0)
    norm = w * w * float((np.outer(h, h) ** 2).sum())
    wt = inband * mult[:, None] * mult[None, :] / norm
    u = t.sum(axis=1)
    u_mat = np.outer(u, u) / h.sum() ** 2
    out = (t.astype(np.float32), np.ascontiguousarray(t.T, dtype=np.float32),
           np.ascontiguousarray(wt.T, dtype=np.float32).ravel(), np.ascontiguousarray(u_mat.T, dtype=np.float32).ravel())
    for a in out:
        a.flags.writeable = False
    return out


def _fft_grid_stack(arr: np.ndarray, window_px: int, stride_px: int, band) -> np.ndarray:
    """FFT band energy of every patch on the stride grid of every frame of a float32 stack (K, H, W)
    -> (K, n_rows, n_cols) float32: the module docstring's ``F``, computed as the separable real
    transform of :func:`_real_dft_basis` (no FFT), its sums in the fixed order of :func:`_fft_grid_sums`.

    In one C call per thread where the compiled backend is in use (:mod:`microservo.native.fft_grid`), else
    in numpy (:func:`_fft_grid_sums`): the same sums in the same order. They equal the FFT of each patch
    (:func:`_fft_patch_energy`) up to float32 rounding in another order (relative 1e-5;
    tests/test_dfd_fast.py bounds it): an exactly zero window gives exactly 0. The frames are shared
    among :func:`frame_threads` threads (each its own frames: the same numbers with any count)."""
    from microservo.native import fft_grid

    k = arr.shape[0]
    w, s = window_px, stride_px
    out = np.empty((k, (arr.shape[1] - w) // s + 1, (arr.shape[2] - w) // s + 1), np.float32)
    basis = _real_dft_basis(w, (float(band[0]), float(band[1])))
    compiled = fft_grid.available()

    def frames(ab):
        a, b = ab
        if not (compiled and fft_grid.grid(arr[a:b], w, s, basis, out[a:b])):
            out[a:b] = _fft_grid_sums(arr[a:b], w, s, band)

    n = min(frame_threads(), k)
    bounds = [k * j // n for j in range(n + 1)]  # the kernel and numpy's loops let go of the GIL
    on_threads(frames, list(zip(bounds[:-1], bounds[1:])))
    return out


def _fft_grid_sums(arr: np.ndarray, window_px: int, stride_px: int, band) -> np.ndarray:
    """:func:`_fft_grid_stack` in numpy, the definition of its sums (the C kernel's header repeats it):
    float32 throughout, each product rounded then added, for the transform ``T`` (m coefficients of w
    pixels), the band weights ``WT`` and the mean's transform ``U`` of :func:`_real_dft_basis`:

    * ``Z[y][j][b] = sum_n P[y][j s + n] T[b][n]``, n in order from 0 (each row's segment at patch column j);
    * ``Y[a][b] = sum_r Z[i s + r][j][b] T[a][r]``, r in order from 0 (patch (i, j));
    * ``F = sum_b sum_a (D D) WT[b][a]`` with ``D = Y[a][b] - Y[0][0] U[b][a]``: the inner sums over a in
      order from 0, then b in order from 0.
    """
    t, _, wt, u_mat = _real_dft_basis(window_px, (float(band[0]), float(band[1])))
    w, s = window_px, stride_px
    m = t.shape[0]
    wt_ba, u_ba = wt.reshape(m, m), u_mat.reshape(m, m)
    k, h_img, w_img = arr.shape
    n_rows, n_cols = (h_img - w) // s + 1, (w_img - w) // s + 1
    used = (n_rows - 1) * s + w
    out = np.empty((k, n_rows, n_cols), np.float32)
    for f in range(k):
        seg = np.lib.stride_tricks.sliding_window_view(arr[f, :used], w, axis=1)[:, :(n_cols - 1) * s + 1:s]
        z = np.zeros((used, n_cols, m), np.float32)  # [y, j, b]
        for n in range(w):
            z += seg[:, :, n, None] * t[None, None, :, n]
        zw = np.lib.stride_tricks.sliding_window_view(z, w, axis=0)[::s]  # [i, j, b, r]
        y = np.zeros((n_rows, n_cols, m, m), np.float32)  # [i, j, a, b]
        for r in range(w):
            zr = zw[:, :, :, r]
            for a in range(m):
                y[:, :, a, :] += t[a, r] * zr
        y00 = y[:, :, :1, 0]
        acc = np.zeros((n_rows, n_cols, m), np.float32)  # [i, j, b]
        for a in range(m):
            d = y[:, :, a, :] - y00 * u_ba[:, a]
            acc += (d * d) * wt_ba[:, a]
        e = np.zeros((n_rows, n_cols), np.float32)
        for b in range(m):
            e += acc[:, :, b]
        out[f] = e
    return out


def frame_threads() -> int:
    """Threads a stack's frames are shared among: OpenCV's thread count (``cv2.getNumThreads()``; one in a
    pool's worker, :func:`microservo.cosim.batch.process.limit_threads`), at most the machine's cores."""
    return max(1, min(cv2.getNumThreads(), os.cpu_count() or 1))


def on_threads(fn, items) -> None:
    """``fn(item)`` for each of ``items`` (independent work on disjoint outputs), on up to
    :func:`frame_threads` threads; in this thread alone when that is one (or there is one item)."""
    n = min(frame_threads(), len(items))
    if n <= 1:
        for item in items:
            fn(item)
        return
    with ThreadPoolExecutor(n) as ex:
        list(ex.map(fn, items))  # re-raises the first error


# --------------------------------------------------------------------------- local (box) measures

_BORDER = cv2.BORDER_REFLECT_101


def _box(img: np.ndarray, w: int) -> np.ndarray:
    return cv2.boxFilter(img, cv2.CV_32F, (w, w), normalize=True, borderType=_BORDER)


_ML_KX = np.array([[-1.0, 2.0, -1.0]], np.float32)


def _pointwise(frame: np.ndarray, method: str, sml_threshold: float) -> np.ndarray:
    """Per-pixel quantity averaged by the gradient/Laplacian measures (H, W) float32."""
    if method == "tenengrad":
        gx = cv2.Sobel(frame, cv2.CV_32F, 1, 0, ksize=3, borderType=_BORDER)
        gy = cv2.Sobel(frame, cv2.CV_32F, 0, 1, ksize=3, borderType=_BORDER)
        return gx * gx + gy * gy
    if method == "sml":
        ml = (np.abs(cv2.filter2D(frame, cv2.CV_32F, _ML_KX, borderType=_BORDER))
              + np.abs(cv2.filter2D(frame, cv2.CV_32F, _ML_KX.T, borderType=_BORDER)))
        if sml_threshold > 0:
            ml = np.where(ml >= sml_threshold, ml, 0.0).astype(np.float32)
        return ml
    raise AssertionError(method)


def _local_measure(frame: np.ndarray, method: str, w: int, sml_threshold: float) -> np.ndarray:
    """Per-pixel sliding-window measure of one float32 frame (H, W)."""
    if method in ("variance", "normalized_variance"):
        m = _box(frame, w)
        var = np.maximum(_box(frame * frame, w) - m * m, 0.0)
        if method == "variance":
            return var
        with np.errstate(divide="ignore", invalid="ignore"):
            nv = np.where(m > 0, var / m, 0.0)
        return nv.astype(np.float32)
    return _box(_pointwise(frame, method, sml_threshold), w)


# --------------------------------------------------------------------------- public API

def _grid_centres(n: int, w: int, s: int) -> np.ndarray:
    return (np.arange(n) * s + (w - 1) / 2.0).astype(float)


def focus_measure_patches(stack, method: str = "fft", *, window_px: int = 15, stride_px: int | None = None,
                          optics=None, band_cyc_per_px=None, sml_threshold: float = 0.0) -> PatchMeasures:
    """Focus measure of each patch of a regular grid, for every frame of a stack.

    Parameters
    ----------
    stack : array (K, H, W) or (H, W), or sequence of 2-D images
        Grey levels (any real dtype).
    method : {"fft", "tenengrad", "variance", "normalized_variance", "sml"}
        See the module docstring for each formula and its units.
    window_px : int
        Patch side in pixels, odd, >= 3.
    stride_px : int, optional
        Grid stride in pixels (default ``window_px // 2``, 50 % overlap).
    optics : object, optional
        With ``numerical_aperture``, ``wavelength_m``, ``object_pixel_m``: bounds the
        ``"fft"`` band by the optical cutoff 2 NA / lambda.
    band_cyc_per_px : (float, float), optional
        ``"fft"`` band (f_lo, f_hi) in cycles per pixel (default :func:`fft_band`).
    sml_threshold : float
        Nayar & Nakagawa's threshold T1 on the modified Laplacian, grey levels.

    Returns
    -------
    PatchMeasures
        ``values`` of shape (K, n_rows, n_cols), float32 (a 2-D input gives K = 1).
        Patch (i, j) covers rows ``i s .. i s + w - 1`` and columns ``j s .. j s + w - 1``.
        For the local measures the value is exactly the mean of the per-pixel
        quantity over the patch.
    """
    arr = as_stack(stack)
    _check_method(method)
    w = _check_window(window_px, arr.shape[1:])
    s = max(1, w // 2) if stride_px is None else int(stride_px)
    if s < 1:
        raise InputError(f"stride_px={stride_px!r}: must be a positive integer")
    h_img, w_img = arr.shape[1:]
    n_rows, n_cols = (h_img - w) // s + 1, (w_img - w) // s + 1
    out = np.empty((arr.shape[0], n_rows, n_cols), np.float32)
    c = (w - 1) // 2
    if method == "fft":
        out[:] = _fft_grid_stack(arr, w, s, fft_band(w, optics, band_cyc_per_px))
    for k, frame in enumerate(arr if method != "fft" else ()):
        full = _local_measure(frame, method, w, sml_threshold)
        out[k] = full[c:c + (n_rows - 1) * s + 1:s, c:c + (n_cols - 1) * s + 1:s]
    return PatchMeasures(out, _grid_centres(n_rows, w, s), _grid_centres(n_cols, w, s), w, s)


def focus_measure(stack, method: str = "fft", *, window_px: int = 15, stride_px: int | None = None,
                  optics=None, band_cyc_per_px=None, sml_threshold: float = 0.0) -> np.ndarray:
    """Focus measure per image pixel: the measure of the window centred on each pixel.

    Parameters are those of :func:`focus_measure_patches`. The local measures
    (``tenengrad``, ``variance``, ``normalized_variance``, ``sml``) are computed exactly
    at every pixel with a ``window_px`` box filter (``stride_px`` is ignored). ``"fft"``
    is computed on the patch grid of stride ``stride_px`` (default ``window_px // 2``)
    and interpolated bilinearly to every pixel. The frame is first mirrored at its
    bottom/right edge by less than one stride (``BORDER_REFLECT_101``, as the box
    filters do) so that the grid reaches the last pixel whose window fits; in the
    outer half-window border the nearest patch value is held. ``stride_px=1``
    evaluates it at every pixel.

    Returns
    -------
    ndarray, float32, shape (K, H, W) (or (H, W) for a single 2-D image).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> sharp = rng.normal(128, 20, (64, 64))
    >>> blurred = cv2.GaussianBlur(sharp, (0, 0), 2.0)
    >>> f = focus_measure(np.stack([blurred, sharp]), "tenengrad", window_px=9)
    >>> bool((f[1] > f[0]).all())
    True
    """
    single = isinstance(stack, np.ndarray) and stack.ndim == 2
    arr = as_stack(stack)
    _check_method(method)
    w = _check_window(window_px, arr.shape[1:])
    k, h_img, w_img = arr.shape
    if method != "fft":
        out = np.empty(arr.shape, np.float32)
        for i, frame in enumerate(arr):
            out[i] = _local_measure(frame, method, w, sml_threshold)
    else:
        out = _fft_measure(arr, w, stride_px, optics, band_cyc_per_px, _fft_grid_stack)
    return out[0] if single else out


def _fft_measure(arr: np.ndarray, w: int, stride_px, optics, band_cyc_per_px, grid) -> np.ndarray:
    """:func:`focus_measure`'s ``"fft"`` per pixel of a float32 stack (K, H, W), its patch grid from
    ``grid(stack, w, s, band)`` (:func:`_fft_grid_stack`; the reference passes the FFT's)."""
    h_img, w_img = arr.shape[1:]
    s = max(1, w // 2) if stride_px is None else int(stride_px)
    if s < 1:
        raise InputError(f"stride_px={stride_px!r}: must be a positive integer")
    # mirror a few rows/columns at the bottom/right (BORDER_REFLECT_101, as the box
    # filters do) so that the last patch centre reaches the last full-window pixel
    pad_r, pad_c = (-(h_img - w)) % s, (-(w_img - w)) % s
    if (pad_r or pad_c) and pad_r < h_img and pad_c < w_img:  # np.pad's "reflect", a frame at a time (faster)
        padded = np.empty((arr.shape[0], h_img + pad_r, w_img + pad_c), np.float32)
        for frame, dst in zip(arr, padded):
            cv2.copyMakeBorder(frame, 0, pad_r, 0, pad_c, cv2.BORDER_REFLECT_101, dst=dst)
        arr = padded
    n_rows, n_cols = (arr.shape[1] - w) // s + 1, (arr.shape[2] - w) // s + 1
    values = grid(arr, w, s, fft_band(w, optics, band_cyc_per_px))
    pm = PatchMeasures(values, _grid_centres(n_rows, w, s), _grid_centres(n_cols, w, s), w, s)
    return upsample_patch_grid(pm, (h_img, w_img))


def upsample_patch_grid(pm: PatchMeasures, shape_hw) -> np.ndarray:
    """Bilinear interpolation of per-patch values (K, n_rows, n_cols) to every pixel (K, H, W).

    Pixel (r, c) takes the value at fractional grid position
    ``((r - r_0) / s, (c - c_0) / s)`` with ``r_0, c_0`` the first patch centre, clamped
    to the grid (values beyond the outer patch centres are held), via ``cv2.remap``.
    """
    h_img, w_img = shape_hw
    s = pm.stride_px
    gy = np.clip((np.arange(h_img) - pm.centre_rows_px[0]) / s, 0, len(pm.centre_rows_px) - 1)
    gx = np.clip((np.arange(w_img) - pm.centre_cols_px[0]) / s, 0, len(pm.centre_cols_px) - 1)
    map_x = np.broadcast_to(gx[None, :], (h_img, w_img)).astype(np.float32)
    map_y = np.broadcast_to(gy[:, None], (h_img, w_img)).astype(np.float32)
    out = np.empty((pm.values.shape[0], h_img, w_img), np.float32)
    for i, grid in enumerate(pm.values):
        out[i] = cv2.remap(np.ascontiguousarray(grid), map_x, map_y, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
    return out


def region_focus_measure(image, method: str = "fft", *, optics=None, band_cyc_per_px=None,
                         sml_threshold: float = 0.0) -> float:
    """One focus measure for a whole image region (e.g. a tracked feature's patch).

    The region is one window: for ``"fft"`` the band energy of the whole Hann-windowed
    region (band from :func:`fft_band` with ``window_px`` the smaller side), for the
    local measures the mean of the per-pixel quantity over the region. This is the
    scalar a focus servo climbs.
    """
    arr = as_stack(image, name="image")
    if arr.shape[0] != 1:
        raise InputError(f"image: shape {np.shape(image)} is not one 2-D region")
    _check_method(method)
    region = arr[0]
    side = min(region.shape)
    if side < 3:
        raise InputError(f"image: region {region.shape[1]}x{region.shape[0]} px is smaller than 3x3")
    if method == "fft":
        w = side if side % 2 else side - 1
        r0, c0 = (region.shape[0] - w) // 2, (region.shape[1] - w) // 2
        patch = region[r0:r0 + w, c0:c0 + w]
        return float(_fft_patch_energy(patch, w, fft_band(w, optics, band_cyc_per_px)))
    if method in ("variance", "normalized_variance"):
        var = float(region.astype(np.float64).var())
        if method == "variance":
            return var
        mean = float(region.mean())
        return var / mean if mean > 0 else 0.0
    return float(np.mean(_pointwise(region, method, sml_threshold), dtype=np.float64))


# --------------------------------------------------------------------------- noise of a focus curve

#: Frames of a stack measured once more with added noise to fit :class:`FocusNoise` (evenly spaced).
NOISE_FRAMES = 8
#: Most (pixel, frame) samples of the re-measured increment used in the fit (a seeded subset beyond).
NOISE_SAMPLES = 200_000
#: The slope is fitted on samples at least this many floor standard deviations above the floor's mean.
NOISE_FIT_SIGMAS = 3.0
#: Quantile bins of F in which the variance of the re-measured increment is taken.
NOISE_BINS = 48
#: Immerkær's noise-estimation kernel (the difference of two Laplacians; sum of squares 36).
_IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


@dataclass(frozen=True)
class FocusNoise:
    """The noise of a stack's focus measures: ``var(F) = var_floor + var_slope max(F - mean_floor, 0)``
    (units of the measure²).

    Attributes
    ----------
    image_sigma_grey : float
        Standard deviation of the frames' own noise (grey levels) that the model was measured with.
    var_floor, var_slope : float
        The model's coefficients (>= 0): the variance of the measure of noise alone, and its growth
        with the texture's part of the measure (the noise's cross term with the texture,
        ``4 σ² <s, Q² s>`` for a quadratic measure ``F = x^T Q x``).
    method : str
        The focus measure.
    mean_floor : float
        The mean measure of noise alone (what a textureless window reads).
    """

    image_sigma_grey: float
    var_floor: float
    var_slope: float
    method: str
    mean_floor: float = 0.0

    def sigma(self, measure):
        """Standard deviation of the measure at ``measure`` (broadcast), float64."""
        f = np.maximum(np.asarray(measure, dtype=np.float64) - self.mean_floor, 0.0)
        return np.sqrt(self.var_floor + self.var_slope * f)


def _integer_median(values: np.ndarray) -> float:
    """``np.median`` of non-negative whole numbers below 2^23 (float32), by counting: the middle value, or
    the mean of the two middle values (exact in float32, as ``np.median`` computes it)."""
    v = values.ravel()
    n = v.size
    counts = np.cumsum(np.bincount(v.astype(np.int64)))
    lo, hi = np.searchsorted(counts, [(n - 1) // 2, n // 2], side="right")
    return float((lo + hi) / 2.0)


def image_noise_sigma(stack, *, name: str = "stack", _arr: np.ndarray | None = None) -> float:
    """Standard deviation of the white noise in a stack's frames (grey levels), from the frames alone.

    Per frame, Immerkær's estimate ``σ = 1.4826 median|N * I| / 6`` with ``N`` the
    difference of two Laplacians (texture that is locally linear cancels; the median keeps
    edges out); the smallest over the frames (the most defocused frame has the least texture
    left in the filter). Integer frames are floored at their rounding noise ``1 / sqrt(12)``.
    """
    raw = stack if isinstance(stack, np.ndarray) else np.asarray(stack)
    integer = raw.dtype.kind in "ui"
    arr = as_stack(raw, name=name) if _arr is None else _arr  # _arr: as_stack(stack), already made
    est = []
    for f in arr:
        r = np.abs(cv2.filter2D(f, cv2.CV_32F, _IMMERKAER, borderType=cv2.BORDER_REFLECT_101)[1:-1, 1:-1])
        est.append(1.4826 * (_integer_median(r) if integer else float(np.median(r))) / 6.0)
    sigma = min(est) if est else 0.0
    if integer:
        sigma = max(sigma, 1.0 / np.sqrt(12.0))
    else:
        span = float(arr.max() - arr.min()) if arr.size else 0.0
        sigma = max(sigma, 1e-6 * span, np.finfo(np.float32).tiny)
    return float(sigma)


def _increments_above(base: np.ndarray, again: np.ndarray, threshold: float, rng: np.random.Generator,
                      n_max: int, chunk: int = 1 << 15):
    """``x = (base + again) / 2`` and ``d = again - base`` (float64) where ``x >= threshold``, in their order;
    of more than ``n_max`` such samples a seeded subset of ``n_max`` (``rng.choice``). By index: ``d`` is
    computed for the samples kept only, and a boolean mask of millions of samples selects several times
    slower than their indices."""
    parts = []
    # 0.5 (b + a) >= t  <=>  b + a >= 2 t, bit for bit: a sum of two float32 in float64 is 0 or far above
    # float64's subnormals (0.5 of it exact), and 2 t is exact below overflow
    twice = 2.0 * float(threshold)
    buf = np.empty(min(chunk, base.size), np.float64)
    for s0 in range(0, base.size, chunk):  # float64 sums of a chunk at a time, not of the whole stack
        b, a = base[s0:s0 + chunk], again[s0:s0 + chunk]
        sm = np.add(b, a, out=buf[:b.size], dtype=np.float64)  # b + a, each cast to float64 first
        parts.append(np.flatnonzero(sm >= twice) + s0)
    keep = np.concatenate(parts) if parts else np.empty(0, np.intp)
    if keep.size > n_max:  # a seeded subset is plenty for a slope
        keep = keep[rng.choice(keep.size, n_max, replace=False)]
    a, b = again[keep].astype(np.float64), base[keep].astype(np.float64)
    return 0.5 * (b + a), a - b


@dataclass(frozen=True)
class NoiseProbe:
    """What :func:`focus_noise` draws from a stack before it measures anything, the same for every focus
    measure of that stack: the frames' noise σ (:func:`image_noise_sigma`, grey levels), the picked frames
    (indices ``pick``, float32 ``frames``), the seeded noise-alone frames ``pure`` (floor) and the picked
    frames with the same noise added once more, ``noisy`` (slope), the state of the generator after
    those draws (the seeded subset of the fit continues from it), and the stack as float32."""

    image_sigma_grey: float
    pick: np.ndarray
    frames: np.ndarray
    pure: np.ndarray
    noisy: np.ndarray
    state: dict
    #: The whole stack as float32 (:func:`as_stack`), for measuring it.
    stack: np.ndarray | None = None

    def generator(self) -> np.random.Generator:
        """A generator in the state the draws left (a new one each call)."""
        bg = np.random.PCG64()
        bg.state = self.state
        return np.random.Generator(bg)


def noise_probe(stack, *, seed: int = 0, _arr: np.ndarray | None = None) -> NoiseProbe:
    """:class:`NoiseProbe` of a stack (:func:`focus_noise`'s draws, seeded by ``seed``; ``_arr``:
    :func:`as_stack` of it, if already made)."""
    raw = stack if isinstance(stack, np.ndarray) else np.asarray(stack)
    arr = as_stack(raw) if _arr is None else _arr
    sigma = image_noise_sigma(raw, _arr=arr)
    k = arr.shape[0]
    pick = np.unique(np.round(np.linspace(0, k - 1, min(NOISE_FRAMES, k))).astype(int))
    rng = np.random.default_rng(seed)
    pure = rng.standard_normal((2,) + arr.shape[1:], dtype=np.float32) * np.float32(sigma)
    pure += np.float32(arr.mean())
    frames = arr[pick]
    noisy = frames + rng.standard_normal(frames.shape, dtype=np.float32) * np.float32(sigma)
    return NoiseProbe(sigma, pick, frames, pure, noisy, rng.bit_generator.state, arr)


def focus_noise(stack, method: str = "fft", *, measures=None, window_px: int = 15, stride_px: int | None = None,
                optics=None, band_cyc_per_px=None, sml_threshold: float = 0.0, seed: int = 0,
                probe: NoiseProbe | None = None) -> FocusNoise:
    """The noise model of a stack's focus measures, estimated from the stack itself.

    The frames' noise σ (:func:`image_noise_sigma`) gives the floor: seeded white noise of
    that σ alone, in frames of the stack's size, measured: the mean and the variance of its
    measure over the pixels are ``mean_floor`` and ``var_floor``. The slope: the same noise is
    added once more to :data:`NOISE_FRAMES` evenly spaced frames of the stack, which are
    measured again; the increment ``D = F(I + n') - F(I)`` grows with the texture as ``F``'s
    own noise does (for a quadratic measure ``F = x^T Q x``, ``var D = 4 σ² <s, Q² s> + 6 σ⁴ tr Q²``
    where ``var F = 4 σ² <s, Q² s> + 2 σ⁴ tr Q²``: the same slope in ``F``, a different floor). The
    robust variance (``(1.4826 MAD)²``) of ``D`` in :data:`NOISE_BINS` quantile bins of ``F``, over the
    samples :data:`NOISE_FIT_SIGMAS` floor deviations above the floor, is fitted by a line (least
    squares) whose slope, clipped at 0, is ``var_slope`` (0 without texture).

    Parameters
    ----------
    stack : array (K, H, W) or sequence of 2-D images
        The frames (any real dtype).
    method, window_px, stride_px, optics, band_cyc_per_px, sml_threshold
        As for :func:`focus_measure`: the measure whose noise is wanted.
    measures : array (K, H, W), optional
        :func:`focus_measure` of ``stack`` with those arguments, if already computed.
    seed : int
        Seed of the added noise.
    probe : NoiseProbe, optional
        :func:`noise_probe` of ``stack`` with ``seed``, if already drawn (it is the same for every
        measure of a stack; ``seed`` is then ignored).
    """
    if probe is None:
        probe = noise_probe(stack, seed=seed)
    sigma, pick = probe.image_sigma_grey, probe.pick
    kw = dict(window_px=window_px, stride_px=stride_px, optics=optics, band_cyc_per_px=band_cyc_per_px,
              sml_threshold=sml_threshold)
    base = (np.asarray(measures, np.float32)[pick] if measures is not None
            else focus_measure(probe.frames, method, **kw))
    rng = probe.generator()
    # the floor: the measure of noise alone, in frames of the stack's size (its border, where the
    # windows are mirrored, left out)
    fp = focus_measure(probe.pure, method, **kw)
    bd = window_px // 2
    fp = fp[:, bd:fp.shape[1] - bd, bd:fp.shape[2] - bd] if min(fp.shape[1:]) > 2 * bd + 2 else fp
    mean_floor, var_floor = float(fp.mean()), float(fp.var())
    # the slope: the increment's variance against F, over the samples clearly above the floor (below it
    # the selection by F's own noise bends the relation)
    again = focus_measure(probe.noisy, method, **kw)
    # binned by the mean of the two measures, which the increment's noise does not move (to first order)
    x, d = _increments_above(base.ravel(), again.ravel(), mean_floor + NOISE_FIT_SIGMAS * np.sqrt(var_floor),
                             rng, NOISE_SAMPLES)
    xs, vs, ns = [], [], []
    if x.size >= 64:
        edges = np.unique(np.quantile(x, np.linspace(0.0, 1.0, NOISE_BINS + 1)))
        which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(edges) - 2)
        key = which.astype(np.uint8) if len(edges) <= 256 else which  # a stable sort of bytes is a radix sort
        order = np.argsort(key, kind="stable")  # the samples bin by bin, each bin in its original order
        bounds = np.searchsorted(which[order], np.arange(len(edges)))
        x_o, d_o = x[order], d[order]
        for b in range(len(edges) - 1):
            lo, hi = bounds[b], bounds[b + 1]
            if hi - lo < 16:
                continue
            db = d_o[lo:hi]
            mad = np.median(np.abs(db - np.median(db)))
            xs.append(x_o[lo:hi].mean())
            vs.append((1.4826 * mad) ** 2)
            ns.append(hi - lo)
    xs, vs, ns = np.array(xs), np.array(vs), np.array(ns, float)
    if len(xs) < 2 or not np.any(vs > 0):  # no texture: the floor alone
        return FocusNoise(sigma, var_floor, 0.0, method, mean_floor)
    # least squares of a line through the bins (of equal counts)
    a_mat = np.stack([np.ones_like(xs), xs], 1) * np.sqrt(ns)[:, None]
    coef = np.linalg.lstsq(a_mat, vs * np.sqrt(ns), rcond=None)[0]
    return FocusNoise(sigma, var_floor, max(float(coef[1]), 0.0), method, mean_floor)


def texture_energy(stack) -> np.ndarray:
    """The texture energy of each pixel (:func:`texture_centroid_offset`), float64 (H, W)."""
    arr = as_stack(stack)
    g_max = g_min = None
    for f in arr:
        g = (cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3, borderType=_BORDER) ** 2
             + cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3, borderType=_BORDER) ** 2)
        g = cv2.boxFilter(g, cv2.CV_32F, (3, 3), borderType=_BORDER)
        g_max = g if g_max is None else np.maximum(g_max, g)
        g_min = g if g_min is None else np.minimum(g_min, g)
    return (g_max - g_min).astype(np.float64)


def texture_centroid_offset(stack, method: str = "fft", *, window_px: int = 15, stride_px: int | None = None,
                            energy=None):
    """Where, within each pixel's focus window, its texture lies: the offset (px) of the centroid of the
    window's weights times the texture energy from the pixel, ``(o_x, o_y)`` each (H, W) float64.

    The texture energy of a pixel is ``e = max_k G_k - min_k G_k`` over the frames of its 3x3-box-smoothed
    gradient energy ``G = S_x² + S_y²`` (Sobel): what it adds to a measure when in focus, less the
    noise that it has in every frame. The window's weight is that of the measure: ``h²`` of the Hann
    window for ``"fft"`` on its patch grid of stride ``stride_px`` (default ``window_px // 2``), the patch
    sums interpolated to the pixels as :func:`focus_measure` does; the box of ``window_px`` for the others.
    A window whose texture sits off its centre measures the surface there: a depth map of a sloped
    surface is biased by ``∇z . o`` (:func:`microservo.cosim.vision.depth.depth_from_focus`).
    ``energy``: :func:`texture_energy` of ``stack``, if already computed (the same for every measure).
    """
    arr = as_stack(stack) if energy is None else None
    _check_method(method)
    if energy is None:
        w = _check_window(window_px, arr.shape[1:])
        e = texture_energy(arr)
    else:
        e = np.asarray(energy, np.float64)
        w = _check_window(window_px, e.shape)
    h_img, w_img = e.shape
    yy, xx = np.mgrid[0:h_img, 0:w_img].astype(np.float64)
    xx -= w_img / 2.0  # about the frame centre: small sums
    yy -= h_img / 2.0
    if method == "fft":
        s = max(1, w // 2) if stride_px is None else int(stride_px)
        kern = hann_window(w).astype(np.float64) ** 2
        c = (w - 1) // 2
        n_rows, n_cols = (h_img - w) // s + 1, (w_img - w) // s + 1

        def weighted(img):
            full = cv2.filter2D(img, cv2.CV_64F, kern, borderType=_BORDER)
            grid = full[c:c + (n_rows - 1) * s + 1:s, c:c + (n_cols - 1) * s + 1:s].astype(np.float32)
            pm = PatchMeasures(grid[None], _grid_centres(n_rows, w, s), _grid_centres(n_cols, w, s), w, s)
            return upsample_patch_grid(pm, (h_img, w_img))[0].astype(np.float64)
    else:
        def weighted(img):
            return cv2.boxFilter(img, cv2.CV_64F, (w, w), normalize=True, borderType=_BORDER)
    m0 = weighted(e)
    with np.errstate(divide="ignore", invalid="ignore"):
        ox = np.where(m0 > 0, weighted(e * xx) / m0 - xx, 0.0)
        oy = np.where(m0 > 0, weighted(e * yy) / m0 - yy, 0.0)
    return ox, oy
