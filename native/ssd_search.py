"""The coarse SSD search of every feature in one C call (``src/ssd_search.c``): its typed, checked wrapper.

The kernel evaluates :func:`microservo.cosim.vision.ssd.coarse_minima`'s sums (each ``S(x, y)`` in
double, squares summed down each template column, the columns left to right) and returns the same
minima; the tests hold the two equal. :func:`minima` checks every argument before the call, so bad
input raises the portable path's error instead of reaching C.
"""
from __future__ import annotations

import ctypes

import numpy as np

from microservo.native import backend
from microservo.native._args import address, contiguous, indices

__all__ = ["available", "checked", "minima"]

_P, _I = ctypes.c_void_p, ctypes.c_int
_FN = []


def _fn():
    if not _FN:
        _FN.append(backend.function("ssd_search", "ssd_minima", _I, [_I, _I, _I, _P, _P, _P, _I, _I, _P]))
    return _FN[0]


def available() -> bool:
    """Whether the compiled search is this process's backend (:mod:`microservo.native.backend`)."""
    return _fn() is not None


def checked(patches, templates, which, border_px: int):
    """The search's arguments checked as one: ``(patches, templates, which, border)`` with ``patches`` (M, H, W)
    and square ``templates`` (N, t, t) as arrays, ``which`` (M,) int64 indices into ``templates`` (negative ones
    counted from the end, numpy's IndexError past either end) and ``border`` an int >= 0; ValueError naming
    the argument otherwise. The portable search checks its arguments here too, so both raise alike."""
    p, tm = np.asarray(patches), np.asarray(templates)
    if p.ndim != 3:
        raise ValueError(f"patches have shape {p.shape}; (M, H, W) is required")
    if tm.ndim != 3 or tm.shape[1] != tm.shape[2]:
        raise ValueError(f"templates have shape {tm.shape}; square (N, t, t) templates are required")
    idx = indices("which", which, len(tm))
    if len(idx) != len(p):
        raise ValueError(f"which has {len(idx)} entries for {len(p)} patches; one per patch is required")
    border = int(border_px)
    if border < 0:
        raise ValueError(f"border_px={border_px!r} is not allowed; >= 0 is required")
    return p, tm, idx, border


def minima(patches, templates, which, border_px: int) -> np.ndarray | None:
    """Top-left ``(x, y)`` (M, 2) int64 of the SSD minimum of template ``which[k]`` in patch ``k``, over the
    placements ``border_px`` or more inside every edge; None when the sizes leave no placement or exceed the
    kernel's limits (the caller's portable code then answers).

    The arguments are :func:`checked` first. ``patches`` and ``templates`` float32 are taken C-contiguous
    (copied where they are not). Patches or templates of another dtype than float32 are declined (None): the
    portable search sums their own values."""
    p, tm, idx, border = checked(patches, templates, which, border_px)
    if p.dtype != np.float32 or tm.dtype != np.float32:
        return None
    p = contiguous("patches", p, np.float32, 3)
    tm = contiguous("templates", tm, np.float32, 3)
    m, ph, pw = p.shape
    if m == 0:
        return np.empty((0, 2), np.int64)
    out = np.empty((m, 2), np.int64)
    if _fn()(m, ph, pw, address(p), address(idx), address(tm), tm.shape[1], border, address(out)) != 0:
        return None
    return out
