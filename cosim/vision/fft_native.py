"""The ``"fft"`` focus measure's patch grid compiled from C, used only where it gives the numpy sums' bits.

:func:`microservo.cosim.vision.focus._fft_grid_stack` is a separable real transform of every patch
(two small matrix products a patch) whose sums have a fixed order (:func:`~microservo.cosim.vision.focus.
_fft_grid_sums`, float32, each product rounded then added), so that its numbers do not depend on a BLAS.
``kernels/fft_grid.c`` makes the same sums, eight coefficients a step and four patch columns or
coefficients at once, in one call for a block of frames (it lets go of the GIL: the stack's frames are
shared among threads).

It is built like the stage FMU (:mod:`microservo.fmus.native`: once per source hash, cached with its
SHA-256 beside it). Before it is used for a window size it is run beside the numpy sums on seeded stacks
(several strides, frame sizes, flat and zero frames); only if every value is the same bits is it used for
that size, so a machine without a compiler, or one whose compiler rounds otherwise, keeps the numpy sums
and the same numbers, only slower. :func:`status` says which.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from microservo.fmus import native

SOURCE = Path(__file__).resolve().parent / "kernels" / "fft_grid.c"

#: Use the kernel where it is usable (False: the numpy sums everywhere; benchmarks set it to time both).
enabled = True

_P, _I = ctypes.c_void_p, ctypes.c_int
KERNEL = native.Kernel(SOURCE, "fft_grid", "the fft focus-measure kernel", _I,
                       [_I, _I, _I, _P, _I, _I, _I, _I, _I, _P, _P, _P, _P])


def run(arr: np.ndarray, window_px: int, stride_px: int, basis: tuple, out: np.ndarray) -> bool:
    """The kernel on the C-contiguous float32 frames ``arr`` (K, H, W) into ``out`` (K, n_rows, n_cols), with
    ``basis`` = :func:`~microservo.cosim.vision.focus._real_dft_basis`'s arrays; False (``out`` not written)
    when the sizes are outside the kernel's limits."""
    t, _, wt, u_mat = basis
    k, h, w = arr.shape
    n_rows, n_cols = out.shape[1:]
    if not (out.flags.c_contiguous and out.dtype == np.float32 and arr.dtype == np.float32):
        return False
    return KERNEL.fn(k, h, w, native.pointer(arr), int(window_px), t.shape[0], int(stride_px), n_rows, n_cols,
                     native.pointer(t), native.pointer(wt), native.pointer(u_mat), native.pointer(out)) == 0


def usable(window_px: int, reference) -> bool:
    """Whether the kernel is built and gives ``reference``'s bits for ``window_px`` windows (checked once per
    size on seeded stacks; ``reference(arr, window_px, stride_px, band)`` is the numpy sums)."""
    return enabled and KERNEL.usable(int(window_px), lambda: _agrees(int(window_px), reference))


def _agrees(w: int, reference) -> bool:
    from microservo.cosim.vision.focus import _real_dft_basis, fft_band

    rng = np.random.default_rng([0xFF7, w])
    for trial in range(6):
        s = (1, max(1, w // 2), w, 3)[trial % 4]
        h, wi = w + 3 * s + trial % 3, w + 5 * s + 2 * (trial % 2)
        arr = rng.normal(120.0, 45.0, (1 + trial % 3, h, wi)).astype(np.float32)
        if trial == 2:
            arr[0] = 0.0  # an exactly zero window gives exactly 0
        if trial == 4:
            arr[-1] = np.float32(37.5)  # flat: only the mean, removed
        band = fft_band(w) if trial % 2 == 0 else (0.0, 0.5)
        basis = _real_dft_basis(w, (float(band[0]), float(band[1])))
        want = reference(arr, w, s, band)
        got = np.empty_like(want)
        if not run(np.ascontiguousarray(arr), w, s, basis, got) or not np.array_equal(got, want):
            return False
    return True


def status() -> str:
    """One line: whether the kernel is in use, and for which window sizes (or why not)."""
    return KERNEL.status("window sizes (px)", "the numpy sums")
