"""Argument checks shared by the kernel wrappers: what a C kernel needs of an array, said as numpy would."""
from __future__ import annotations

import numpy as np

__all__ = ["address", "contiguous", "indices"]


def contiguous(name: str, a, dtype, ndim: int) -> np.ndarray:
    """``a`` as a C-contiguous array of ``dtype`` with ``ndim`` dimensions (copied only where it is not one);
    ValueError naming ``name`` otherwise."""
    arr = np.asarray(a)
    if arr.ndim != ndim:
        raise ValueError(f"{name} has shape {arr.shape}; {ndim} dimensions are required")
    if arr.dtype != dtype:
        arr = arr.astype(dtype)
    return np.ascontiguousarray(arr)


def indices(name: str, which, size: int) -> np.ndarray:
    """``which`` as C-contiguous int64 indices into an axis of ``size``, negative ones counted from the end
    (numpy's rule); IndexError as numpy words it for one out of range."""
    idx = np.asarray(which)
    if idx.dtype.kind not in "iu" and idx.size:
        raise IndexError(f"{name}: arrays used as indices must be of integer type, not {idx.dtype}")
    idx = np.ascontiguousarray(idx, dtype=np.int64).reshape(-1)
    bad = (idx < -size) | (idx >= size)
    if bad.any():
        raise IndexError(f"index {int(idx[bad][0])} is out of bounds for axis 0 with size {size}")
    return np.where(idx < 0, idx + size, idx).astype(np.int64)


def address(a: np.ndarray) -> int:
    """The address of a C-contiguous array's first element, for a ``c_void_p`` argument."""
    return a.ctypes.data

