"""The translation Lucas-Kanade loop in one C call (``src/lk_translation.c``): its typed, checked wrapper.

The kernel runs :func:`microservo.cosim.vision.lk.refine_translation`'s loop (plain SSD, no gain and bias):
the same bilinear samples as ``cv2.getRectSubPix``, the same sums in the same order, the same stopping
rules; the tests hold the two equal. :func:`refine` declines (returns None) wherever its arguments are
not what the kernel reads, so the caller's portable loop answers, with its own errors for bad input.
"""
from __future__ import annotations

import ctypes
import math

import numpy as np

from microservo.native import backend
from microservo.native._args import address

__all__ = ["available", "refine"]

_P, _I, _D = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
_FN = []


def _fn():
    if not _FN:
        _FN.append(backend.function("lk_translation", "lk_translation", _I,
                                    [_I, _I, _I, _I, _P, _P, _P, _P, _I, _D, _I, _I, _D, _D, _P, _P]))
    return _FN[0]


def available() -> bool:
    """Whether the compiled loop is this process's backend (:mod:`microservo.native.backend`)."""
    return _fn() is not None


def refine(patches, templates, gains, centres, iterations, tolerance_px, border_px, first_step_px=None,
           first_residual=math.inf):
    """``(centres, residuals, inside, converged)`` as :func:`lk.refine_translation` returns them, or None where
    the kernel does not take these arguments (shapes that do not match, non-finite starts, a negative border,
    a sample leaving the block it reads): the caller runs the portable loop.

    ``patches`` (N, H, W) float32, ``templates`` (N, t t) and ``gains`` (N, 2, t t) float64 and ``centres``
    (N, 2) are copied to C-contiguous arrays where they are not."""
    try:
        p = np.asarray(patches)
        tm = np.asarray(templates)
        g = np.asarray(gains)
        c = np.array(centres, dtype=np.float64, order="C")  # a C-contiguous copy: the kernel updates it
        iterations, border = int(iterations), int(border_px)
        tolerance = float(tolerance_px)
        first = None if first_step_px is None else float(first_step_px)
        first_res = float(first_residual)
    except (TypeError, ValueError):
        return None
    if p.dtype != np.float32 or tm.dtype != np.float64 or g.dtype != np.float64 or p.ndim != 3 or tm.ndim != 2:
        return None
    n = len(tm)
    t = math.isqrt(tm.shape[1])
    if (n == 0 or t * t != tm.shape[1] or len(p) != n or g.shape != (n, 2, t * t) or c.shape != (n, 2)
            or not np.isfinite(c).all() or border < 0 or iterations < 0 or not math.isfinite(tolerance)
            or (first is not None and math.isnan(first)) or math.isnan(first_res)
            or p.shape[1] < t + 2 or p.shape[2] < t + 2):
        return None
    p, tm, g = np.ascontiguousarray(p), np.ascontiguousarray(tm), np.ascontiguousarray(g)
    res = np.empty(n)
    flags = np.empty((3, n), np.uint8)  # inside, converged, the kernel's scratch
    use_first = first is not None
    if _fn()(n, p.shape[1], p.shape[2], t, address(p), address(tm), address(g), address(c), iterations, tolerance,
             border, int(use_first), first if use_first else 0.0, first_res, address(res), address(flags)) != 0:
        return None
    flags = flags.view(bool)  # 0 and 1 bytes
    return c, res, flags[0], flags[1]
