"""One frame of the tracker's usual setting in one C call (``src/track_step.c``): its typed, checked wrapper.

For a single-level SSD tracker of translations that tries Lucas-Kanade from the prediction first
(:class:`microservo.cosim.vision.tracker.SSDTracker`'s defaults), the kernel does the whole frame step:
each window read from the frame (or from the camera's stack of windows) and smoothed by
``cv2.GaussianBlur``'s 5-tap filter in OpenCV's float32 arithmetic, the prediction-first LK
(``src/lk_translation.c``), the acceptance rule, the coarse search (``src/ssd_search.c``) and a fresh LK for
the rest, and each feature's position, residual and lost flag. The tests hold it equal to the tracker's
portable path.

:class:`TrackStep` holds what exists only for the kernel: its buffers for one set of features and the
:class:`TrackArgs` structure (named fields, mirrored by ``struct track_args`` in C) that points at them.
"""
from __future__ import annotations

import ctypes

import cv2
import numpy as np

from microservo.native import backend

__all__ = ["KINDS", "SMOOTH_RADIUS_PX", "TrackArgs", "TrackStep", "available", "smoothing_taps"]

#: The source dtypes the kernel reads, by its code for them.
KINDS = {np.dtype(np.uint8): 0, np.dtype(np.uint16): 1, np.dtype(np.float32): 2, np.dtype(np.float64): 3}
#: The smoothing kernel's radius the C smoothing implements (cv2.GaussianBlur's 5-tap filter); 0: none.
SMOOTH_RADIUS_PX = 2
#: Where the windows come from: the frame, or the camera's stack of them.
FROM_FRAME, FROM_STACK = 0, 1

_I64, _D, _P = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p


class TrackArgs(ctypes.Structure):
    """``struct track_args`` of ``src/track_step.c``: sizes, settings, buffers and the two counts it returns."""

    _fields_ = [(name, _I64) for name in ("n", "h", "w", "t", "kind", "stride", "mode", "first_iterations",
                                          "iterations", "border_px", "search_border", "rows", "cols", "margin")] + \
               [(name, _D) for name in ("tolerance_px", "first_step_px", "first_residual", "accept_residual",
                                        "radius_px", "lost_residual")] + \
               [(name, _P) for name in ("src", "centres", "offsets", "taps", "patches", "templates", "gains",
                                        "search_templates", "out", "flags", "wins")] + \
               [("searched", _I64), ("lost", _I64)]


_FN = []


def _fn():
    if not _FN:
        _FN.append(backend.function("track_step", "track_step", ctypes.c_int, [ctypes.POINTER(TrackArgs)]))
    return _FN[0]


def available() -> bool:
    """Whether the compiled frame step is this process's backend (:mod:`microservo.native.backend`)."""
    return _fn() is not None


def smoothing_taps(sigma_px: float) -> np.ndarray:
    """The centre and one side (k0, k1, k2) of ``cv2.GaussianBlur``'s float32 5-tap kernel of ``sigma_px``."""
    k = cv2.getGaussianKernel(2 * SMOOTH_RADIUS_PX + 1, sigma_px, cv2.CV_32F).ravel()
    return np.ascontiguousarray(k[SMOOTH_RADIUS_PX:], dtype=np.float32)


