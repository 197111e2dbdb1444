"""The camera's windows of a flat scene at a translation, rendered and noised in one C call
(``src/render_windows.c``): its typed, checked wrapper.

The kernel makes, pixel by pixel, the arithmetic of
:meth:`microservo.cosim.microscope.camera.Camera.render_windows`'s translation path: the bilinear sample
of ``cv2.remap`` (or ``cv2.warpAffine``) at ``s (x0 + i) + tx``, the noise bank's sample at ``(oy, ox)``, the
shot and read noise and the rounding and saturation to the bit depth; the tests hold the two equal.
:func:`render` declines (returns False) where its arguments are not what the kernel reads, so the caller's
portable path answers.

The arguments travel as one :class:`RenderArgs` structure (named fields, mirrored by ``struct
render_args`` in C), one per thread, refilled per call where its arguments changed.
"""
from __future__ import annotations

import ctypes
import math
import threading

import numpy as np

from microservo.native import backend

__all__ = ["MAX_WIDTH_PX", "NOISE_NONE", "NOISE_READ", "NOISE_SHOT", "RenderArgs", "available", "render",
           "render_stack"]

#: The widest window the kernel renders (its MAX_W); wider ones take the portable path.
MAX_WIDTH_PX = 4096
#: Noise modes of the kernel: none, read noise only, shot and read noise.
NOISE_NONE, NOISE_READ, NOISE_SHOT = 0, 1, 2

_I64, _D, _P = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p


class RenderArgs(ctypes.Structure):
    """``struct render_args`` of ``src/render_windows.c``: a frame's windows and noise, by name."""

    _fields_ = [("level", _P), ("level_w", _I64), ("level_h", _I64), ("stride", _I64), ("n_windows", _I64),
                ("w", _I64), ("h", _I64), ("tx", _D), ("ty", _D), ("windows", _P), ("bank", _P), ("bank_w", _I64),
                ("bank_y", _I64), ("bank_x", _I64), ("negative", _I64), ("noise_mode", _I64), ("out16", _I64),
                ("maxval", _I64), ("inv_gain", _D), ("read_var", _D), ("read_sigma", _D), ("out", _P)]


_FN = []
_local = threading.local()


def _fn():
    if not _FN:
        _FN.append(backend.function("render_windows", "render_windows_args", ctypes.c_int,
                                    [ctypes.POINTER(RenderArgs)]))
    return _FN[0]


def available() -> bool:
    """Whether the compiled render is this process's backend (:mod:`microservo.native.backend`)."""
    return _fn() is not None


class _Call:
    """One thread's :class:`RenderArgs` and what it was last filled with (held, so that the next frame of the same
    camera sets only what changed: an array's address costs microseconds to read), with the windows' and the
    stacks' buffers :func:`render_stack` fills (their addresses read once)."""

    def __init__(self):
        self.args = RenderArgs()
        self.ref = ctypes.byref(self.args)
        self.level = self.bank = self.noise = None
        self.wins: dict = {}  # n -> (int64 (n, 4) buffer, its address)
        self.stacks: dict = {}  # (n, h, w, dtype) -> (buffer, its address)


def _call() -> _Call:
    got = getattr(_local, "call", None)
    if got is None:
        got = _local.call = _Call()
    return got


def _arrays_ok(level, bank) -> bool:
    return (isinstance(level, np.ndarray) and level.dtype == np.float32 and level.ndim == 2
            and level.flags.c_contiguous and isinstance(bank, np.ndarray) and bank.dtype == np.float32
            and bank.ndim == 2 and bank.flags.c_contiguous)


