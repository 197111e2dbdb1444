"""The ``"fft"`` focus measure's patch grid in one C call (``src/fft_grid.c``): its typed, checked wrapper.

The kernel makes :func:`microservo.cosim.vision.focus._fft_grid_sums`'s float32 sums (the separable real
transform of every patch on the stride grid) in the same order, for a block of frames, and lets go of the
GIL; the tests hold the two equal. :func:`grid` declines (returns False) wherever its arguments are not
what the kernel reads, so the caller's portable sums answer.
"""
from __future__ import annotations

import ctypes

import numpy as np

from microservo.native import backend
from microservo.native._args import address

__all__ = ["available", "grid"]

_P, _I = ctypes.c_void_p, ctypes.c_int
_FN = []


def _fn():
    if not _FN:
        _FN.append(backend.function("fft_grid", "fft_grid", _I, [_I, _I, _I, _P, _I, _I, _I, _I, _I, _P, _P, _P, _P]))
    return _FN[0]


def available() -> bool:
    """Whether the compiled grid is this process's backend (:mod:`microservo.native.backend`)."""
    return _fn() is not None


def grid(frames, window_px: int, stride_px: int, basis: tuple, out: np.ndarray) -> bool:
    """The band energy of every patch of the float32 ``frames`` (K, H, W) into ``out`` (K, n_rows, n_cols)
    float32 (C-contiguous), with ``basis`` = :func:`~microservo.cosim.vision.focus._real_dft_basis`'s arrays.
    False (``out`` not written) where the sizes, dtypes or layouts are not the kernel's."""
    arr = np.asarray(frames)
    t, _, wt, u_mat = basis
    w, s = int(window_px), int(stride_px)
    if (arr.ndim != 3 or arr.dtype != np.float32 or not isinstance(out, np.ndarray) or out.ndim != 3
            or out.dtype != np.float32 or not out.flags.c_contiguous or not out.flags.writeable
            or len(out) != len(arr) or w < 1 or s < 1 or t.ndim != 2 or t.shape[1] != w):
        return False
    m = t.shape[0]
    n_rows, n_cols = out.shape[1:]
    if (wt.size != m * m or u_mat.size != m * m or n_rows < 1 or n_cols < 1
            or (n_rows - 1) * s + w > arr.shape[1] or (n_cols - 1) * s + w > arr.shape[2]):
        return False
    if len(arr) == 0:
        return True
    arr = np.ascontiguousarray(arr)
    tt = [np.ascontiguousarray(b, dtype=np.float32) for b in basis]
    return _fn()(len(arr), arr.shape[1], arr.shape[2], address(arr), w, m, s, n_rows, n_cols, address(tt[0]),
                 address(tt[2]), address(tt[3]), address(out)) == 0