class TrackStep:
    """The kernel's buffers for one set of features and settings.

    Parameters
    ----------
    templates : (N, t t) float64; gains : (N, 2, t t) float64; search_templates : (N, t, t) float32
        The tracker's templates, translation gains and coarse-search templates.
    offsets : (N, 2) float64
        Each feature less its template centre (px).
    side : int
        The windows' side (px); ``margin`` their margin around the template footprint.
    settings : dict
        ``first_iterations``, ``iterations``, ``tolerance_px``, ``border_px``, ``first_step_px``,
        ``first_residual`` (the first step's residual limit), ``accept_residual``, ``radius_px``,
        ``search_border`` and ``lost_residual``.
    sigma_px : float
        The windows' smoothing (0: none; else its radius must be :data:`SMOOTH_RADIUS_PX`).
    """

    def __init__(self, templates, gains, search_templates, offsets, side: int, margin: int, settings: dict,
                 sigma_px: float):
        self.templates = np.ascontiguousarray(templates, dtype=np.float64)
        self.gains = np.ascontiguousarray(gains, dtype=np.float64)
        self.search_templates = np.ascontiguousarray(search_templates, dtype=np.float32)
        self.offsets = np.ascontiguousarray(offsets, dtype=np.float64)
        n, t = len(self.templates), self.search_templates.shape[1]
        if (self.gains.shape != (n, 2, t * t) or self.templates.shape != (n, t * t) or self.offsets.shape != (n, 2)
                or self.search_templates.shape != (n, t, t) or side < t + 2 or n < 1):
            raise ValueError(f"features of shapes templates {self.templates.shape}, gains {self.gains.shape}, "
                             f"search templates {self.search_templates.shape}, offsets {self.offsets.shape} and "
                             f"windows of {side} px do not fit together")
        self.taps = smoothing_taps(sigma_px) if sigma_px > 0 else None
        self.centres = np.empty((n, 2))
        self.out = np.empty((n, 6))
        self.flags = np.empty((4, n), np.uint8)
        self.wins = np.empty((n, 4), np.int64)
        self.patches = np.empty((n, side, side), np.float32)
        self._settings, self._margin = dict(settings), int(margin)
        self._stacks: dict = {}  # dtype -> (an (n, side, side) buffer run copies a stack into, its address)
        self._init_args(n, side, t, self._margin)

    def _init_args(self, n, side, t, margin):
        a = self.args = TrackArgs()
        a.n, a.h, a.w, a.t, a.margin = n, side, side, t, margin
        for name, value in self._settings.items():
            setattr(a, name, value)
        a.centres, a.offsets = self.centres.ctypes.data, self.offsets.ctypes.data
        a.taps = 0 if self.taps is None else self.taps.ctypes.data
        a.patches, a.templates, a.gains = self.patches.ctypes.data, self.templates.ctypes.data, self.gains.ctypes.data
        a.search_templates, a.out = self.search_templates.ctypes.data, self.out.ctypes.data
        a.flags, a.wins = self.flags.ctypes.data, self.wins.ctypes.data
        self._ref = ctypes.byref(a)

    def __getstate__(self) -> dict:  # a copy or an unpickled step points at its own buffers
        state = self.__dict__.copy()
        del state["args"], state["_ref"]
        state["_stacks"] = {}
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.__dict__.setdefault("_stacks", {})
        n, side, _ = self.patches.shape
        self._init_args(n, side, self.search_templates.shape[1], self._margin)

    def run(self, centres, src: np.ndarray, from_stack: bool):
        """The frame step from the predicted template ``centres`` (N, 2, finite): ``(out, lost, n_lost, searched)``
        with ``out`` (N, 6) each feature's position, residual, angle, scale and gain and ``lost`` (N,) bool, both
        fresh and read-only; None where a window reaches outside the frame or a sample outside the block LK
        reads (the caller's portable path then answers).

        ``src`` is the frame (2-D), or with ``from_stack`` the windows' stack (N, side, side); a dtype of
        :data:`KINDS`. A frame whose rows are not contiguous, and any stack that is not C-contiguous, is
        copied first."""
        a = self.args
        n, side, _ = self.patches.shape
        if src.dtype not in KINDS:
            return None
        if from_stack:
            if src.shape != (n, side, side):
                raise ValueError(f"stack has shape {src.shape}; ({n}, {side}, {side}) is required")
            held = self._stacks.get(src.dtype)
            if held is None:  # the stack is copied into a buffer of this dtype whose address is read once
                buf = np.empty((n, side, side), src.dtype)
                held = self._stacks[src.dtype] = (buf, buf.ctypes.data)
            np.copyto(held[0], src)
            a.mode, a.stride, a.rows, a.cols = FROM_STACK, side, n * side, side
            a.kind, a.src = KINDS[src.dtype], held[1]
        else:
            if src.ndim != 2:
                raise ValueError(f"frame has shape {src.shape}; a 2-D image is required")
            st = src.strides
            if st[1] != src.itemsize or st[0] <= 0 or st[0] % src.itemsize:
                src = np.ascontiguousarray(src)
                st = src.strides
            a.mode, a.stride, a.rows, a.cols = FROM_FRAME, st[0] // src.itemsize, src.shape[0], src.shape[1]
            a.kind = KINDS[src.dtype]
            a.src = src.ctypes.data
        self.centres[:] = centres
        if _fn()(self._ref) != 0:
            return None
        out = self.out.copy()
        out.flags.writeable = False
        lost = self.flags[0].astype(bool)
        lost.flags.writeable = False
        return out, lost, int(a.lost), int(a.searched)