def _fill(c: _Call, level, s, tx, ty, windows, bank, oy, ox, negative, noise, n: int, h: int, w: int,
          rows: list | None = None) -> bool:
    """Fill ``c.args`` with everything but the output (False where the arguments are not the kernel's);
    ``rows``: ``windows.tolist()``, where the caller has it."""
    if c.level is not level or c.bank is not bank:  # an array's dtype, shape and layout stay with the array
        if not _arrays_ok(level, bank):
            return False
        a = c.args
        a.level, a.level_w, a.level_h = level.ctypes.data, level.shape[1], level.shape[0]
        a.bank, a.bank_w = bank.ctypes.data, bank.shape[1]
        c.level, c.bank = level, bank
    wins = np.asarray(windows)
    if wins.shape != (n, 4) or wins.dtype.kind not in "iu" or n == 0 or w < 1 or h < 1 or w > MAX_WIDTH_PX:
        return False
    mode, inv_gain, read_var, read_sigma, maxval = noise
    oy, ox, s = int(oy), int(ox), int(s)
    if (s < 1 or oy < 0 or ox < 0 or mode not in (NOISE_NONE, NOISE_READ, NOISE_SHOT)
            or not (math.isfinite(tx) and math.isfinite(ty))):
        return False
    y_end, x_end = bank.shape[0] - oy - h, bank.shape[1] - ox - w  # the last window origin the bank holds
    for x0, y0, ww, hh in wins.tolist() if rows is None else rows:
        if ww != w or hh != h or x0 < 0 or y0 < 0 or y0 > y_end or x0 > x_end:
            return False
    a = c.args
    if c.noise != noise:
        a.noise_mode, a.inv_gain, a.read_var, a.read_sigma, a.maxval = (int(mode), float(inv_gain), float(read_var),
                                                                        float(read_sigma), int(maxval))
        c.noise = noise
    held = c.wins.get(n)
    if held is None:
        buf = np.empty((n, 4), np.int64)
        held = c.wins[n] = (buf, buf.ctypes.data)
    held[0][:] = wins  # the windows in a buffer whose address is known
    a.stride, a.n_windows, a.w, a.h, a.tx, a.ty = s, n, w, h, float(tx), float(ty)
    a.windows, a.bank_y, a.bank_x, a.negative = held[1], oy, ox, bool(negative)
    return True


def render(level: np.ndarray, s: int, tx: float, ty: float, windows: np.ndarray, bank: np.ndarray, oy: int, ox: int,
           negative: bool, noise: tuple, out: np.ndarray) -> bool:
    """Render ``windows`` (N, 4) of ``(x0, y0, w, h)`` (one size) of the float32 ``level`` at stride ``s`` and
    offset ``(tx, ty)`` (level samples) into ``out`` (N, h, w) uint8 or uint16, with the float32 noise ``bank``
    sampled at ``(oy + y, ox + x)`` and ``noise = (mode, inv_gain, read_var, read_sigma, maxval)``.

    False (``out`` not fully written) where the arguments are not the kernel's: another dtype or layout, a
    window wider than :data:`MAX_WIDTH_PX`, the bank too small for a window, or a sample whose neighbours
    leave the level (the border path)."""
    if not (isinstance(out, np.ndarray) and out.ndim == 3 and out.dtype in (np.uint8, np.uint16)
            and out.flags.c_contiguous and out.flags.writeable):
        return False
    c = _call()
    n, h, w = out.shape
    if not _fill(c, level, s, tx, ty, windows, bank, oy, ox, negative, noise, n, h, w):
        return False
    a = c.args
    a.out16, a.out = out.dtype == np.uint16, out.ctypes.data
    return _fn()(c.ref) == 0


def render_stack(level: np.ndarray, s: int, tx: float, ty: float, windows: np.ndarray, bank: np.ndarray, oy: int,
                 ox: int, negative: bool, noise: tuple, dtype, rows: list | None = None) -> np.ndarray | None:
    """:func:`render` of ``windows`` (N, 4), all of one size ``(w, h)``, into a new ``(N, h, w)`` array of
    ``dtype`` (uint8 or uint16), or None where :func:`render` declines. The kernel writes into a buffer this
    thread keeps per shape (its address read once); the result is a copy of it. ``rows``: ``windows.tolist()``,
    where the caller has it."""
    wins = np.asarray(windows)
    if wins.ndim != 2 or wins.shape[1] != 4 or not len(wins) or wins.dtype.kind not in "iu":
        return None
    if rows is None:
        rows = wins.tolist()
    n, w, h = len(rows), rows[0][2], rows[0][3]
    dt = dtype if type(dtype) is np.dtype else np.dtype(dtype)
    if dt != np.uint8 and dt != np.uint16:
        return None
    c = _call()
    if not _fill(c, level, s, tx, ty, wins, bank, oy, ox, negative, noise, n, h, w, rows):
        return None
    key = (n, h, w, dt)
    held = c.stacks.get(key)
    if held is None:
        buf = np.empty((n, h, w), dt)
        held = c.stacks[key] = (buf, buf.ctypes.data)
    a = c.args
    a.out16, a.out = dt == np.uint16, held[1]
    if _fn()(c.ref) != 0:
        return None
    return held[0].copy()
