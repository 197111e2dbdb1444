"""One frame of the tracker's lean path in one C call, used only where it gives the multi-call path's bits.

:meth:`~microservo.cosim.vision.tracker.SSDTracker.track` in the servo's usual setting (single level, SSD,
translation, LK from the prediction first) is :func:`reference`: the windows smoothed by
``cv2.GaussianBlur``, the prediction-first LK of every feature in one call of the LK kernel
(:mod:`~microservo.cosim.vision.lk_native`), the acceptance rule in Python, the coarse search of the rest
(:mod:`~microservo.cosim.vision.ssd_native`) and their LK. Each step is a few microseconds of C behind
tens of microseconds of Python and ctypes. ``kernels/track_lean.c`` includes the LK and search kernels'
sources and runs the same steps in one call, reading the windows straight out of the frame (or the
camera's stack of windows) and smoothing them with the float32 arithmetic of OpenCV's separable filter.

It is built like the other kernels (:mod:`microservo.fmus.native`: once per hash of its sources, cached
with its SHA-256 beside it). Two checks on seeded inputs come first, each kept per setting:

* the smoothing, per window size, count, sigma and dtype: its bits against ``cv2.GaussianBlur``'s
  (:func:`smoothing_usable`); where they differ the windows are smoothed by OpenCV and handed over;
* the rest, per template size: every output against :func:`reference`'s, bit for bit, on patches where
  LK is accepted, where the search takes over, and where features leave the patch (:func:`usable`).

A machine where either differs, or without a compiler, keeps the multi-call path and the same results,
only slower. :func:`status` says which.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import cv2
import numpy as np

from microservo.cosim.vision import lk, lk_native, ssd, ssd_native
from microservo.fmus import native

SOURCE = Path(__file__).resolve().parent / "kernels" / "track_lean.c"

#: Use the kernel where it is usable (False: the multi-call path everywhere; benchmarks set it to time both).
enabled = True

_P = ctypes.c_void_p
TRACK = native.Kernel(SOURCE, "track_lean_packed", "the tracker's lean-path kernel", ctypes.c_int, [_P])
WINDOWS = native.Kernel(SOURCE, "lean_windows", "the tracker's lean-path kernel", ctypes.c_int,
                        [ctypes.c_int, ctypes.c_int, ctypes.c_int, _P, ctypes.c_int, _P, ctypes.c_int64, _P, _P])

#: The source dtypes the kernel reads, by its code for them.
KINDS = {np.dtype(np.uint8): 0, np.dtype(np.uint16): 1, np.dtype(np.float32): 2, np.dtype(np.float64): 3}
#: The smoothing kernel's radius the C smoothing implements (cv2.GaussianBlur's 5-tap filter).
SMOOTH_RADIUS_PX = 2


def smoothing_taps(sigma_px: float, radius_px: int) -> np.ndarray | None:
    """The centre and one side of ``cv2.GaussianBlur``'s float32 kernel of ``sigma_px`` (k0, k1, k2), or None
    for a radius the C smoothing does not implement."""
    if radius_px != SMOOTH_RADIUS_PX:
        return None
    k = cv2.getGaussianKernel(2 * radius_px + 1, sigma_px, cv2.CV_32F).ravel()
    return np.ascontiguousarray(k[radius_px:], dtype=np.float32)


def smooth_reference(stack: np.ndarray, sigma_px: float, radius_px: int) -> np.ndarray:
    """The windows ``stack`` (N, h, w) as float32, stacked vertically and smoothed as one image by
    ``cv2.GaussianBlur`` (border reflect-101): :meth:`SSDTracker._smooth` of the stacked windows."""
    n, h, w = stack.shape
    img = stack.reshape(n * h, w).astype(np.float32)
    k = 2 * radius_px + 1
    return cv2.GaussianBlur(img, (k, k), sigma_px, borderType=cv2.BORDER_REFLECT_101).reshape(n, h, w)


def windows(src: np.ndarray, offsets: np.ndarray, h: int, w: int, taps: np.ndarray | None) -> np.ndarray | None:
    """The kernel's windows ``(N, h, w)`` float32 of ``src`` (2-D, rows contiguous) at element ``offsets``,
    smoothed with ``taps`` (None: converted only), or None when the kernel declines."""
    fn = WINDOWS.load()
    if fn is None:
        return None
    out = np.empty((len(offsets), h, w), np.float32)
    stride = src.strides[0] // src.itemsize
    got = fn(len(offsets), h, w, native.pointer(src), KINDS[src.dtype], native.pointer(offsets), stride,
             None if taps is None else native.pointer(taps), native.pointer(out))
    return out if got == 0 else None


def smoothing_usable(n: int, h: int, w: int, sigma_px: float, radius_px: int, dtype) -> bool:
    """Whether the C smoothing gives :func:`smooth_reference`'s bits for ``n`` windows of ``h x w`` px of
    ``dtype`` at ``sigma_px`` (checked once per setting on seeded windows)."""
    dtype = np.dtype(dtype)
    if not enabled or dtype not in KINDS or radius_px != SMOOTH_RADIUS_PX:
        return False
    return WINDOWS.usable(("smooth", n, h, w, float(sigma_px), dtype.str),
                          lambda: _smooth_agrees(n, h, w, float(sigma_px), radius_px, dtype))


def _smooth_agrees(n, h, w, sigma_px, radius_px, dtype) -> bool:
    rng = np.random.default_rng([0x5E0, n, h, w])
    taps = smoothing_taps(sigma_px, radius_px)
    for trial in range(3):
        top = {np.dtype(np.uint8): 255, np.dtype(np.uint16): 4095}.get(dtype, 255)
        vals = rng.uniform(0, top, (n, h, w))
        if trial == 1:  # smooth texture, and a flat window
            vals = cv2.GaussianBlur(vals, (0, 0), 2.0)
            vals[0] = top / 3
        if trial == 2 and dtype.kind == "f":  # float frames scaled to [0, 1]
            vals /= top
        if dtype.kind in "ui":
            vals = np.round(vals)
        stack = np.ascontiguousarray(vals.astype(dtype))
        offsets = np.arange(n, dtype=np.int64) * (h * w)
        got = windows(stack.reshape(n * h, w), offsets, h, w, taps)
        if got is None or not np.array_equal(got, smooth_reference(stack, sigma_px, radius_px), equal_nan=True):
            return False
    return True


def not_accepted(inside, converged, residuals, centres, starts, accept_residual: float, radius_px: float) -> list:
    """The features whose prediction-first LK is not accepted (they take the coarse search): the tracker's rule
    on floats, as the kernel applies it. Accepted: inside, converged, residual <= ``accept_residual`` (a NaN
    fails) and moved at most ``radius_px`` from its start on either axis (Python's ``max`` of the two)."""
    return [j for j, (ok_j, cv_j, r_j, (cx, cy), (sx, sy)) in enumerate(zip(
        inside.tolist(), converged.tolist(), residuals.tolist(), centres.tolist(), starts.tolist()))
        if not (ok_j and cv_j and r_j <= accept_residual and max(abs(cx - sx), abs(cy - sy)) <= radius_px)]


def reference(patches, templates, gains, search_templates, starts, first_iterations, iterations, tolerance_px,
              border_px, first_step_px, first_residual, accept_residual, radius_px, search_border):
    """The lean path in several calls, on smoothed ``patches`` (N, h, w) float32: ``(centres, residuals,
    inside, searched)`` (kernel's header), or None where the LK kernel declines (a sample outside the block
    it reads: the caller takes the general path)."""
    n = len(patches)
    got = lk_native.run(patches, templates, gains, starts, first_iterations, tolerance_px, border_px,
                        first_step_px, first_residual)
    if got is None:
        return None
    c, r, inside, conv = got
    redo = not_accepted(inside, conv, r, c, starts, accept_residual, radius_px)
    if redo:
        redo = np.array(redo, dtype=np.intp)
        sub_p = patches[redo] if len(redo) < n else patches
        s_redo = ssd.coarse_minima(sub_p, search_templates, redo, search_border)
        tm, gn = (templates, gains) if len(redo) == n else (templates[redo], gains[redo])
        c[redo], r[redo], inside[redo], _ = lk.refine_translation(sub_p, tm, gn, s_redo, iterations, tolerance_px,
                                                                  border_px)
    return c, r, inside, len(redo)


def usable(t: int) -> bool:
    """Whether the kernel is built and gives :func:`reference`'s outputs for ``t x t`` templates (checked once
    per size on seeded patches), the LK and search kernels it includes being in use for that size (and the
    search not switched to ``cv2.matchTemplate``'s, :data:`ssd.matchtemplate_search`)."""
    return (enabled and not ssd.matchtemplate_search and lk_native.usable(t, lk.refine_translation)
            and ssd_native.usable(t, ssd.ssd_minimum_reference) and TRACK.usable(t, lambda: _agrees(t)))


class Plan:
    """The kernel's arguments for one set of features: their templates, gains, search templates and
    feature offsets (N, 2), the windows' size ``h x w`` and ``margin`` (SSDTracker._raw_windows), the
    parameters after the starts of :func:`reference`, ``lost_residual`` and the smoothing ``taps`` (None:
    none). Its buffers are allocated and their addresses taken once: a frame's call then fills the
    predicted centres and passes cached addresses (a ctypes pointer per argument and call would cost about
    as much as the kernel's LK)."""

    def __init__(self, templates, gains, search_templates, offsets, h, w, margin, params, lost_residual, taps):
        n, t = len(templates), search_templates.shape[1]
        (first_iterations, iterations, tolerance_px, border_px, first_step_px, first_residual, accept_residual,
         radius_px, search_border) = params
        self.templates = np.ascontiguousarray(templates, dtype=np.float64)
        self.gains = np.ascontiguousarray(gains, dtype=np.float64)
        self.search_templates = np.ascontiguousarray(search_templates, dtype=np.float32)
        self.offsets = np.ascontiguousarray(offsets, dtype=np.float64)
        self.taps = taps
        self.ip = np.array([n, h, w, t, 0, 0, 0, first_iterations, iterations, border_px, search_border, 0, 0, 0, 0,
                            margin], np.int64)
        self.dp = np.array([tolerance_px, first_step_px, first_residual, accept_residual, radius_px, lost_residual],
                           np.float64)
        self.centres = np.empty((n, 2))
        self.out = np.empty((n, 6))
        self.flags = np.empty((4, n), np.uint8)
        self.wins = np.empty((n, 4), np.int64)
        self.patches = np.empty((n, h, w), np.float32)  # the smoothed windows (mode 2: filled by the caller)
        self.smooth_ok: dict = {}  # dtype -> whether the kernel's smoothing is in use for it (kept by the caller)
        self._layout = (0, 0, 0, 0, 0)  # ip[4:7] and ip[13:15] as last set
        self._take_addresses()

    def _take_addresses(self) -> None:
        """The kernel's 13 arguments as one array of addresses (slot 2, the source, set per call)."""
        self._args = np.array([a.ctypes.data for a in (self.ip, self.dp)] + [0] + [a.ctypes.data for a in (
            self.centres, self.offsets)] + [0 if self.taps is None else self.taps.ctypes.data] + [a.ctypes.data for a in (
            self.patches, self.templates, self.gains, self.search_templates, self.out, self.flags, self.wins)],
            np.uint64)
        self._args_addr = self._args.ctypes.data

    def __getstate__(self) -> dict:  # a copy or an unpickled plan takes its own arrays' addresses
        state = self.__dict__.copy()
        del state["_args"], state["_args_addr"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._take_addresses()

    def run(self, centres, src, mode: int):
        """The kernel from the predicted template ``centres`` (N, 2): ``(out, lost, n_lost, searched)``, ``out``
        (N, 6) the features' positions, residuals, angles, scales and gains and ``lost`` (N,) bool, both fresh
        and read-only; or None where it declines.

        ``mode`` 0: the windows read from the frame ``src`` (2-D, rows contiguous, a dtype of :data:`KINDS`),
        None when one reaches outside it; 1: ``src`` is the stack of the windows (N h rows of w); 2: from
        :attr:`patches` as the caller filled them (smoothed), ``src`` not read."""
        ip = self.ip
        if mode == 2:
            layout, src_addr = (0, 0, 2, 0, 0), 0
        else:
            layout = (KINDS[src.dtype], src.strides[0] // src.itemsize, mode, *src.shape)
            src_addr = src.__array_interface__["data"][0]
        if layout != self._layout:  # another source dtype, stride, mode or frame size than the last call's
            ip[4:7], ip[13:15] = layout[:3], layout[3:]
            self._layout = layout
        self.centres[:] = centres
        self._args[2] = src_addr
        if TRACK.fn(self._args_addr) != 0:
            return None
        out = self.out.copy()
        out.flags.writeable = False
        lost = self.flags[0].astype(bool)
        lost.flags.writeable = False
        return out, lost, int(ip[12]), int(ip[11])


def _agrees(t: int) -> bool:
    """The kernel (mode 2: smoothed patches given) against :func:`reference` and the tracker's arithmetic
    on its outputs (SSDTracker._track_stack_lean), on seeded patches: LK accepted, the search taking over,
    features leaving the patch, features lost."""
    rng = np.random.default_rng([0x7EA, t])
    rk, radius, margin = 2, 8, 2
    m = radius + margin + rk
    side = t + 2 * m
    half = (t - 1) / 2.0
    for trial in range(8):
        n = 1 + trial % 5
        img = rng.normal(128.0, 40.0, (n * side, side)).astype(np.float32)
        img = cv2.GaussianBlur(img, (5, 5), 0.8 + 0.1 * (trial % 4)).reshape(n, side, side)
        c0 = (side - t) // 2
        tmpls, gains = lk_native.seeded_templates(img, t, c0)
        search = np.ascontiguousarray(tmpls.astype(np.float32).reshape(n, t, t))
        offsets = rng.uniform(-3.0, 3.0, (n, 2))
        # predicted centres near the templates' (LK accepted), a few px off (searched), far (leaving); each
        # window's patch at a seeded place of a frame (its origin: the rounding of its prediction)
        spread = (0.3, 3.0, 6.0, 9.5)[trial % 4]
        centres = rng.integers(0, 500, (n, 2)) + half + rng.uniform(-spread, spread, (n, 2))
        wins = np.empty((n, 4), np.intp)
        wins[:, :2] = np.round(centres - half) - m
        wins[:, 2:] = side
        origin = wins[:, :2].astype(float)
        starts = centres - origin
        lost_residual = (400.0, 60.0)[trial % 2]
        params = (3, (10, 4)[trial % 2], 5e-3, rk, 1.0, lost_residual, (100.0, 30.0)[trial % 2], radius, rk + margin)
        want = reference(img, tmpls, gains, search, starts, *params)
        plan = Plan(tmpls, gains, search, offsets, side, side, m, params, lost_residual, None)
        plan.patches[:] = img
        got = plan.run(centres, None, 2)
        if (want is None) != (got is None):
            return False
        if want is None:
            continue
        c, r, inside, searched = want
        lost = ~inside | ~(r <= lost_residual)
        out, g_lost, n_lost, g_searched = got
        if (g_searched != searched or n_lost != int(lost.sum()) or not np.array_equal(g_lost, lost)
                or not np.array_equal(out[:, :2], origin + c + offsets)
                or not np.array_equal(out[:, 2], r, equal_nan=True) or not (out[:, 3] == 0).all()
                or not (out[:, 4:] == 1).all() or not np.array_equal(plan.wins, wins)):
            return False
    return True


def status() -> str:
    """One line: whether the kernel is in use, and for which template sizes (or why not)."""
    line = TRACK.status("template sizes (px)", "the multi-call path")
    smooth = sorted({(s[2], s[3]) for s, v in WINDOWS.verdicts.items() if v})
    return line + (f"; C smoothing for windows (h, w) {smooth}" if smooth else "")
