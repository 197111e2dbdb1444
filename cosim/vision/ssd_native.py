"""The coarse SSD search of every feature compiled from C, used only where it gives the numpy search's minima.

:func:`microservo.cosim.vision.ssd.coarse_minima` evaluates the SSD of each template at every placement
of its search (289 of them for the servo's +-8 px) in double precision, in a fixed order of sums
(:func:`~microservo.cosim.vision.ssd.ssd_minimum_reference`): a search is then a function of its patch
and template alone, not of a library's arithmetic. numpy does that in about a millisecond a feature;
``kernels/ssd_search.c`` does the same sums for all features in one call (tens of microseconds, a
fraction of one ``cv2.matchTemplate`` call's cost on these sizes).

It is built like the stage FMU (:mod:`microservo.fmus.native`: once per source hash, cached with its
SHA-256 beside it). Before it is used for a template size it is run beside the numpy search on seeded
patches (textures, flat patches where every placement ties, NaN pixels, several borders); only if every
minimum is the same is it used for that size, so a machine without a compiler, or one whose compiler
sums otherwise, keeps the numpy search and the same minima, only slower. :func:`status` says which.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import cv2
import numpy as np

from microservo.fmus import native

SOURCE = Path(__file__).resolve().parent / "kernels" / "ssd_search.c"

#: Use the kernel where it is usable (False: the numpy search everywhere; benchmarks set it to time both).
enabled = True

_P = ctypes.c_void_p
KERNEL = native.Kernel(SOURCE, "ssd_minima", "the SSD search kernel", ctypes.c_int,
                       [ctypes.c_int, ctypes.c_int, ctypes.c_int, _P, _P, _P, ctypes.c_int, ctypes.c_int, _P])


def run(patches: np.ndarray, templates: np.ndarray, which: np.ndarray, border_px: int) -> np.ndarray | None:
    """The kernel on C-contiguous float32 ``patches`` (M, H, W) and ``templates`` (N, t, t), ``which`` (M,)
    int64 template indices: the (x, y) top-left placement of each minimum, (M, 2) int64, or None when the
    sizes leave no placement."""
    m, ph, pw = patches.shape
    t = templates.shape[1]
    out = np.empty((m, 2), np.int64)
    status = KERNEL.fn(m, ph, pw, native.pointer(patches), native.pointer(which), native.pointer(templates), t,
                       int(border_px), native.pointer(out))
    return out if status == 0 else None


def usable(t: int, reference) -> bool:
    """Whether the kernel is built and gives ``reference``'s minima for ``t x t`` templates (checked once per
    size on seeded patches; ``reference(patch, template, border_px) -> (x, y)`` is the numpy search)."""
    return enabled and KERNEL.usable(t, lambda: _agrees(t, reference))


def _agrees(t: int, reference) -> bool:
    rng = np.random.default_rng([0x55D, t])
    for trial in range(10):
        side = t + 2 * (3 + 8) + trial % 3  # the servo's search, and uneven sizes
        n = 1 + trial % 4
        img = rng.normal(128.0, 40.0, (n * side, side)).astype(np.float32)
        img = cv2.GaussianBlur(img, (5, 5), 0.7 + 0.3 * (trial % 3)).reshape(n, side, side)
        if trial == 3:  # flat: every placement ties, the first one is the minimum
            img[:] = np.float32(77.25)
        if trial == 5:  # a NaN pixel: the placements that read it are never the minimum
            img[0, side // 2, side // 2] = np.nan
        tmpls = np.ascontiguousarray(rng.normal(128.0, 40.0, (n + 1, t, t)).astype(np.float32))
        which = np.ascontiguousarray(rng.permutation(n + 1)[:n].astype(np.int64))
        for j in range(n):  # a noisy copy of a patch's square: a clear minimum, and ties elsewhere
            x, y = (int(v) for v in rng.integers(3, side - t - 3 + 1, 2))
            tmpls[which[j]] = img[j, y:y + t, x:x + t] + rng.normal(0, 0.5 * (trial % 2), (t, t)).astype(np.float32)
        border = 1 + trial % 4
        got = run(np.ascontiguousarray(img), tmpls, which, border)
        want = [reference(img[j], tmpls[which[j]], border) for j in range(n)]
        if got is None or [tuple(v) for v in got.tolist()] != [tuple(w) for w in want]:
            return False
    return True


def status() -> str:
    """One line: whether the kernel is in use, and for which template sizes (or why not)."""
    return KERNEL.status("template sizes (px)", "the numpy search")
