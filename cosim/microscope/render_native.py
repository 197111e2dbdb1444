"""The camera's stacked windows at a pure translation, rendered in one C call where it gives the Python path's bits.

:meth:`microservo.cosim.microscope.camera.Camera.render_windows` of a flat scene without an exposure is,
for a translation of the stage (the camera's 1/32-sample grid), one ``cv2.remap`` of the level at every
window's pixels, one gather of the noise bank and the noise pass of :meth:`Camera._add_noise
<microservo.cosim.microscope.camera.Camera._add_noise>`: five OpenCV calls and a dozen numpy ones whose
overheads are most of a frame's render. ``kernels/render_windows.c`` does the same arithmetic per
pixel in one call (its header says which operation is which).

It is built like the stage FMU (:mod:`microservo.fmus.native`: once per source hash, cached with its
SHA-256 beside it). Before it is used for a window size, stride and noise setting it is run beside
the camera's own path on seeded levels, offsets on the whole 1/32-sample grid, grey levels beyond
both ends of the bit depth and both noise signs; only if every pixel is the same bits is it used for
that setting, so a machine whose OpenCV interpolates in another order (another SIMD width, no FMA), or
one without a compiler, keeps the Python path and the same frames, only slower. :func:`status` says which.
"""
from __future__ import annotations

import ctypes
import threading
from pathlib import Path

import cv2
import numpy as np

from microservo.fmus import native

SOURCE = Path(__file__).resolve().parent / "kernels" / "render_windows.c"

#: Use the kernel where it is usable (False: the Python path everywhere; benchmarks set it to time both).
enabled = True

_P = ctypes.c_void_p
KERNEL = native.Kernel(SOURCE, "render_windows_packed", "the window render kernel", ctypes.c_int, [_P] * 7)

#: The widest window the kernel renders (its MAX_W): wider ones take the Python path unchecked.
MAX_WIDTH_PX = 4096

#: Noise modes of the kernel: none, read noise only, shot and read noise.
NOISE_NONE, NOISE_READ, NOISE_SHOT = 0, 1, 2


class _Arguments:
    """The kernel's packed arguments, their addresses taken once (one per thread: :func:`run` fills them)."""

    def __init__(self):
        self.ip = np.zeros(13, np.int64)
        self.dp = np.zeros(2)
        self.fp = np.zeros(3, np.float32)
        self.addr = (self.ip.ctypes.data, self.dp.ctypes.data, self.fp.ctypes.data)
        self.wins = np.empty((0, 4), np.int64)  # a copy of the windows (theirs are read-only: a slower address)
        self.wins_addr = self.wins.ctypes.data
        # the last level and noise bank and their addresses (held, so the addresses stay theirs): a servo's
        # frames render from the same ones
        self.level = self.bank = None
        self.level_addr = self.bank_addr = 0


_local = threading.local()


def run(level: np.ndarray, s: int, tx: float, ty: float, wins: np.ndarray, bank: np.ndarray, oy: int, ox: int,
        negative: bool, noise: tuple, out: np.ndarray) -> bool:
    """The kernel into ``out`` (N, h, w) of uint8 or uint16: ``wins`` (N, 4) int64 windows of the C-contiguous
    float32 ``level`` at stride ``s`` and offset ``(tx, ty)`` (level samples), noise from the C-contiguous
    ``bank`` at ``(oy, ox)``; ``noise = (mode, inv_gain, read_var, read_sigma, maxval)``. False when a sample
    needs the level's border (nothing useful written: the caller takes the Python path)."""
    args = getattr(_local, "args", None)
    if args is None:
        args = _local.args = _Arguments()
    n, h, w = out.shape
    mode, inv_gain, read_var, read_sigma, maxval = noise
    lh, lw = level.shape
    if len(args.wins) != n:
        args.wins = np.empty((n, 4), np.int64)
        args.wins_addr = args.wins.ctypes.data
    args.wins[:] = wins
    args.ip[:] = (lw, lh, s, n, w, h, bank.shape[1], oy, ox, bool(negative), mode, out.dtype == np.uint16, maxval)
    args.dp[:] = (tx, ty)
    args.fp[:] = (inv_gain, read_var, read_sigma)
    if level is not args.level:
        args.level, args.level_addr = level, level.ctypes.data
    if bank is not args.bank:
        args.bank, args.bank_addr = bank, bank.ctypes.data
    a = args.addr
    return KERNEL.fn(a[0], a[1], a[2], args.level_addr, args.wins_addr, args.bank_addr, native.pointer(out)) == 0


