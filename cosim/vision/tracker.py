"""SSD feature tracker: templates followed frame to frame by a coarse SSD search and Lucas-Kanade.

The paper's vision system tracks up to five 16x16 templates at 30 Hz by the
Sum-of-Squared-Differences (SSD) optical-flow technique (section 3.3, ref. [10]).
:class:`SSDTracker` does the same on the camera model's frames, per feature:

1. **Coarse search** (:mod:`microservo.cosim.vision.ssd`): the integer shift
   minimising the SSD within ``search_radius_px`` of the prediction (its sums in
   double precision, every feature's search in one call: :func:`ssd.coarse_minima`), or with
   ``pyramid_levels > 1`` coarse to fine on a Gaussian pyramid of the window,
   reaching ``search_radius_px * 2**(pyramid_levels - 1)`` px.
2. **Sub-pixel refinement** (:mod:`microservo.cosim.vision.lk`):
   inverse-compositional Lucas-Kanade from that minimum, over a translation or,
   with ``rotation=True``, a rigid motion. The template's gain is computed once at
   selection; all features iterate together.

**Prediction first.** With a single-level search (``pyramid_levels = 1``) and
``lk_first`` on (the default), step 1 is skipped for a feature whose LK started at
the prediction itself converges: its last update is under ``tolerance_px`` within
3 iterations, its residual is at most ``lk_first_residual`` and it ended no
further than ``search_radius_px`` per axis from the prediction (a shift the coarse
search could have returned). The attempt is given up after its first iteration
when that update exceeds 1 px on either axis or the residual at the prediction
exceeds ``lost_residual``: the prediction is then not within LK's reliable reach.
Any other feature gets the coarse search and a fresh LK from its minimum, exactly
as without the rule (so a tracker used without a good prediction pays one LK
iteration more per feature). In the visual servo the prediction is the last
position plus the commanded motion, close enough for the rule to remove most
coarse searches; where both paths converge they agree to about ``tolerance_px``.
A wrong local minimum (an unrelated texture) has a residual of about twice the
texture's variance and is not accepted; on a texture that repeats within the
search radius the rule prefers the copy nearest the prediction where the coarse
search takes the best match. ``SSDTracker.coarse_searches`` counts the coarse
searches run.

**Matching under another lamp** (``match = "zncc"``). With the default ``"ssd"`` a
lamp that drifts or flickers between frames (a gain and an offset on the grey levels)
raises the residual and pulls the estimate. With ``"zncc"`` the coarse search
maximises the zero-mean normalised cross-correlation (``cv2.TM_CCOEFF_NORMED``), and
Lucas-Kanade fits a gain and a bias with the motion by the project-out method
(:mod:`microservo.cosim.vision.lk`, "Gain and bias"): the residual is then the error left
after the best gain and bias, in the template's grey levels, and a feature is lost
whose fitted gain ``1 + g`` lies outside :data:`LOST_GAIN_RANGE` (a flat occluder fits
with a gain near 0) or whose correlation with its template, ``sqrt(v_T / (v_T + r))`` for
the template's variance ``v_T`` and the residual ``r``, is under ``min_correlation`` (a
wrong alignment on other texture, which the absolute ``lost_residual`` lets pass on a
low-contrast template). The estimate's noise grows a little (two fewer degrees of freedom
of the 256 pixels) and a frame costs two dot products more per feature and iteration.

**Warps** (``warp``). ``"translation"`` (the default), ``"rigid"`` (rotation,
``rotation=True``) or ``"similarity"`` (rotation and scale): the refinement fits that
warp; the coarse search stays translational (a 16-px template turned by 10 degrees
still finds its integer minimum), and each feature's angle and scale are carried
from frame to frame. A similarity fit whose scale leaves :data:`LOST_SCALE_RANGE` is
lost (four parameters can shrink a template onto other texture).

**Pre-smoothing.** Both the template and each window are first smoothed by a
small Gaussian (``presmooth_px``, ``cv2.GaussianBlur`` on the window alone).
Bilinear interpolation is itself a shift-dependent low-pass filter, so on sharp
images it biases the sub-pixel estimate towards whole pixels; smoothing both
sides alike removes most of the high frequencies it mistreats. White noise of
variance ``sigma^2`` leaves ``sigma^2 / (4 pi presmooth_px^2)`` after it.

Units: positions in pixels as (column, row) with (0, 0) the centre of the
top-left pixel (the convention of :mod:`microservo.controllers.projection`);
residuals in grey levels squared per pixel (mean squared difference); texture in
grey levels squared per pixel squared.

**Bit depth.** Residuals and texture are in grey levels of the frames tracked. The
thresholds (``lost_residual``, ``min_texture``, ``lk_first_residual``) are given in
8-bit grey levels and scaled by ``s²``, ``s = (full_scale_grey + 1) / 256``
(``2^(b - 8)`` for b-bit frames, whose grey scale is the 8-bit one times s), so a
12-bit sequence is tracked by the same rules as the 8-bit one; at 8 bits s = 1.

Templates are cut on the pixel grid: a feature asked for at a sub-pixel point
``p`` gets the template whose centre ``c0`` is the grid-aligned point nearest to
``p``, and the tracker remembers ``p - c0`` (at most half a pixel per axis). The
template is then frame-0 pixels (smoothed as above), not an interpolated copy.

Everything ``track`` reads lies in the rectangles :meth:`SSDTracker.windows`
returns (whichever path a feature takes: each window is copied and smoothed as a
whole, the single-level windows stacked into one ``cv2.GaussianBlur`` call, whose
rows are filtered alike wherever they sit), which is what makes a region-of-interest
frame give the same result as the full frame.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import cv2
import numpy as np

from microservo.controllers.deadband import apply_deadband
from microservo.cosim.vision import lk, ssd
from microservo.errors import TrackerError
from microservo.native import track_step

__all__ = ["SSDTracker", "TrackResult", "TrackerError", "MATCHES", "WARPS", "LOST_GAIN_RANGE", "LOST_SCALE_RANGE"]

#: How templates are compared: plain SSD, or zero-mean normalised (gain and bias compensated).
MATCHES = ("ssd", "zncc")
#: Template warps the refinement fits.
WARPS = tuple(lk.WARP_PARAMS)
#: With ``match = "zncc"``: a fitted image/template gain ``1 + g`` outside this range marks the
#: feature lost (a lamp changes the gain by tens of percent; an occluder or a flat patch by far more).
LOST_GAIN_RANGE = (0.5, 2.0)
#: With ``warp = "similarity"``: a fitted scale outside this range marks the feature lost (the image
#: scale of a microscope does not change by a fifth between frames; a template shrunk onto other
#: texture does).
LOST_SCALE_RANGE = (0.8, 1.25)

# Extra pixels around the integer-shift footprint of a window, per side: one for
# the bilinear neighbours of sub-pixel samples, one of slack for LK's last half pixel.
_LK_MARGIN_PX = 2
# Iterations the prediction-first LK gets to converge: from a prediction within a few tenths of a
# pixel the first update lands within tolerance and the second confirms it; a start outside LK's
# basin is handed to the coarse search after these instead of after max_iterations.
_LK_FIRST_ITERATIONS = 3
# ... and a first update larger than this (px, either axis), or a residual at the prediction already
# above ``lost_residual``, says the prediction is not within LK's reliable reach: the coarse search
# takes over at once (one iteration spent, not three).
_LK_FIRST_STEP_PX = 1.0


@dataclass(frozen=True)
class TrackResult:
    """One frame's measurement (arrays are read-only).

    Attributes
    ----------
    positions : ndarray, shape (N, 2)
        Feature positions in pixels (column, row). For a lost feature whose
        window left the frame this is the prediction it was searched at.
    residuals : ndarray, shape (N,)
        Mean squared grey-level difference per template pixel between the
        template and the frame warped onto it, both pre-smoothed, at the last
        warp sampled (grey levels^2); NaN when the feature could not be measured.
    lost : ndarray of bool, shape (N,)
        Residual over ``lost_residual``, or the template/window left the frame.
    angles_rad : ndarray, shape (N,)
        In-plane rotation of each template since selection (rad, counter-clockwise
        in the image as displayed, i.e. from +column towards +row); zeros
        unless the tracker fits a rigid or similarity warp.
    scales : ndarray, shape (N,)
        Scale of each template since selection (1 unless ``warp = "similarity"``).
    gains : ndarray, shape (N,)
        Fitted image/template gain ``1 + g`` (``match = "zncc"``; ones for "ssd"; NaN where
        not measured).
    """

    positions: np.ndarray
    residuals: np.ndarray
    lost: np.ndarray
    angles_rad: np.ndarray
    scales: np.ndarray = None
    gains: np.ndarray = None

    def __post_init__(self):
        n = len(np.asarray(self.positions))
        for name in ("scales", "gains"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.ones(n))
        for name in ("positions", "residuals", "lost", "angles_rad", "scales", "gains"):
            arr = np.array(getattr(self, name))
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @classmethod
    def _frozen(cls, positions, residuals, lost, angles_rad, scales, gains) -> "TrackResult":
        """The result of read-only arrays no one can change (the compiled step's fresh ones): neither copied
        nor flagged again."""
        out = object.__new__(cls)
        out.__dict__.update(positions=positions, residuals=residuals, lost=lost, angles_rad=angles_rad,
                            scales=scales, gains=gains)
        return out

    @classmethod
    def _owned(cls, positions, residuals, lost, angles_rad, scales, gains) -> "TrackResult":
        """The result of arrays no one else holds (the tracker's fresh ones): made read-only, not copied."""
        out = object.__new__(cls)
        for name, arr in (("positions", positions), ("residuals", residuals), ("lost", lost),
                          ("angles_rad", angles_rad), ("scales", scales), ("gains", gains)):
            arr.flags.writeable = False
            object.__setattr__(out, name, arr)
        return out


def _check_int(name: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise TrackerError(f"{name}={value!r} is not allowed; an integer >= {lo} is required")
    return int(value)


def _check_float(name: str, value, lo: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TrackerError(f"{name}={value!r} is not a number; a finite value >= {lo} is required") from None
    if not np.isfinite(v) or v < lo:
        raise TrackerError(f"{name}={value!r} is not allowed; a finite value >= {lo} is required")
    return v


def _check_frame(frame) -> np.ndarray:
    f = np.asarray(frame)
    if f.ndim != 2 or f.dtype.kind not in "uif" or f.dtype == np.float16:
        raise TrackerError(f"frame has shape {f.shape} and dtype {f.dtype}; a 2-D grey image "
                           "(uint8, uint16 or float32/float64) is required")
    return np.ascontiguousarray(f)


def structure_tensor_min_eig(patch_grad_x, patch_grad_y) -> float:
    """Smaller eigenvalue of the mean structure tensor ``mean([[gx^2, gx gy], [gx gy, gy^2]])``.

    Units: (grey levels / px)^2. For a ``t x t`` template and noise of sigma grey levels
    the Cramer-Rao bound of the shift along the weakest direction is about
    ``sigma / sqrt(t^2 lambda_min)`` px.
    """
    a = float(np.mean(patch_grad_x * patch_grad_x))
    b = float(np.mean(patch_grad_x * patch_grad_y))
    c = float(np.mean(patch_grad_y * patch_grad_y))
    return 0.5 * (a + c) - np.sqrt(0.25 * (a - c) ** 2 + b * b)


class SSDTracker:
    """Track up to ``max_features`` templates frame to frame by SSD (see module docstring).

    Parameters
    ----------
    template_size : int
        Side of the square templates in pixels (the paper's 16).
    search_radius_px : int
        Integer shifts searched around the prediction, per axis (at the coarsest
        level when ``pyramid_levels > 1``).
    max_features : int
        Most features one tracker holds.
    lost_residual : float
        Mean squared grey-level difference per pixel (of the pre-smoothed
        template and frame) above which a feature is reported lost (grey
        levels^2). The default 400 is an RMS difference of 20 grey levels. A
        tracked feature's floor is the noise of both sides after pre-smoothing,
        ``2 sigma^2 / (4 pi presmooth_px^2)`` (1.0 at sigma = 2 grey levels and
        0.8 px), plus interpolation and rendering differences; two unrelated
        textures of RMS contrast ``c`` differ by about ``2 c^2`` (3200 at c = 40).
    min_texture : float
        Least smaller eigenvalue of the (pre-smoothed) template's mean structure
        tensor ((grey levels/px)^2); flatter templates are refused at selection.
        The default 10 bounds the noise-limited error of a 16x16 template at
        sigma = 2 grey levels to about 2 / sqrt(256 * 10) = 0.04 px along its
        weakest direction.
    pyramid_levels : int
        1 = single-level search; L > 1 searches coarse to fine over L levels,
        reaching ``search_radius_px * 2**(L-1)`` px. Templates then need
        ``template_size * 2**(L-1)`` px of frame-0 context around them.
    rotation : bool
        Also estimate each template's in-plane rotation (rigid warp) in the
        refinement; the coarse search stays translational. Same as ``warp="rigid"``.
    max_iterations : int
        Lucas-Kanade iterations at most.
    tolerance_px : float
        LK stops for a feature once its update moves it less than this (px).
    presmooth_px : float
        Standard deviation (px) of the Gaussian applied to templates and windows
        before matching (0 = none); see the module docstring.
    lk_first : bool
        Try LK from the prediction before the coarse search (single-level search
        only; see "Prediction first" in the module docstring).
    lk_first_residual : float
        Largest residual (grey levels^2) at which a converged prediction-first LK
        is accepted without the coarse search. The default 100 (RMS 10 grey levels)
        lies well above a tracked feature's floor and far below an unrelated
        texture's ``2 c^2`` (see ``lost_residual``); a feature above it only costs
        the coarse search.
    full_scale_grey : float
        Largest grey level of the frames (2^b - 1 for b bits; 255). ``lost_residual``,
        ``min_texture`` and ``lk_first_residual`` above are in 8-bit grey levels; the
        attributes of those names hold them scaled to the frames' grey levels by
        ``((full_scale_grey + 1) / 256)^2`` (module docstring, "Bit depth").
    match : str
        ``"ssd"`` (the default) or ``"zncc"``: gain- and bias-compensated matching
        (module docstring, "Matching under another lamp").
    warp : str, optional
        ``"translation"``, ``"rigid"`` or ``"similarity"`` (module docstring, "Warps");
        default: rigid with ``rotation``, else translation.
    min_correlation : float
        With ``match = "zncc"``: least correlation of a tracked feature with its template
        (default 0.8; module docstring).
    """

    def __init__(self, template_size: int = 16, search_radius_px: int = 8, max_features: int = 16,
                 lost_residual: float = 400.0, min_texture: float = 10.0, pyramid_levels: int = 1,
                 rotation: bool = False, max_iterations: int = 10, tolerance_px: float = 5e-3,
                 presmooth_px: float = 0.8, lk_first: bool = True, lk_first_residual: float = 100.0,
                 full_scale_grey: float = 255.0, match: str = "ssd", warp: str | None = None,
                 min_correlation: float = 0.8):
        self.template_size = _check_int("template_size", template_size, 4)
        self.search_radius_px = _check_int("search_radius_px", search_radius_px, 1)
        self.max_features = _check_int("max_features", max_features, 1)
        self.full_scale_grey = _check_float("full_scale_grey", full_scale_grey, 1.0)
        grey2 = ((self.full_scale_grey + 1.0) / 256.0) ** 2  # 8-bit grey levels^2 -> the frames'
        self.lost_residual = _check_float("lost_residual", lost_residual, 0.0) * grey2
        self.min_texture = _check_float("min_texture", min_texture, 0.0) * grey2
        self.pyramid_levels = _check_int("pyramid_levels", pyramid_levels, 1)
        if match not in MATCHES:
            raise TrackerError(f"match={match!r} is not allowed; one of {', '.join(map(repr, MATCHES))} is required")
        if warp is not None and warp not in WARPS:
            raise TrackerError(f"warp={warp!r} is not allowed; one of {', '.join(map(repr, WARPS))} is required")
        self.match = match
        self.min_correlation = _check_float("min_correlation", min_correlation, 0.0)
        if self.min_correlation >= 1.0:
            raise TrackerError(f"min_correlation={min_correlation!r} is not allowed; 0 <= min_correlation < 1 "
                               "is required")
        self.warp = warp or ("rigid" if rotation else "translation")
        self.rotation = self.warp != "translation"
        # the matrix-state refinement (lk.refine_warp) for similarity and for a compensated rigid warp
        self._matrix_warp = self.warp == "similarity" or (self.warp == "rigid" and match == "zncc")
        self.max_iterations = _check_int("max_iterations", max_iterations, 1)
        self.tolerance_px = _check_float("tolerance_px", tolerance_px, 0.0)
        self.presmooth_px = _check_float("presmooth_px", presmooth_px, 0.0)
        self.lk_first = bool(lk_first)
        self.lk_first_residual = _check_float("lk_first_residual", lk_first_residual, 0.0) * grey2
        self.coarse_searches = 0  # features that went through the coarse search in track() (all calls)
        if self.presmooth_px > 5.0:
            raise TrackerError(f"presmooth_px={presmooth_px!r} is not allowed; 0 <= presmooth_px <= 5 px is required")
        # Kernel radius (px): the Gaussian truncated at 2.5 sigma; the same filter on both sides.
        self._rk = int(np.ceil(2.5 * self.presmooth_px)) if self.presmooth_px > 0 else 0
        if self.template_size >> (self.pyramid_levels - 1) < 4:
            raise TrackerError(f"pyramid_levels={pyramid_levels} with template_size={template_size} "
                               "leaves coarse templates under 4 px of detail; use fewer levels")
        self._half = (self.template_size - 1) / 2.0
        self._clear()

    # ------------------------------------------------------------------ state
    def state(self) -> dict:
        """A copy of everything the tracker holds (its settings, and the features :meth:`select` made):
        :meth:`restore` makes a tracker of the same settings the same tracker again."""
        return copy.deepcopy(vars(self))

    def restore(self, state: dict) -> None:
        """Become the tracker whose :meth:`state` is ``state`` (copied: it can be restored again)."""
        vars(self).clear()
        vars(self).update(copy.deepcopy(state))

    def _clear(self):
        self._step = None  # (settings, track_step.TrackStep) for the selected features, made on first use
        self._window_memo = None  # (predicted, its bytes, _predicted of it, its centres) of the last window_array
        self._templates = np.zeros((0, self.template_size ** 2))
        # Gauss-Newton gain H^-1 SD^T per feature, (N, k, P): dp = gain @ error.
        self._gain = np.zeros((0, lk.WARP_PARAMS[self.warp], self.template_size ** 2))
        self._appearance = np.zeros((0, 2, self.template_size ** 2))  # lk.appearance_basis per feature (zncc)
        self._match_templates: list[np.ndarray] = []  # the templates as float32 (T, T), for the coarse search
        self._search_templates = np.zeros((0, self.template_size, self.template_size), np.float32)  # stacked
        self._coarse: list[list[tuple[np.ndarray, np.ndarray]]] = []
        self._offsets = np.zeros((0, 2))
        self._positions = np.zeros((0, 2))
        self._angles = np.zeros(0)
        self._scales = np.zeros(0)
        self._lost = np.zeros(0, bool)

    @property
    def n_features(self) -> int:
        """Number of features selected."""
        return len(self._offsets)

    @property
    def positions(self) -> np.ndarray:
        """Last measured (or, for lost features, last searched) positions, (N, 2) px."""
        return self._positions.copy()

    @property
    def templates(self) -> np.ndarray:
        """The templates as cut from the selection frame, (N, T, T) float."""
        t = self.template_size
        return self._templates.reshape(-1, t, t).copy()

    # -------------------------------------------------------------- selection
    def _context_px(self) -> int:
        """Pixels needed on each side of a template centre at selection."""
        s = 1 << (self.pyramid_levels - 1)
        need = self._half + 1.5 + self._rk  # template + 1 px for its gradient + the smoothing kernel
        if s > 1:
            need = max(need, (self.template_size * s) / 2.0 + 2 * s + 1)
        return int(np.ceil(need))

    def select(self, frame, points=None, n: int = 5, region=None) -> np.ndarray:
        """Cut the templates in ``frame`` and make them the tracker's features.

        Parameters
        ----------
        frame : ndarray (H, W)
            Grey image.
        points : array_like (N, 2), optional
            Feature positions (column, row) in pixels, sub-pixel allowed. If
            omitted, the ``n`` strongest Shi-Tomasi corners
            (``cv2.goodFeaturesToTrack``) are chosen, at least one template size
            apart and far enough from the border to be tracked.
        n : int
            Number of features to choose automatically.
        region : (x0, y0, x1, y1), optional
            With automatic choice: where a feature may start (pixels), e.g. to keep
            features that a commanded step would carry out of the frame from being
            chosen; corners are taken a search window's reach inside it, so that the
            window still fits the frame at the end of the motion (where the region
            leaves room for that).

        Returns
        -------
        ndarray (N, 2)
            The selected positions (the given points, or the corners chosen).

        Raises
        ------
        TrackerError
            A given point's template has less texture than ``min_texture``.
        TrackerError
            Too many points, a point too close to the border, a bad frame.
        """
        f = _check_frame(frame)
        hgt, wid = f.shape
        ctx = self._context_px()
        if points is None:
            n = _check_int("n", n, 1)
            if n > self.max_features:
                raise TrackerError(f"n={n} features asked for; at most max_features={self.max_features} are allowed")
            pts, cuts = self._auto_points(f, n, ctx, region)
        else:
            cuts = None
            pts = np.array(points, dtype=float)
            if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
                raise TrackerError(f"points has shape {pts.shape}; an (N, 2) array of (column, row) px is required")
            if len(pts) > self.max_features:
                raise TrackerError(f"{len(pts)} points given; at most max_features={self.max_features} are allowed")
        feats = []
        for i, p in enumerate(pts):
            if not np.all(np.isfinite(p)):
                raise TrackerError(f"feature {i} position {tuple(p)} is not finite")
            lo, hi_x, hi_y = ctx - 0.5, wid - 0.5 - ctx, hgt - 0.5 - ctx
            if hi_x < lo or hi_y < lo:
                raise TrackerError(f"template_size={self.template_size} px does not fit the {wid}x{hgt} frame: a "
                                   f"feature needs {ctx} px around it, so the frame must be at least "
                                   f"{2 * ctx + 1} px on each side; allowed: a smaller template")
            if not (lo <= p[0] <= hi_x and lo <= p[1] <= hi_y):
                raise TrackerError(
                    f"feature {i} at ({p[0]:.2f}, {p[1]:.2f}) px is too close to the border of the "
                    f"{wid}x{hgt} frame: its template needs {ctx} px around it, so columns "
                    f"{lo:.1f}..{hi_x:.1f} and rows {lo:.1f}..{hi_y:.1f} are allowed")
            feats.append(cuts[i] if cuts is not None else self._cut(f, i, p))  # the choice cut them already
        self._clear()
        for tmpl, gain, coarse, off, p in feats:
            self._templates = np.vstack((self._templates, tmpl[None]))
            self._gain = np.concatenate((self._gain, gain[None]))
            if self.match == "zncc":
                self._appearance = np.concatenate((self._appearance, lk.appearance_basis(tmpl)[None]))
            self._match_templates.append(tmpl.reshape(self.template_size, self.template_size))
            self._coarse.append(coarse)
            self._offsets = np.vstack((self._offsets, off))
            self._positions = np.vstack((self._positions, p))
        self._search_templates = np.array(self._match_templates, np.float32).reshape(
            -1, self.template_size, self.template_size)
        self._angles = np.zeros(len(feats))
        self._scales = np.ones(len(feats))
        self._lost = np.zeros(len(feats), bool)
        return self._positions.copy()

    def _auto_points(self, f: np.ndarray, n: int, ctx: int, region=None) -> tuple[np.ndarray, list]:
        """The ``n`` strongest corners with texture enough (N, 2) px, and their cuts (:meth:`_cut`)."""
        hgt, wid = f.shape
        # Room for the whole search window around the feature, plus a pixel of play.
        margin = max(ctx, self._window_half()) + 1
        mask = np.zeros(f.shape, np.uint8)
        mask[margin:hgt - margin, margin:wid - margin] = 255
        if region is not None:  # where a feature may start: the window needs its room where the motion ends too
            x0, y0, x1, y1 = (int(round(v)) for v in region)
            for w in (self._window_half() + 1, 0):  # without that room where the region leaves none
                keep = np.zeros_like(mask)
                keep[max(0, y0 + w):max(0, y1 - w), max(0, x0 + w):max(0, x1 - w)] = 255
                if (mask & keep).any():
                    break
            mask &= keep
            if not mask.any():
                raise TrackerError(f"region {tuple(region)} leaves no room for a feature in the {wid}x{hgt} frame "
                                   f"(templates need {margin} px from the border)")
        img = f if f.dtype == np.uint8 or f.dtype == np.float32 else f.astype(np.float32)
        # Ask for extra corners: some may fail the texture test.
        corners = cv2.goodFeaturesToTrack(img, maxCorners=4 * n, qualityLevel=0.01,
                                          minDistance=float(self.template_size), mask=mask,
                                          blockSize=5, useHarrisDetector=False)
        chosen, cuts = [], []
        for c in (corners.reshape(-1, 2) if corners is not None else []):
            try:
                cut = self._cut(f, len(chosen), c)
            except TrackerError:
                continue
            chosen.append(c)
            cuts.append(cut)
            if len(chosen) == n:
                break
        if not chosen:
            raise TrackerError(f"no corner in the {wid}x{hgt} frame has texture >= "
                                    f"min_texture={self.min_texture:g} (grey/px)^2 for a "
                                    f"{self.template_size}x{self.template_size} template")
        return np.array(chosen, dtype=float), cuts

    def _cut(self, f: np.ndarray, i: int, p):
        t, h = self.template_size, self._half
        c0 = np.round(np.asarray(p, float) - h) + h  # grid-aligned template centre
        x0, y0 = int(c0[0] - h), int(c0[1] - h)  # template top-left pixel
        rk = self._rk
        big = self._smooth(f[y0 - 1 - rk:y0 + t + 1 + rk, x0 - 1 - rk:x0 + t + 1 + rk])
        big = (big[rk:-rk, rk:-rk] if rk else big).astype(np.float64)
        gx, gy = lk.central_gradients(big)
        lam = structure_tensor_min_eig(gx, gy)
        if lam < self.min_texture:
            raise TrackerError(
                f"feature {i} at ({p[0]:.2f}, {p[1]:.2f}) px has too little texture to track: the "
                f"smaller structure-tensor eigenvalue of its {t}x{t} template is {lam:.3g} (grey/px)^2, "
                f"min_texture={self.min_texture:g} is required")
        tmpl = big[1:-1, 1:-1].ravel().astype(np.float32)
        gain = lk.prepare_gain(gx, gy, warp=self.warp,
                               appearance=lk.appearance_basis(tmpl) if self.match == "zncc" else None)
        coarse = [ssd.pyramid_template(f, c0, lev, t) for lev in range(1, self.pyramid_levels)]
        return (tmpl, gain, coarse,
                np.asarray(p, float) - c0, np.asarray(p, float))

    # ---------------------------------------------------------------- windows
    def _smooth(self, patch: np.ndarray) -> np.ndarray:
        """``patch`` as float32, smoothed by the pre-smoothing Gaussian (border: reflect-101)."""
        img = patch.astype(np.float32)
        if self._rk:
            k = 2 * self._rk + 1
            img = cv2.GaussianBlur(img, (k, k), self.presmooth_px, borderType=cv2.BORDER_REFLECT_101)
        return img

    def _predicted(self, predicted) -> np.ndarray:
        if self.n_features == 0:
            raise TrackerError("no features selected; call select(frame, points) first")
        if predicted is None:
            return self._positions.copy()
        p = np.array(predicted, dtype=float)
        if p.shape != (self.n_features, 2) or not all(map(math.isfinite, p.ravel().tolist())):
            raise TrackerError(f"predicted has shape {p.shape}; a finite ({self.n_features}, 2) array of px "
                               "is required")
        return p

    def _predicted_centres(self, pred: np.ndarray) -> np.ndarray:
        return pred - self._turned_offsets(self._offsets, self._angles, self._scales)  # R(0): the offset itself

    def _fine_margin(self, radius: int) -> int:
        """Pixels around the template footprint of a level-0 patch searched +-radius."""
        return radius + _LK_MARGIN_PX + self._rk

    def _raw_windows(self, centres: np.ndarray) -> np.ndarray:
        """Windows as an int array (N, 4) of (x0, y0, w, h), from the predicted template centres."""
        t, h = self.template_size, self._half
        s = 1 << (self.pyramid_levels - 1)
        if s == 1:
            m = self._fine_margin(self.search_radius_px)
            tl = np.rint(centres - h)  # predicted template top-left pixel (np.round's half to even), less the margin
            tl -= m
            out = np.full((len(centres), 4), t + 2 * m, dtype=np.intp)
            out[:, :2] = tl
            return out
        half = self._pyramid_half(s)
        out = np.empty((len(centres), 4), dtype=np.intp)
        out[:, :2] = np.floor(centres) - half
        out[:, 2:] = 2 * half + 1
        return out

    def _window_side(self) -> int:
        """The side of every window :meth:`_raw_windows` makes (px)."""
        s = 1 << (self.pyramid_levels - 1)
        if s == 1:
            return self.template_size + 2 * self._fine_margin(self.search_radius_px)
        return 2 * self._pyramid_half(s) + 1

    def _pyramid_half(self, s: int) -> int:
        # top-level footprint: template (t*s) + search (r*s) + pyrDown border (2 s) per side,
        # and at least the level-0 patch around an estimate at the end of the search
        fine = self._half + 1 + self._fine_margin(2)
        return int(np.ceil(max(self.template_size * s / 2.0 + 2 * s, fine) + self.search_radius_px * s))

    def _window_half(self) -> int:
        """Most pixels a window reaches from the feature's position, per side."""
        s = 1 << (self.pyramid_levels - 1)
        if s > 1:
            return self._pyramid_half(s) + 1
        return int(np.ceil(self._half + 1.0)) + self._fine_margin(self.search_radius_px)

    def windows(self, predicted=None) -> list[tuple[int, int, int, int]]:
        """Frame rectangles ``(x0, y0, w, h)`` (pixels, x0/y0 the first column/row) that
        :meth:`track` reads for this prediction, one per feature. A camera in ROI mode
        renders only these and ``track`` then gives the same result as on the full
        frame. They are not clipped: a rectangle reaching outside the frame means that
        feature will be reported lost (and nothing of it is read)."""
        return [tuple(w) for w in self.window_array(predicted).tolist()]

    def window_array(self, predicted=None) -> np.ndarray:
        """:meth:`windows` as an integer array ``(N, 4)`` (read-only), which a camera's
        :meth:`~microservo.cosim.microscope.camera.Camera.render_windows` renders stacked for
        :meth:`track_windows`."""
        pred = self._predicted(predicted)
        c = self._predicted_centres(pred)
        wins = self._raw_windows(c)
        wins.flags.writeable = False
        if isinstance(predicted, np.ndarray):  # track_windows of the same prediction takes these again
            self._window_memo = (predicted, predicted.tobytes(), pred, c)
        return wins

    def _prediction(self, predicted) -> tuple[np.ndarray, np.ndarray]:
        """``(_predicted(predicted), its template centres)``: those :meth:`window_array` made of the same array
        holding the same values, else made now."""
        memo = self._window_memo
        if (memo is not None and memo[0] is predicted and predicted.shape == memo[2].shape
                and predicted.tobytes() == memo[1]):
            return memo[2], memo[3]
        pred = self._predicted(predicted)
        return pred, self._predicted_centres(pred)

    # --------------------------------------------------------------- tracking
    def track(self, frame, predicted=None) -> TrackResult:
        """Measure every feature in ``frame``.

        Parameters
        ----------
        frame : ndarray (H, W)
            Grey image (only the :meth:`windows` rectangles are read).
        predicted : array_like (N, 2), optional
            Where each feature is expected (px); default its last position. In
            the visual servo this is the last position plus the commanded motion.

        Returns
        -------
        TrackResult
        """
        f = _check_frame(frame)
        pred = self._predicted(predicted)
        centres = self._predicted_centres(pred)
        step = self._compiled_step()
        if step is not None:  # the frame step in one C call (None where a window leaves the frame)
            got = step.run(centres, f, from_stack=False)
            if got is not None:
                return self._step_result(pred, *got)
        hgt, wid = f.shape
        wins = self._raw_windows(centres)
        ok = (wins[:, 0] >= 0) & (wins[:, 1] >= 0) & (wins[:, 0] + wins[:, 2] <= wid) & (wins[:, 1] + wins[:, 3] <= hgt)
        return self._measure(pred, centres, wins, ok, frame=f)

    def track_windows(self, stack, predicted=None) -> TrackResult:
        """:meth:`track` of a frame whose :meth:`window_array` windows hold ``stack``.

        ``stack`` is ``(N, h, w)``: window ``i``'s pixels, every window inside the frame (a
        camera's :meth:`~microservo.cosim.microscope.camera.Camera.render_windows` of this
        prediction's windows), in any memory layout. The result equals ``track(frame, predicted)`` on
        any frame with those pixels there; the windows are not copied out of a frame first.
        """
        pred, centres = self._prediction(predicted)
        st = np.asarray(stack)
        side = self._window_side()
        if (st.ndim != 3 or st.shape != (len(centres), side, side) or st.dtype.kind not in "uif"
                or st.dtype == np.float16):
            raise TrackerError(f"stack has shape {st.shape} and dtype {st.dtype}; the ({len(centres)}, {side}, "
                               f"{side}) grey pixels of the windows of this prediction are required")
        step = self._compiled_step()
        if step is not None:
            got = step.run(centres, st, from_stack=True)
            if got is not None:
                return self._step_result(pred, *got)
        wins = self._raw_windows(centres)
        if self.pyramid_levels != 1:  # the pyramid search reads sub-windows: track a frame holding them
            hgt = int(wins[:, 1].max() + wins[0, 3])
            f = np.zeros((hgt, int(wins[:, 0].max() + wins[0, 2])), st.dtype)
            for (x0, y0, w, h), px in zip(wins.tolist(), st):
                f[y0:y0 + h, x0:x0 + w] = px
            return self._measure(pred, centres, wins, np.ones(len(wins), bool), frame=f)
        return self._measure(pred, centres, wins, np.ones(len(wins), bool), stack=st)

    def reach_windows(self, predicted, which, reach_px: int) -> list[tuple[int, int, int, int]]:
        """The frame rectangles ``(x0, y0, w, h)`` that :meth:`reacquire` of the features ``which`` reads, with room
        for a :meth:`track` from wherever it finds them (a camera renders these; they may reach past the frame)."""
        pred = self._predicted(predicted)
        centres = self._predicted_centres(pred)
        m = reach_px + self._fine_margin(self.search_radius_px)
        side = self.template_size + 2 * m
        out = []
        for i in sorted({int(i) for i in np.asarray(which, dtype=np.int64).reshape(-1).tolist()}):
            x0, y0 = (int(np.rint(c - self._half)) - m for c in centres[i].tolist())
            out.append((x0, y0, side, side))
        return out

    def reacquire(self, frame, predicted, which, reach_px: int) -> np.ndarray:
        """New predictions for the features ``which`` (indices) that a :meth:`track` from ``predicted`` lost: for
        each, the best match (SSD minimum, or ZNCC maximum with ``match = "zncc"``) of its template over every
        integer shift within ``reach_px`` of its prediction, in ``frame`` (pre-smoothed as the windows are).

        Returns ``predicted`` (N, 2) with those rows replaced by the feature positions at the best matches; a row
        whose search region would leave no placement inside the frame stays as it was. A :meth:`track` of the
        same frame from the result refines them (and reports lost whatever is still not there). ``reach_px``:
        the search's reach per axis (px), at least ``search_radius_px``."""
        f = _check_frame(frame)
        pred = self._predicted(predicted)
        reach = _check_int("reach_px", reach_px, self.search_radius_px)
        idx = sorted({int(i) for i in np.asarray(which, dtype=np.int64).reshape(-1).tolist()})
        if any(i < 0 or i >= self.n_features for i in idx):
            raise TrackerError(f"which = {list(which)!r}: feature indices 0..{self.n_features - 1} are required")
        centres = self._predicted_centres(pred)
        offsets = self._turned_offsets(self._offsets, self._angles, self._scales)
        border = self._rk + _LK_MARGIN_PX
        t, h = self.template_size, self._half
        hgt, wid = f.shape
        out = pred.copy()
        for i in idx:
            x0, y0 = (int(np.rint(c - h)) - reach - border for c in centres[i].tolist())
            x1, y1 = x0 + t + 2 * (reach + border), y0 + t + 2 * (reach + border)
            x0, y0, x1, y1 = max(0, x0), max(0, y0), min(wid, x1), min(hgt, y1)
            if x1 - x0 < t + 2 * border or y1 - y0 < t + 2 * border:
                continue
            patch = self._smooth(f[y0:y1, x0:x1])
            if self.match == "zncc":
                cx, cy = ssd.coarse_minimum(patch, self._match_templates[i], border, "zncc")
            else:
                cx, cy = ssd.coarse_minima(patch[None], self._search_templates, [i], border)[0].tolist()
            out[i] = (x0 + cx + offsets[i, 0], y0 + cy + offsets[i, 1])
        return out

    def _compiled_step(self):
        """The compiled frame step (:class:`microservo.native.track_step.TrackStep`) for the selected features
        and the current settings, or None where it does not apply: the compiled backend not in use, or a
        setting other than single-level SSD of translations with the prediction first and the 5-tap (or no)
        pre-smoothing. Made on first use after :meth:`select`, and again when a setting changed."""
        key = (self.pyramid_levels, self.match, self.warp, self.lk_first, self._rk, self.max_iterations,
               self.tolerance_px, self.lost_residual, self.lk_first_residual, self.search_radius_px, self.presmooth_px)
        made = self._step
        if made is not None and made[0] == key and track_step.available():  # as made for these settings
            return made[1]
        if not (self.pyramid_levels == 1 and self.match == "ssd" and self.warp == "translation" and self.lk_first
                and self._rk in (0, track_step.SMOOTH_RADIUS_PX) and self.n_features and track_step.available()):
            return None
        settings = dict(first_iterations=min(_LK_FIRST_ITERATIONS, self.max_iterations),
                        iterations=self.max_iterations, tolerance_px=self.tolerance_px, border_px=self._rk,
                        first_step_px=_LK_FIRST_STEP_PX, first_residual=self.lost_residual,
                        accept_residual=self.lk_first_residual, radius_px=self.search_radius_px,
                        search_border=self._rk + _LK_MARGIN_PX, lost_residual=self.lost_residual)
        margin = self._fine_margin(self.search_radius_px)
        step = track_step.TrackStep(self._templates, self._gain, self._search_templates, self._offsets,
                                    self.template_size + 2 * margin, margin, settings,
                                    self.presmooth_px if self._rk else 0.0)
        self._step = (key, step)
        return step

    def _step_result(self, pred, out, lost, n_lost, searched):
        """The result of the compiled step: ``out`` (N, 6) read-only (position, residual, angle, scale, gain
        per feature), ``lost`` (N,) read-only; the state updated as :meth:`_measure` updates it."""
        self.coarse_searches += searched
        pos, r, ang, scl, gns = out[:, :2], out[:, 2], out[:, 3], out[:, 4], out[:, 5]
        if not n_lost:
            self._positions, self._angles, self._scales, self._lost = pos, ang, scl, lost
            return TrackResult._frozen(pos, r, lost, ang, scl, gns)
        n = len(lost)
        keep = ~lost
        self._positions = np.where(keep[:, None], pos, pred)
        self._angles = np.where(keep, np.zeros(n), self._angles)
        self._scales = np.where(keep, scl, self._scales)
        self._lost = lost
        out_pos = np.where(keep[:, None] | np.isfinite(r)[:, None], pos, pred)
        return TrackResult(out_pos, r, lost, np.zeros(n), scl, np.ones(n))

    def _turned_offsets(self, off, angles, scales):
        """Each feature's template-to-feature offset ``off`` (M, 2) turned by its angle and scaled (with
        rotation; else ``off`` itself)."""
        if not self.rotation:
            return off
        c, s = scales * np.cos(angles), scales * np.sin(angles)
        return np.column_stack((c * off[:, 0] - s * off[:, 1], s * off[:, 0] + c * off[:, 1]))

    def _measure(self, pred, centres, wins, ok, frame=None, stack=None) -> TrackResult:
        """Track the features whose windows are ``ok`` in ``frame`` (or, every window inside, in
        ``stack``), update the state and return the result."""
        n = self.n_features
        idx = np.flatnonzero(ok)
        gns = None
        if len(idx) == n:  # every window inside: the measurements are the arrays themselves
            if self.pyramid_levels == 1:
                origin, p_c, ang, res, inside, scl, gns = self._track_single(frame, wins, idx, centres, stack)
            else:
                origin, p_c, ang, res, inside, scl, gns, idx = self._track_pyramid(frame, wins, idx, centres, ok)
        if gns is not None and len(idx) == n:
            pos = origin + p_c + self._turned_offsets(self._offsets, ang, scl)
            ok = inside
        else:
            pos = pred.copy()
            res = np.full(n, np.nan)
            ang = self._angles.copy()
            scl = self._scales.copy()
            g_all = np.full(n, np.nan) if self.match == "zncc" else np.ones(n)
            if len(idx) and gns is None:
                if self.pyramid_levels == 1:
                    origin, p_c, p_a, r_i, inside, p_s, p_g = self._track_single(frame, wins, idx, centres, stack)
                else:
                    origin, p_c, p_a, r_i, inside, p_s, p_g, idx = self._track_pyramid(frame, wins, idx, centres, ok)
            elif len(idx):  # the pyramid search dropped some: the ones it kept, as measured above
                p_a, r_i, p_s, p_g = ang, res, scl, gns
                ang, res, scl = self._angles.copy(), np.full(n, np.nan), self._scales.copy()
            if len(idx):
                pos[idx] = origin + p_c + self._turned_offsets(self._offsets[idx], p_a, p_s)
                res[idx] = r_i
                ang[idx] = p_a
                scl[idx] = p_s
                g_all[idx] = p_g
                ok[idx] = inside
            gns = g_all
        lost = ~ok | ~(res <= self.lost_residual)
        if self.match == "zncc":
            lost |= ~((gns >= LOST_GAIN_RANGE[0]) & (gns <= LOST_GAIN_RANGE[1]))
            lost |= ~(res <= self._max_zncc_residual())
        if self.warp == "similarity":
            lost |= ~((scl >= LOST_SCALE_RANGE[0]) & (scl <= LOST_SCALE_RANGE[1]))
        # Keep the measurement of features that were seen; lost ones stay where searched.
        if not lost.any():
            self._positions, self._angles, self._scales = pos, ang, scl
            self._lost = lost.copy()
            return TrackResult._owned(pos.copy(), res, lost, ang.copy() if self.rotation else np.zeros(n),
                                      scl.copy(), gns)
        keep = ~lost
        self._positions = np.where(keep[:, None], pos, pred)
        self._angles = np.where(keep, ang, self._angles)
        self._scales = np.where(keep, scl, self._scales)
        self._lost = lost
        out_pos = np.where(keep[:, None] | np.isfinite(res)[:, None], pos, pred)
        return TrackResult(out_pos, res, lost, ang if self.rotation else np.zeros(n), scl, gns)

    def _max_zncc_residual(self) -> np.ndarray:
        """Per feature, the residual at which its correlation is ``min_correlation``: ``v_T (1/ρ² - 1)``."""
        v_t = np.einsum("np,np->n", self._templates.astype(np.float64), self._appearance[:, 1]) ** 2
        v_t /= self._templates.shape[1]
        rho = max(self.min_correlation, 1e-6)
        return v_t * (1.0 / (rho * rho) - 1.0)

    def _refine(self, patches, idx, starts, angles, iterations=None, first=None):
        """LK of the features ``idx`` in ``patches`` from ``starts`` (patch coordinates), at most
        ``iterations`` (default ``max_iterations``). With ``first = (step_px, residual)`` a feature
        whose first update exceeds ``step_px`` on either axis, or whose residual at the start
        exceeds ``residual``, stops there, unconverged. Returns (centres, angles, residuals,
        inside, converged, scales, gains)."""
        it = self.max_iterations if iterations is None else min(iterations, self.max_iterations)
        step, resid = first if first is not None else (None, np.inf)
        m = len(idx)
        if m == self.n_features:  # idx is every feature, in order: the arrays themselves, not copies
            tmpl, gain = self._templates, self._gain
            app = self._appearance if self.match == "zncc" else None
        else:
            tmpl, gain = self._templates[idx], self._gain[idx]
            app = self._appearance[idx] if self.match == "zncc" else None
        if self._matrix_warp:
            sc = self._scales[idx]
            cs, sn = sc * np.cos(angles), sc * np.sin(angles)
            mats = np.stack([np.stack([cs, -sn], -1), np.stack([sn, cs], -1)], -2)
            c, mats, r, inside, conv, g = lk.refine_warp(patches, tmpl, gain, starts, mats, it, self.tolerance_px,
                                                         self._rk, step, resid, self.warp, app)
            a = np.arctan2(mats[:, 1, 0], mats[:, 0, 0])
            return c, a, r, inside, conv, np.hypot(mats[:, 0, 0], mats[:, 1, 0]), g
        if self.rotation:
            c, a, r, inside, conv = lk.refine_rigid(patches, tmpl, gain, starts, angles, it, self.tolerance_px,
                                                    self._rk, step, resid)
            return c, a, r, inside, conv, np.ones(m), np.ones(m)
        if app is not None:
            c, r, inside, conv, g = lk.refine_translation(patches, tmpl, gain, starts, it, self.tolerance_px,
                                                          self._rk, step, resid, app)
            return c, np.zeros(m), r, inside, conv, np.ones(m), g
        c, r, inside, conv = lk.refine_translation(patches, tmpl, gain, starts, it, self.tolerance_px, self._rk,
                                                   step, resid)
        return c, np.zeros(m), r, inside, conv, np.ones(m), np.ones(m)

    def _track_single(self, f, wins, idx, centres, stack=None):
        """Single-level search of the features ``idx`` (windows inside the frame ``f``, or all of them,
        in order, in ``stack``): the windows smoothed in one call, LK from the prediction, the coarse
        search where that is not accepted (module docstring). Returns (origins, centres, angles,
        residuals, inside, scales, gains)."""
        w, hh = int(wins[0, 2]), int(wins[0, 3])  # all windows have one size at a single level
        m = len(idx)
        if stack is not None:
            raw = stack.reshape(m * hh, w)
        else:
            raw = np.empty((m * hh, w), np.float32)
            for j, (x0, y0) in enumerate(wins[idx, :2].tolist()):
                raw[j * hh:(j + 1) * hh] = f[y0:y0 + hh, x0:x0 + w]
        # One blur for all windows stacked vertically: rows closer than the kernel radius to a
        # window's edge mix with the neighbour, but no path reads them (LK and the coarse search
        # keep off the outer ``_rk`` rows and columns); every other row equals the window's own blur.
        patches = self._smooth(raw).reshape(m, hh, w)
        origin = wins[idx, :2].astype(float)
        angles = self._angles[idx]
        if self.lk_first:
            starts = centres[idx] - origin
            c, a, r, inside, conv, sc, g = self._refine(patches, idx, starts, angles, _LK_FIRST_ITERATIONS,
                                                        (_LK_FIRST_STEP_PX, self.lost_residual))
            accept = inside & conv & (r <= self.lk_first_residual)
            accept &= np.abs(c - starts).max(axis=1) <= self.search_radius_px
            if self.match == "zncc":
                accept &= (g >= LOST_GAIN_RANGE[0]) & (g <= LOST_GAIN_RANGE[1])
            if self.warp == "similarity":
                accept &= (sc >= LOST_SCALE_RANGE[0]) & (sc <= LOST_SCALE_RANGE[1])
            redo = np.flatnonzero(~accept)
        else:
            c, a = np.empty((m, 2)), np.empty(m)
            r, inside = np.empty(m), np.empty(m, bool)
            sc, g = np.ones(m), np.ones(m)
            redo = np.arange(m)
        if len(redo):
            self.coarse_searches += len(redo)
            sub_p = patches[redo] if len(redo) < m else patches
            starts = self._coarse_mins(sub_p, idx[redo])
            c[redo], a[redo], r[redo], inside[redo], _, sc[redo], g[redo] = self._refine(sub_p, idx[redo], starts,
                                                                                        angles[redo])
        return origin, c, a, r, inside, sc, g

    def _track_pyramid(self, f, wins, idx, centres, ok):
        """Coarse-to-fine search then LK, one feature at a time (``pyramid_levels > 1``).
        Returns (origins, centres, angles, residuals, inside, scales, gains, idx); ``ok`` is updated in place."""
        patches, origins, starts = [], [], []
        for i in idx.tolist():
            got = self._coarse_search(f, i, centres[i], tuple(int(v) for v in wins[i]))
            if got is None:
                ok[i] = False
                continue
            patches.append(got[0])
            origins.append(got[1])
            starts.append(got[2])
        self.coarse_searches += len(idx)
        idx = np.flatnonzero(ok)
        if not len(idx):
            return None, None, None, None, None, None, None, idx
        c, a, r, inside, _, sc, g = self._refine(np.stack(patches), idx, np.array(starts, float), self._angles[idx])
        return np.array(origins, float), c, a, r, inside, sc, g, idx

    def _coarse_mins(self, patches, idx):
        """:meth:`_coarse_min` of each feature ``idx[j]`` in ``patches[j]`` (M, 2); the SSD searches in one call
        (:func:`ssd.coarse_minima`)."""
        if self.match == "zncc":
            return np.array([self._coarse_min(p, int(i)) for p, i in zip(patches, idx.tolist())])
        return ssd.coarse_minima(patches, self._search_templates, idx, self._rk + _LK_MARGIN_PX)

    def _coarse_min(self, patch, i):
        """Integer template centre (patch coordinates) of feature ``i``'s SSD minimum in a
        smoothed patch, keeping the margin LK needs (:func:`ssd.coarse_minimum`)."""
        return ssd.coarse_minimum(patch, self._match_templates[i], self._rk + _LK_MARGIN_PX, self.match)

    def _coarse_search(self, f, i, centre, win):
        """Pyramid search: level-0 patch (smoothed) around the pyramid's estimate, its frame
        origin, and the integer template centre of the SSD minimum in patch coordinates;
        None if the patch would leave the window."""
        x0, y0, w, hh = win
        t, h = self.template_size, self._half
        est = ssd.pyramid_search(f[y0:y0 + hh, x0:x0 + w], (x0, y0), centre, self._coarse[i], self.search_radius_px,
                                 method=self.match)
        m = self._fine_margin(2)  # finest level: +-2 px around the pyramid's estimate
        px0, py0 = (int(v) for v in np.round(est - h) - m)
        size = t + 2 * m
        if px0 < x0 or py0 < y0 or px0 + size > x0 + w or py0 + size > y0 + hh:
            return None
        patch = self._smooth(f[py0:py0 + size, px0:px0 + size])
        return patch, (px0, py0), self._coarse_min(patch, i)

    # ------------------------------------------------------------------ error
    def error(self, desired_px, deadband_px: float = 0.0, mode: str = "feature") -> np.ndarray:
        """Feature error ``x(k) - x_D`` (eq. 17's sign) with the deadband applied, (N, 2) px.

        Uses the last positions measured by :meth:`track`; lost features (as of the
        last call) get NaN rows, so a controller cannot mistake them for features
        at rest. ``mode`` is "feature" (each feature's error zeroed within a disc of
        ``deadband_px``) or "set" (all zeroed when the set's RMS error norm is
        within it); see :func:`microservo.controllers.deadband.apply_deadband`.
        """
        d = np.array(desired_px, dtype=float)
        if d.shape != (self.n_features, 2):
            raise TrackerError(f"desired_px has shape {d.shape}; ({self.n_features}, 2) px is required")
        e = self._positions - d
        e[self._lost] = np.nan
        return apply_deadband(e, deadband_px, mode=mode)
