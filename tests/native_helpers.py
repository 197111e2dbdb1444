"""Helpers of the compiled-kernel tests (tests/test_native_*.py): running the portable path in the same process,
the SIMD-off build of a kernel, memory layouts of one array, seeded textures and the inputs of LK and the search.

How the portable path runs here: each wrapper module of :mod:`microservo.native` keeps its compiled function in a
module-level list ``_FN`` (filled on the first question); a list holding ``None`` makes ``available()`` False,
so the algorithm modules take their portable numpy/OpenCV bodies. :func:`portable` swaps the lists in and out
(a context manager, so one test can run both paths on the same inputs), :func:`with_function` puts another
library's function in (the SIMD-off build). Production has no such switch: this is for the tests only.
"""
from __future__ import annotations

import contextlib
import ctypes

import cv2
import numpy as np
import pytest

from microservo import native
from microservo.native import (
    backend,
    fft_grid,
    fmi2_samples,
    frame_draws,
    lk_translation,
    render_windows,
    ssd_search,
    track_step,
)

#: Every wrapper module, by kernel name.
WRAPPERS = {"ssd_search": ssd_search, "lk_translation": lk_translation, "fft_grid": fft_grid,
            "frame_draws": frame_draws, "render_windows": render_windows, "track_step": track_step,
            "fmi2_samples": fmi2_samples}
ALL = tuple(WRAPPERS.values())
#: OpenCV's CV_CPU_AVX2 (cv2 5.x no longer exports the name).
CPU_AVX2 = getattr(cv2, "CPU_AVX2", 11)
#: The memory layouts :func:`as_layout` makes.
LAYOUTS = ("c", "padded", "step2", "fortran", "reversed", "rows2", "cols2")


def require_compiled(*modules) -> None:
    """Skip when this process runs the portable code by choice (``MICROSERVO_NATIVE=off``); fail when a kernel
    that should be compiled is not (a build failure is a failure here)."""
    if native.mode() == "off":
        pytest.skip("MICROSERVO_NATIVE=off: no compiled backend to compare")
    for m in modules or ALL:
        assert m.available(), native.report()


@contextlib.contextmanager
def portable(*modules):
    """Run the block with the portable path of ``modules`` (all wrappers when none are named)."""
    mods = modules or ALL
    saved = []
    for m in mods:
        m._fn()  # decided (the compiled function or None) before it is swapped out
        saved.append((m, m._FN))
    try:
        for m in mods:
            m._FN = [None]
        yield
    finally:
        for m, fn in saved:
            m._FN = fn


@contextlib.contextmanager
def with_function(module, fn):
    """Run the block with ``fn`` (a ctypes function) as ``module``'s compiled kernel."""
    module._fn()
    saved = module._FN
    module._FN = [fn]
    try:
        yield
    finally:
        module._FN = saved


def simd_off_function(name: str):
    """The kernel ``name``'s function from its build with ``MICROSERVO_NO_SIMD`` (the AVX2/FMA dispatch compiled
    out), typed as the wrapper types the default build's; and the path of that library."""
    module = WRAPPERS[name]
    ref = module._fn()
    path = backend.library_path(name, defines=("MICROSERVO_NO_SIMD",))
    lib = ctypes.CDLL(str(path))
    fn = lib[ref.__name__]
    fn.restype, fn.argtypes = ref.restype, ref.argtypes
    return fn, path


def opencv_runs_avx2() -> bool:
    """Whether OpenCV runs its AVX2 code here: the CPU has AVX2 and OpenCV's optimized code is on."""
    return bool(cv2.useOptimized() and cv2.checkHardwareSupport(CPU_AVX2))


def as_layout(arr: np.ndarray, kind: str) -> np.ndarray:
    """``arr``'s values in another memory layout (a view into a larger or reordered buffer): ``c`` a C-contiguous
    copy, ``padded`` the last axis cut from a wider buffer (``big[..., :w]``), ``step2`` every other entry of
    the first axis (``big[::2]``), ``fortran`` Fortran order, ``reversed`` negative strides on every axis,
    ``rows2`` every other entry of the second axis, ``cols2`` every other entry of the last axis."""
    a = np.asarray(arr)
    if kind == "c":
        return np.ascontiguousarray(a).copy()
    if kind == "fortran":
        return np.asfortranarray(a).copy(order="F")
    if kind == "reversed":
        rev = (slice(None, None, -1),) * a.ndim
        return a[rev].copy()[rev]
    if a.ndim == 0:
        return a.copy()
    if kind == "padded":
        big = np.full(a.shape[:-1] + (a.shape[-1] + 3,), 77, a.dtype)
        big[..., :a.shape[-1]] = a
        return big[..., :a.shape[-1]]
    if kind == "step2":
        big = np.full((2 * a.shape[0],) + a.shape[1:], 77, a.dtype)
        big[::2] = a
        return big[::2]
    if kind == "rows2" and a.ndim >= 2:
        big = np.full(a.shape[:1] + (2 * a.shape[1],) + a.shape[2:], 77, a.dtype)
        big[:, ::2] = a
        return big[:, ::2]
    if kind in ("rows2", "cols2"):
        big = np.full(a.shape[:-1] + (2 * a.shape[-1],), 77, a.dtype)
        big[..., ::2] = a
        return big[..., ::2]
    raise ValueError(kind)