#: Rows of the windows a whole frame's setting is checked on: every row is computed by the same code
#: whatever the window's height (the height is only the row loop's count), so a frame's width is checked
#: on windows this high (some 10 ms, not the ~0.5 s of frame-sized ones).
FRAME_CHECK_ROWS = 16


def usable(key: tuple, reference, noise: tuple, dtype, path: str = "windows") -> bool:
    """Whether the kernel is built and gives ``reference``'s bits for ``key = (s, w, h)`` and this ``noise``
    (:func:`run`) and output ``dtype``; checked once per setting on seeded inputs. ``reference(level, s, tx,
    ty, wins, bank, oy, ox, negative)`` is the camera's Python path (the stacked uint frame of the windows);
    ``path`` names which: ``"windows"`` (its stacked windows) or ``"frame"`` (its whole frames, checked on
    windows :data:`FRAME_CHECK_ROWS` high), each against its own."""
    dtype = np.dtype(dtype)
    s, w, h = key
    if w > MAX_WIDTH_PX:
        return False
    if path == "frame":
        check = lambda: _agrees((s, w, min(h, FRAME_CHECK_ROWS)), reference, noise, dtype, trials=4, small=True)
    else:
        check = lambda: _agrees(key, reference, noise, dtype)
    return enabled and KERNEL.usable((key, noise, dtype.str, path), check)


def checked(key: tuple, noise: tuple, dtype, path: str = "windows") -> bool:
    """Whether :func:`usable`'s check of this setting has run in this process (whatever its verdict)."""
    return (key, noise, np.dtype(dtype).str, path) in KERNEL.verdicts


def _agrees(key, reference, noise, dtype, trials: int = 8, small: bool = False) -> bool:
    """The kernel against ``reference`` on ``trials`` seeded inputs: both grey ranges (inside the bit depth and
    beyond both ends), both noise signs, three blurs, 1 to 6 windows, every 1/32 offset over the trials.
    ``small``: a frame only 16 px larger than the windows and noise offsets up to 16 (a whole frame's width
    checked in some 10 ms instead of some 80)."""
    s, w, h = key
    maxval = noise[4]
    rng = np.random.default_rng([0x5E4D, s, w, h])
    if small:
        fw, fh, margin = w + 16, h + 16, 16
    else:  # a frame the windows lie in
        fw, fh, margin = max(160, min(3 * w, w + 128)), max(160, min(3 * h, h + 128)), 256
    lw, lh = s * fw + 24, s * fh + 24
    for trial in range(trials):
        lo, hi = (-0.1 * maxval, 1.1 * maxval) if trial % 2 else (0.04 * maxval, 0.85 * maxval)
        level = cv2.GaussianBlur(rng.uniform(lo, hi, (lh, lw)).astype(np.float32), (0, 0), 1.0 + 0.5 * (trial % 3))
        bank = rng.standard_normal((fh + margin, fw + margin), dtype=np.float32) * np.float32(1 + 20 * (trial % 2))
        n = 1 + trial % 6
        wins = np.column_stack([rng.integers(0, fw - w + 1, n), rng.integers(0, fh - h + 1, n),
                                np.full(n, w), np.full(n, h)]).astype(np.int64)
        tx, ty = (float(v) for v in rng.integers(0, 32 * 20, 2) / 32.0)  # every 1/32 fraction, over trials
        oy, ox = (int(v) for v in rng.integers(0, margin + 1, 2))
        negative = bool(trial % 4 >= 2)
        want = reference(level, s, tx, ty, wins, bank, oy, ox, negative)
        got = np.empty((n, h, w), dtype)
        if not run(level, s, tx, ty, wins, bank, oy, ox, negative, noise, got):
            return False
        if want.dtype != dtype or not np.array_equal(got, want):
            return False
    return True


def status() -> str:
    """One line: whether the kernel is in use, and for which settings (or why not)."""
    return KERNEL.status("(stride, w, h)", "the Python path", key=lambda setting: setting[0])
