"""The translation Lucas-Kanade loop compiled from C, used only where it gives the Python loop's bits.

:func:`microservo.cosim.vision.lk.refine_translation` (plain SSD) spends a frame of the visual
servo mostly in per-call overheads: one ``cv2.getRectSubPix`` per feature and iteration and a
dozen small array calls per iteration. ``kernels/lk_translation.c`` runs the same loop in one
call: the same bilinear sampling (``getRectSubPix``'s float arithmetic), the same sums in the same
order as ``np.matmul`` and ``np.einsum`` make them, the same stopping rules (the file's header
says which operation is which).

It is built the way the stage FMU is built, once per source hash, into the folder ``kernels/``
of the FMU cache with its SHA-256 beside it: a library that does not match it is rebuilt, never
loaded (:mod:`microservo.fmus.native`, as the FMU cache does). Before it is used for a template
size it is run beside the Python loop on seeded patches (features converging, given up on the
first-step rule, leaving the patch, several iteration limits); only if every output is the same bits is it used for that size, so a machine
whose BLAS or numpy sums in another order, or one without a compiler, keeps the Python loop and
the same results, only slower. :func:`status` says which.
"""
from __future__ import annotations

import ctypes
import math
from pathlib import Path

import cv2
import numpy as np

from microservo.fmus import native

SOURCE = Path(__file__).resolve().parent / "kernels" / "lk_translation.c"

#: Use the kernel where it is usable (False: the Python loop everywhere; benchmarks set it to time both).
enabled = True

_P = ctypes.c_void_p
KERNEL = native.Kernel(SOURCE, "lk_translation", "the Lucas-Kanade kernel", ctypes.c_int,
                       [ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int, _P, _P, _P, _P, ctypes.c_int,
                        ctypes.c_double, ctypes.c_int, ctypes.c_int, ctypes.c_double, ctypes.c_double, _P, _P])


def library_path(compiler: str) -> Path:
    """Where the kernel built from this source by ``compiler`` is cached (:func:`microservo.fmus.native.library_path`)."""
    return native.library_path(SOURCE, compiler)


def run(patches, templates, gains, centres, iterations, tolerance_px, border_px, first_step_px, first_residual):
    """The kernel on C-contiguous ``patches`` (N, H, W) float32, ``templates`` (N, P) and ``gains`` (N, 2, P)
    float64: ``(centres, residuals, inside, converged)`` as :func:`lk.refine_translation` returns them, or
    None when a sample left the block the kernel reads (the caller runs the Python loop)."""
    fn = KERNEL.fn
    n, ph, pw = patches.shape
    t = math.isqrt(templates.shape[1])
    c = np.array(centres, dtype=np.float64)  # a copy, C-contiguous
    res = np.empty(n)
    flags = np.empty((3, n), np.uint8)  # inside, converged, the kernel's scratch
    use_first = first_step_px is not None
    status = fn(n, ph, pw, t, _ptr(patches), _ptr(templates), _ptr(gains), _ptr(c), int(iterations),
                float(tolerance_px), int(border_px), int(use_first), float(first_step_px) if use_first else 0.0,
                float(first_residual), _ptr(res), _ptr(flags))
    if status != 0:
        return None
    flags = flags.view(bool)  # 0 and 1 bytes
    return c, res, flags[0], flags[1]


_ptr = native.pointer


def usable(t: int, python_loop) -> bool:
    """Whether the kernel is built and gives ``python_loop``'s bits for ``t x t`` templates (checked once
    per size on seeded patches; ``python_loop`` is :func:`lk.refine_translation` without the kernel)."""
    return enabled and KERNEL.usable(t, lambda: _agrees(t, python_loop))


def _agrees(t: int, python_loop) -> bool:
    rng = np.random.default_rng([0x1C, t])
    n, side, rk = 6, t + 2 * (8 + 2 + 2), 2
    for trial in range(12):
        img = rng.normal(128.0, 40.0, (n * side, side)).astype(np.float32)
        img = cv2.GaussianBlur(img, (5, 5), 0.8 + 0.1 * (trial % 4)).reshape(n, side, side)
        c0 = (side - t) // 2
        tmpls, gains = seeded_templates(img, t, c0)
        spread = (0.4, 1.5, 3.0, 9.0)[trial % 4]  # converging, slow, given up, leaving the patch
        starts = c0 + (t - 1) / 2.0 + rng.uniform(-spread, spread, (n, 2))
        first = (1.0, 400.0) if trial % 2 else None
        its = (3, 10, 1)[trial % 3]
        kw = {} if first is None else {"first_step_px": first[0], "first_residual": first[1]}
        want = python_loop(img, tmpls, gains, starts, its, 5e-3, rk, native=False, **kw)
        got = run(img, tmpls, gains, starts, its, 5e-3, rk, *(first or (None, math.inf)))
        if got is None or not all(np.array_equal(a, b, equal_nan=True) and a.dtype == b.dtype
                                  for a, b in zip(got, want)):
            return False
    return True


def seeded_templates(patches: np.ndarray, t: int, c0: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``t x t`` template at ``(c0, c0)`` of each of ``patches`` (N, H, W) float32, as float64 (N, t t)
    rows of float32 values, and its translation gain (N, 2, t t) from central differences: the seeded
    features the kernels' checks run on."""
    tmpls, gains = [], []
    for patch in patches:
        big = patch[c0 - 1:c0 + t + 1, c0 - 1:c0 + t + 1].astype(np.float64)
        gx = 0.5 * (big[1:-1, 2:] - big[1:-1, :-2])
        gy = 0.5 * (big[2:, 1:-1] - big[:-2, 1:-1])
        sd = np.stack([gx.ravel(), gy.ravel()], axis=1)
        tmpls.append(big[1:-1, 1:-1].ravel().astype(np.float32))
        gains.append(np.linalg.solve(sd.T @ sd, sd.T))
    return np.array(tmpls).astype(np.float64), np.ascontiguousarray(gains)


def status() -> str:
    """One line: whether the kernel is in use, and for which template sizes (or why not)."""
    return KERNEL.status("template sizes (px)", "the Python loop")