def blurred_noise(rng: np.random.Generator, shape, sigma_px: float = 1.5, mean: float = 128.0,
                  std: float = 40.0) -> np.ndarray:
    """Seeded texture: normal noise smoothed by ``cv2.GaussianBlur`` (float32, about ``mean`` +- ``std``)."""
    img = rng.normal(0.0, 1.0, shape).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT_101)
    img *= np.float32(std / max(float(img.std()), 1e-6))
    return img + np.float32(mean)


def texture_frame(shape, shift_px=(0.0, 0.0), seed: int = 7, noise_grey: float = 2.0,
                  noise_seed: int | None = None) -> np.ndarray:
    """Seeded band-limited periodic texture (40 grey RMS about 128) moved by ``shift_px`` = (d_col, d_row) exactly
    (a Fourier shift), plus seeded noise, as uint8: the same texture at any shift."""
    h, w = shape
    g = np.random.default_rng(seed)
    spec = np.fft.fft2(g.normal(size=(h, w)))
    fy, fx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(w)[None, :]
    spec *= np.exp(-2 * (np.pi * 1.5) ** 2 * (fx ** 2 + fy ** 2))
    spec *= 40.0 / np.real(np.fft.ifft2(spec)).std()
    img = 128 + np.real(np.fft.ifft2(spec * np.exp(-2j * np.pi * (fx * shift_px[0] + fy * shift_px[1]))))
    noise = np.random.default_rng(seed * 1000 + 1 if noise_seed is None else noise_seed).normal(0, noise_grey, (h, w))
    return np.clip(np.round(img + noise), 0, 255).astype(np.uint8)


def lk_inputs(rng: np.random.Generator, n: int, t: int, side: int, spread_px: float = 1.0):
    """LK's inputs for ``n`` features of ``t`` px templates in ``side`` x ``side`` float32 patches: the patches
    (smoothed noise), templates cut at each patch's centre (float64 of float32 values, as the tracker's),
    their gains, and starts within ``spread_px`` of the true centre. Returns (patches, templates, gains,
    starts, true centre)."""
    from microservo.cosim.vision import lk

    patches = blurred_noise(rng, (n * side, side), 1.2).reshape(n, side, side)
    o = (side - t) // 2
    tmpls, gains = [], []
    for j in range(n):
        big = patches[j, o - 1:o + t + 1, o - 1:o + t + 1].astype(np.float64)
        gx, gy = lk.central_gradients(big)
        tmpls.append(big[1:-1, 1:-1].ravel().astype(np.float32).astype(np.float64))
        gains.append(lk.prepare_gain(gx, gy))
    centre = o + (t - 1) / 2.0
    starts = centre + rng.uniform(-spread_px, spread_px, (n, 2))
    return patches, np.array(tmpls), np.array(gains), starts, centre


def same(a, b, what: str = "") -> None:
    """``a`` and ``b`` are the same values (NaN where NaN), recursively through tuples and lists."""
    if isinstance(a, (tuple, list)):
        assert isinstance(b, (tuple, list)) and len(a) == len(b), (what, type(a), type(b))
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{what}[{i}]")
        return
    if a is None or b is None:
        assert a is b, what
        return
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=what)
    assert np.asarray(a).dtype == np.asarray(b).dtype, (what, np.asarray(a).dtype, np.asarray(b).dtype)


def outcome(fn, *args, **kwargs):
    """``("ok", result)`` or ``("raised", exception type)`` of ``fn(*args, **kwargs)``."""
    try:
        return "ok", fn(*args, **kwargs)
    except Exception as exc:  # noqa: BLE001 - the type is what is compared
        return "raised", type(exc)


def same_outcome(a, b, what: str = "") -> None:
    """Two :func:`outcome` values are the same: equal results, or the same exception type."""
    assert a[0] == b[0], (what, a, b)
    if a[0] == "raised":
        assert a[1] is b[1], (what, a[1], b[1])
    else:
        same(a[1], b[1], what)


def close_floats(a, b, rel: float = 1e-4, what: str = "") -> None:
    """``a`` and ``b`` within ``rel`` relative (of the larger magnitude, or absolute under 1)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape, what
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=what)
    ok = ~np.isnan(a)
    scale = np.maximum(np.maximum(np.abs(a[ok]), np.abs(b[ok])), 1.0)
    assert (np.abs(a[ok] - b[ok]) <= rel * scale).all(), what



class Counting:
    """A kernel function that counts its calls (and their return codes), to show that the compiled path ran
    rather than declined."""

    def __init__(self, fn):
        self.fn, self.codes = fn, []
        self.restype, self.argtypes, self.__name__ = fn.restype, fn.argtypes, fn.__name__

    def __call__(self, *args):
        code = self.fn(*args)
        self.codes.append(code)
        return code

    @property
    def ran(self) -> int:
        """Calls that returned 0 (the kernel's answer was used)."""
        return sum(1 for c in self.codes if c == 0)


@contextlib.contextmanager
def counting(module):
    """Run the block with ``module``'s compiled function counted; yields the :class:`Counting`."""
    c = Counting(module._fn())
    with with_function(module, c):
        yield c
