"""The microscope camera: renders 8- to 16-bit frames of a scene at the stage's true pose.

Image formation, one frame (SI units inside, grey levels and pixels at the output)
---------------------------------------------------------------------------------
1. **Geometry.** Pixel (column, row) sees the part point given by the projection of
   :mod:`microservo.controllers.projection` (eqs. 4-6, :func:`~microservo.controllers.projection.part_from_pixels`,
   the camera mount of ``optics`` included), an affine map for a stage pose
   (X, Y, Z, theta). Motion along Z does not move the image (scaled orthographic
   projection); it changes the focus.
2. **Optics.** ``psf = "gaussian"`` (the default): a Gaussian PSF per point, of object-space variance
   ``σ² = σ_diff² + (|dz| tan θ / 2)²`` (:func:`microservo.cosim.microscope.optics.defocus_sigma`):
   in focus its FWHM equals the resolution R = λ/(2 NA); out of focus it grows
   with the geometric blur disc radius |dz| tan θ, θ = asin(NA/n). Here dz is the
   camera-frame depth Z_C = -(Z + p_z - focus_z_m) of the surface point.
   ``psf = "pupil"``: the incoherent PSF of the objective's circular pupil defocused by
   dz (:mod:`microservo.cosim.microscope.psf`: the Airy pattern in focus, rings and a
   blur disc of radius |dz| tan θ out of focus), applied through its OTF.
3. **Sensor.** Each pixel integrates over its area; modelled as a Gaussian of
   1/sqrt(12) px per axis (the box's second moment) added in quadrature (with the
   pupil PSF: the box itself, its transfer ``sinc(f_x p) sinc(f_y p)``).
   Grey level ``S = black_level_grey + white_grey · reflectance``.
4. **Exposure.** With ``exposure_s > 0`` the pixel also integrates over time: the
   noise-free image is the trapezoid-rule mean of the images at N true poses spaced
   uniformly over [t_k - exposure_s, t_k] (:meth:`Camera.exposure_motion` picks them:
   N = 1 + ceil(4 L), one sample per quarter pixel of the largest image motion L over
   the frame, at most :data:`MAX_EXPOSURE_SAMPLES`).
5. **Noise.** Shot noise (Poisson, approximated as Gaussian of variance
   ``S / gain_e_per_grey`` grey²) plus read noise ``read_noise_grey``, added once;
   then rounding to ``bit_depth`` bits with saturation at ``2^bit_depth - 1``.

Bit depth. A b-bit camera's grey scale is the 8-bit one times ``2^(b - 8)`` (an ADC
with more bits over the same full well): the default white and black levels and the
grey level of a full well scale by it, so a scene looks the same at every depth and a
12-bit frame is 16 times the 8-bit one, to the rounding. Read noise is in grey levels
of the configured depth. Frames are uint8 for 8 bits and uint16 for 10, 12 and 16.

Implementation (why a frame costs about a millisecond)
------------------------------------------------------
The scene is rasterized once per window of part coordinates (the field of view
plus a margin) at ``oversample`` samples per object pixel (default 2, more if the
in-focus blur is under a sample), on a lattice fixed in part coordinates. For a
given blur the raster is prefiltered once (OpenCV Gaussian blur; blurs of more
than 8 samples on a ``pyrDown`` level) and cached; the prefilter leaves out the
mean blur that the scene's anti-aliasing and the bilinear resampling add. A frame
is then one bilinear resampling of that level: for a pure translation (theta = 0)
``cv2.warpAffine`` with the offset on OpenCV's 1/32-sample weight grid (position
error <= 1/64 sample = 1/128 px, and bit-identical blocks); otherwise ``cv2.remap``
with per-pixel maps. A camera turned or mirrored on its mount never has a pure
translation's map (its linear part is not the stride times the identity), so it
always takes ``cv2.remap``. With an exposure, each of its N poses is one such
resampling of the same levels. Scenes with a height map use a fixed stack of blur levels
(σ ratio sqrt 2; 2^(1/4) with the pupil PSF), each pixel blending the two that bracket its
own σ with the weight that matches its variance; a level is resampled and weighted only over
the rectangle of the pixels that use it, and a whole frame's resampled levels are kept while the
stage's X, Y and angle hold (a focal stack then costs a few milliseconds a frame). The raster of
a procedural scene, and the window's pyramid and blur levels, are shared by the cameras (of other
seeds) that rasterize the same window (:meth:`Scene.cache_key`).

With the pupil PSF a level is the raster (or its ``pyrDown`` level, by the same rule)
multiplied in the Fourier domain (one ``rfft2`` of the level, reflect-padded by the PSF's
reach, and one inverse) by the pupil's OTF at the defocus whose Gaussian-equivalent σ is the
level's (:func:`microservo.cosim.microscope.optics.defocus_from_sigma`, so levels are cached
under the same keys), times the pixel box's transfer, divided by the Gaussian of the blur
the raster's ramps, the pyramid and the resampling already add (the variance the Gaussian
path subtracts); that costs a few tens of milliseconds per level where a Gaussian costs a few.

Noise is a deterministic function of (seed, frame_index, pixel): a bank of standard
normals drawn once from ``default_rng(seed)``, of size (H + 256, W + 256), read at a
per-frame offset and sign drawn from ``default_rng([seed, frame_index])``. Every
operation is per pixel and independent of the neighbourhood rendered, so the
region-of-interest mode gives exactly the full frame's pixels.
"""
from __future__ import annotations

import math
from collections import OrderedDict

import cv2
import numpy as np

from microservo.controllers.projection import (
    image_centre_px,
    is_mounted,
    mount_matrix,
    part_from_pixels,
    project_part_points,
)
from microservo.cosim.microscope import frame_draws
from microservo.cosim.microscope import psf as pupil_psf
from microservo.cosim.microscope.optics import Optics, defocus_from_sigma, diffraction_sigma
from microservo.cosim.microscope.scene import Scene
from microservo.errors import InputError
from microservo.native import render_windows as _compiled

#: Per-axis σ of a pixel's box response, in pixels (1/sqrt(12)).
PIXEL_BOX_SIGMA_PX = 1.0 / math.sqrt(12.0)
#: Extra noise-bank rows/columns beyond the frame: per-frame offsets are drawn in [0, NOISE_BANK_MARGIN].
NOISE_BANK_MARGIN = 256
#: Ratio of σ between successive blur levels of the height-map stack (blends match the variance).
LEVEL_RATIO = math.sqrt(2.0)
#: The same with the pupil PSF: its levels differ in shape as well as width, so they are closer.
PUPIL_LEVEL_RATIO = 2.0 ** 0.25
#: The defocus PSF models a camera renders with (``psf``).
PSFS = ("gaussian", "pupil")
#: Airy radii of the in-focus PSF's tails kept by the pupil levels' padding (beyond: < 1e-4 of the peak).
_PUPIL_TAIL_AIRY_RADII = 8.0
_WINDOW_SNAP = 32  # raster windows start on multiples of this many samples of the part lattice
_MAX_CACHED_LEVELS = 8
#: Windows whose pyramid and blur levels are shared between cameras (Camera._level_store): repeated runs
#: of one scene (seeds of a focal stack) blur its window once. A window's levels of the serration at 100X
#: are about 150 MB.
_SHARED_WINDOWS: OrderedDict = OrderedDict()
_MAX_SHARED_WINDOWS = 1
_NOISE_DRAW_BATCH = 16  # frames whose noise offsets are drawn together (Camera._noise_draw)
#: Bit depths a camera can have; frames are uint8 for 8 and uint16 for the others.
BIT_DEPTHS = (8, 10, 12, 16)
#: The 8-bit camera's white and black levels (grey levels above black of reflectance 1, and of 0).
WHITE_GREY_8BIT = 200.0
BLACK_LEVEL_GREY_8BIT = 10.0
#: Exposure samples per pixel of image motion (one per quarter pixel), and their most.
EXPOSURE_SAMPLES_PER_PX = 4.0
MAX_EXPOSURE_SAMPLES = 128
#: Blur levels are cached per PSF sigma quantized to this relative step: a stage whose Z
#: drifts slowly (thermal growth) reuses a level for many frames instead of blurring the
#: whole raster every frame; 0.5 % of sigma is far below what a focus measure resolves.
SIGMA_STEP_REL = 0.005


def _warp_translation(arr, s: int, tx: float, ty: float, x0: int, y0: int, w: int, h: int, out=None) -> np.ndarray:
    """Pixel block (x0, y0, w, h) of level ``arr`` at a translation: sample ``(s (x0 + i) + tx, s (y0 + j) + ty)``,
    bilinear (``cv2.warpAffine``, border replicated): :meth:`Camera._sample`'s translation path."""
    return cv2.warpAffine(arr, np.array([[s, 0.0, tx + s * x0], [0.0, s, ty + s * y0]]), (w, h), dst=out,
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)


def quantized_sigma_m(sigma_m: float) -> float:
    """``sigma`` rounded to the nearest power of ``1 + SIGMA_STEP_REL`` (metres)."""
    if sigma_m <= 0:
        return sigma_m
    k = round(math.log(sigma_m) / math.log1p(SIGMA_STEP_REL))
    return math.exp(k * math.log1p(SIGMA_STEP_REL))
_INTER_TAB = 32.0  # OpenCV's bilinear weight grid: 1/32 sample (INTER_BITS = 5)
_RAMP_VARIANCE = 1.0 / 12.0  # a scene's anti-aliased edge: a ramp one raster sample wide
_BILINEAR_MEAN_VARIANCE = 1.0 / 6.0  # bilinear interpolation at offset t adds t(1 - t) samples²; mean 1/6


def make_noise_bank(seed: int, width: int, height: int) -> np.ndarray:
    """The camera's noise bank (module docstring, "Noise"): standard normals drawn once from
    ``default_rng(seed)``, float32 of shape ``(height + NOISE_BANK_MARGIN, width + NOISE_BANK_MARGIN)``."""
    return np.random.default_rng(int(seed)).standard_normal((height + NOISE_BANK_MARGIN, width + NOISE_BANK_MARGIN),
                                                            dtype=np.float32)


def _finite(name, value, minimum=None, strict=False):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} = {value!r} is not a number") from None
    if not math.isfinite(v) or (minimum is not None and (v <= minimum if strict else v < minimum)):
        bound = "" if minimum is None else f" {'>' if strict else '>='} {minimum}"
        raise InputError(f"{name} = {value!r} is not allowed; it must be a finite number{bound}")
    return v


class Camera:
    """A microscope camera looking at ``scene`` through ``optics``.

    Parameters
    ----------
    optics : microservo.cosim.microscope.optics.Optics
    scene : microservo.cosim.microscope.scene.Scene
    seed : int
        Seed of the noise generator (recorded in result files by the caller).
    read_noise_grey : float
        Read-noise σ, grey levels of the configured depth (2.0).
    full_well_e : float or None
        Electrons at full scale (255 · 2^(b-8) grey); sets the conversion gain
        ``gain_e_per_grey = full_well_e / (255 · 2^(b-8))`` unless that is given. None
        (and no gain) disables shot noise.
    gain_e_per_grey : float or None
        Conversion gain, electrons per grey level; shot variance is ``S / gain`` grey².
    white_grey : float or None
        Grey level above black of a reflectance-1 surface (exposure); None: 200 · 2^(b-8).
    black_level_grey : float or None
        Grey level of a reflectance-0 surface (keeps noise off the 0 clip); None: 10 · 2^(b-8).
    bit_depth : int
        Bits per pixel, one of :data:`BIT_DEPTHS` (8): grey levels 0 .. 2^b - 1.
    exposure_s : float
        Exposure time ending at the frame time, s (0: instantaneous). The camera does
        not know the motion; the caller passes it to :meth:`render` (``motion``), and
        :meth:`exposure_motion` samples it from the stage's record.
    focus_z_m : float
        Stage Z (metres) at which the part plane p_z = 0 is in focus.
    oversample : int or None
        Raster samples per object pixel; None picks the smallest integer (1..4)
        that puts the in-focus PSF at >= 1 raster sample σ.
    window_margin : float
        Extra part area rasterized around the field of view, as a fraction of
        the field's larger side on each side (0.25).
    psf : str
        Defocus PSF, one of :data:`PSFS`: "gaussian" (the default) or "pupil" (module
        docstring, "Optics").
    noise_bank : ndarray or None
        The bank :func:`make_noise_bank` gives for ``seed`` and the image size, made beforehand
        (a batch of runs of one seed shares it; it is only read). None: made here.
    """

    def __init__(self, optics: Optics, scene: Scene, *, seed: int, read_noise_grey: float = 2.0,
                 full_well_e: float | None = 20000.0, gain_e_per_grey: float | None = None,
                 white_grey: float | None = None, black_level_grey: float | None = None, focus_z_m: float = 0.0,
                 oversample: int | None = None, window_margin: float = 0.25, bit_depth: int = 8,
                 exposure_s: float = 0.0, psf: str = "gaussian", noise_bank: np.ndarray | None = None):
        if not isinstance(optics, Optics):
            raise InputError(f"optics = {optics!r} is not allowed; it must be a microservo.cosim.microscope.optics.Optics")
        if not isinstance(scene, Scene):
            raise InputError(f"scene = {scene!r} is not allowed; it must be a microservo.cosim.microscope.scene.Scene")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise InputError(f"seed = {seed!r} is not allowed; it must be an integer >= 0")
        self.optics, self.scene, self.seed = optics, scene, int(seed)
        if psf not in PSFS:
            raise InputError(f"psf = {psf!r} is not allowed; it must be one of {', '.join(map(repr, PSFS))}")
        self.psf = psf
        self._level_ratio = PUPIL_LEVEL_RATIO if psf == "pupil" else LEVEL_RATIO
        if isinstance(bit_depth, bool) or bit_depth not in BIT_DEPTHS:
            raise InputError(f"bit_depth = {bit_depth!r} is not allowed; it must be one of "
                             f"{', '.join(map(str, BIT_DEPTHS))}")
        self.bit_depth = int(bit_depth)
        #: Largest grey level of a frame, 2^b - 1.
        self.full_scale_grey = float(2 ** self.bit_depth - 1)
        self.dtype = np.uint8 if self.bit_depth == 8 else np.uint16
        scale = float(2 ** (self.bit_depth - 8))  # grey levels of this depth per 8-bit grey level
        self.read_noise_grey = _finite("read_noise_grey", read_noise_grey, 0.0)
        if gain_e_per_grey is None and full_well_e is not None:
            gain_e_per_grey = _finite("full_well_e", full_well_e, 0.0, strict=True) / (255.0 * scale)
        self.full_well_e = None if full_well_e is None else float(full_well_e)
        self.gain_e_per_grey = None if gain_e_per_grey is None else _finite("gain_e_per_grey", gain_e_per_grey,
                                                                           0.0, strict=True)
        self.white_grey = _finite("white_grey", WHITE_GREY_8BIT * scale if white_grey is None else white_grey,
                                  0.0, strict=True)
        self.black_level_grey = _finite("black_level_grey", BLACK_LEVEL_GREY_8BIT * scale
                                        if black_level_grey is None else black_level_grey, 0.0)
        if self.black_level_grey + self.white_grey > self.full_scale_grey:
            raise InputError(f"white_grey + black_level_grey = {self.white_grey + self.black_level_grey!r} is "
                             f"not allowed; it must be <= {self.full_scale_grey:g} (a {self.bit_depth}-bit frame)")
        self.exposure_s = _finite("exposure_s", exposure_s, 0.0)
        self.focus_z_m = _finite("focus_z_m", focus_z_m)
        self.window_margin = _finite("window_margin", window_margin, 0.0)
        self.width, self.height = optics.image_size
        self.object_pixel_m = optics.object_pixel_m
        s0 = diffraction_sigma(optics.wavelength_m, optics.numerical_aperture)
        self._sigma_focus_m = s0
        if oversample is None:
            s_px = min(math.hypot(s0 / p, PIXEL_BOX_SIGMA_PX) for p in self.object_pixel_m)
            oversample = min(4, max(2, math.ceil(1.0 / s_px)))
        if isinstance(oversample, bool) or not isinstance(oversample, (int, np.integer)) or not 1 <= oversample <= 8:
            raise InputError(f"oversample = {oversample!r} is not allowed; it must be an integer in 1..8")
        self.oversample = int(oversample)
        self.raster_pixel_m = (self.object_pixel_m[0] / self.oversample, self.object_pixel_m[1] / self.oversample)
        shape = (self.height + NOISE_BANK_MARGIN, self.width + NOISE_BANK_MARGIN)
        if noise_bank is None:
            noise_bank = make_noise_bank(self.seed, self.width, self.height)
        elif noise_bank.shape != shape or noise_bank.dtype != np.float32:
            raise InputError(f"noise_bank of shape {noise_bank.shape} and dtype {noise_bank.dtype} is not allowed; "
                             f"it must be make_noise_bank(seed, {self.width}, {self.height}): float32 {shape}")
        self._bank = noise_bank
        self._window_cache: dict = {}  # (n, w, h) -> render_windows' map buffers and index ranges
        self._window = None  # (gi0, gj0, ny, nx): global lattice index of sample (0, 0) and shape
        self._refl = self._height = None
        self._height_range = (0.0, 0.0)
        self._pyramid: list[np.ndarray] = []
        self._levels: OrderedDict = OrderedDict()
        self.rasterizations = 0  # how many windows were rasterized (for benchmarks and tests)
        self._map_memo = None  # (k, rows, _level_map result, exact key) of the last frame (_level_map_rows)
        self._resampled: dict = {}  # level key -> (map key, the level resampled over a whole frame) (_blend_levels)
        self._blur_memo = None  # (key, guard, sigma) of the last frame (_blur_at)
        self._noise_draws: dict = {}  # frame index -> (bank row offset, column offset, sign) (_noise_draw)
        self._points_memo = None  # (optics, raster pitch, _affine_points())
        self._noise_memo = None  # (noise settings, _kernel_noise())

    # ------------------------------------------------------------------ public

    def prepare(self, pose) -> None:
        """Rasterize the window and blur the level a frame at ``pose`` needs (what :meth:`render` does before it
        samples), so that the frames after it render as they do after a frame at ``pose``: for a caller that
        has that frame already (a memo of a run's frame 0)."""
        self._frame_state(self._check_pose(pose))

    def render(self, pose, frame_index: int, rois=None, motion=None) -> np.ndarray:
        """Render the frame seen at stage pose ``(X, Y, Z, theta)`` (metres, radians; the TRUE pose).

        Parameters
        ----------
        pose : sequence of 4 floats
        frame_index : int
            Frame number (>= 0); with the seed it fixes the noise.
        rois : list of (x0, y0, w, h) or None
            Pixel rectangles (column, row of the top-left pixel, width, height) to
            render; the rest of the frame is 0. Rectangles are clipped to the frame.
            Inside them the pixels equal the full frame's exactly.
        motion : array_like (N, 4) or None
            The true poses at N times spaced uniformly over the exposure, the last
            one the frame's ``pose`` (:meth:`exposure_motion`). The noise-free image
            is their trapezoid-rule mean (end samples weighted 1/2), and the noise is
            added once; one pose gives the instantaneous frame bit for bit. None: the
            instantaneous frame at ``pose``.

        Returns
        -------
        ndarray, shape (H, W): uint8 for 8 bits, uint16 for more (values 0 .. 2^b - 1)
        """
        pose = self._check_pose(pose)
        if isinstance(frame_index, bool) or not isinstance(frame_index, (int, np.integer)) or frame_index < 0:
            raise InputError(f"frame_index = {frame_index!r} is not allowed; it must be an integer >= 0")
        blocks = self._check_rois(rois)
        oy, ox, negative = self._noise_draw(int(frame_index))
        if motion is not None:
            return self._render_exposure(self._check_motion(motion), blocks, oy, ox, negative)
        state = self._frame_state(pose)
        if rois is None:
            frame = self._frame_compiled(state, oy, ox, negative)
            if frame is not None:
                return frame
            grey = self._grey_block(state, 0, 0, self.width, self.height)
            return self._add_noise(grey, self._bank[oy:oy + self.height, ox:ox + self.width], negative)
        frame = np.zeros((self.height, self.width), self.dtype)
        if state[2] is not None:
            # Flat scene: blocks of one width resampled into one array, one above the other, so the
            # noise is one pass over them all (every operation is per pixel: same pixels as block by block).
            by_width: dict = {}
            for b in blocks:
                by_width.setdefault(b[2], []).append(b)
            for w, group in by_width.items():
                grey = np.empty((sum(b[3] for b in group), w), np.float32)
                r = 0
                for x0, y0, _, h in group:
                    self._sample(state[2], state[0], x0, y0, w, h, out=grey[r:r + h])
                    r += h
                bank = self._bank
                if len(group) == 1:
                    x0, y0, _, h = group[0]
                    noise = bank[oy + y0:oy + y0 + h, ox + x0:ox + x0 + w]
                else:
                    noise = np.concatenate([bank[oy + y0:oy + y0 + h, ox + x0:ox + x0 + w] for x0, y0, _, h in group])
                out = self._add_noise(grey, noise, negative)
                r = 0
                for x0, y0, _, h in group:
                    frame[y0:y0 + h, x0:x0 + w] = out[r:r + h]
                    r += h
            return frame
        for x0, y0, w, h in blocks:
            grey = self._grey_block(state, x0, y0, w, h)
            frame[y0:y0 + h, x0:x0 + w] = self._add_noise(
                grey, self._bank[oy + y0:oy + y0 + h, ox + x0:ox + x0 + w], negative)
        return frame

    def render_windows(self, pose, frame_index: int, windows, motion=None) -> np.ndarray:
        """The pixels of ``windows`` in the frame :meth:`render` gives, stacked: ``(N, h, w)``.

        ``windows`` is an integer array ``(N, 4)`` of ``(x0, y0, w, h)``, every rectangle of one
        size and inside the frame (a tracker's windows, :meth:`SSDTracker.window_array
        <microservo.cosim.vision.tracker.SSDTracker.window_array>`). Window ``i`` equals
        ``render(pose, frame_index, rois=windows, motion=motion)[y0:y0 + h, x0:x0 + w]`` bit for
        bit. A flat scene's instantaneous frame is one resampling of all windows (one ``cv2.remap``
        with the maps of every window's pixels, which samples exactly as ``cv2.warpAffine`` of each
        block does: the translation's coordinates are on the 1/32-sample grid), one noise gather
        and one noise pass; a height map or an exposure renders the rectangles as :meth:`render`
        does and cuts them out.
        """
        wins = np.asarray(windows)
        wl = wins.tolist() if wins.ndim == 2 and wins.shape[1] == 4 and wins.dtype.kind in "iu" else None
        n = len(wl) if wl else 0
        w, h = (wl[0][2], wl[0][3]) if n else (0, 0)
        if (not n or w < 1 or h < 1 or any(r[2] != w or r[3] != h or r[0] < 0 or r[1] < 0 or r[0] + w > self.width
                                           or r[1] + h > self.height for r in wl)):
            raise InputError(f"windows = {windows!r} is not allowed; it must be (N, 4) integers (x0, y0, w, h) "
                             f"of one size, each inside the {self.width}x{self.height} frame")
        pose = self._check_pose(pose)
        if isinstance(frame_index, bool) or not isinstance(frame_index, (int, np.integer)) or frame_index < 0:
            raise InputError(f"frame_index = {frame_index!r} is not allowed; it must be an integer >= 0")
        state = None if motion is not None else self._frame_rows(pose)
        if state is None or state[2] is None:  # height map or exposure: the general path, cut out
            frame = self.render(pose, frame_index, rois=[tuple(r) for r in wl], motion=motion)
            return np.stack([frame[y0:y0 + h, x0:x0 + w] for x0, y0, _, _ in wl])
        oy, ox, negative = self._noise_draw(int(frame_index))
        arr, k = state[2]
        m, tr = self._level_map_rows(k, state[0])
        if tr is not None:
            s, tx, ty = tr
            if _compiled.available():  # one C call (microservo.native.render_windows)
                out = _compiled.render_stack(arr, s, tx, ty, wins, self._bank, oy, ox, negative, self._kernel_noise(),
                                             self.dtype, wl)
                if out is not None:
                    return out
            return self._windows_translation(arr, s, tx, ty, wins, self._bank, oy, ox, negative)
        mx, my, ar_w, ar_h = self._window_buffers(n, w, h)
        x0, y0 = wins[:, 0, None], wins[:, 1, None]
        # _sample's remap maps, per pixel from absolute pixel coordinates
        cols = (x0 + ar_w).astype(np.float64)[:, None, :]
        rows = (y0 + ar_h).astype(np.float64)[:, :, None]
        np.add((m[0, 0] * cols).astype(np.float32), (m[0, 1] * rows + m[0, 2]).astype(np.float32), out=mx)
        np.add((m[1, 0] * cols).astype(np.float32), (m[1, 1] * rows + m[1, 2]).astype(np.float32), out=my)
        grey = cv2.remap(arr, mx.reshape(n * h, w), my.reshape(n * h, w), interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
        bank = self._bank
        noise = np.concatenate([bank[oy + b:oy + b + h, ox + a:ox + a + w] for a, b, _, _ in wl])
        return self._add_noise(grey, noise, negative).reshape(n, h, w)

    def _windows_translation(self, arr, s, tx, ty, wins, bank, oy, ox, negative) -> np.ndarray:
        """:meth:`render_windows`'s Python path at a translation ``(s, tx, ty)`` of level ``arr``: one
        ``cv2.remap`` with _sample's warpAffine coordinates ``s (x0 + i) + tx`` (exact in float32), the
        noise of ``bank`` at ``(oy, ox)`` gathered and added in one pass (the portable path of the compiled
        render, :mod:`microservo.native.render_windows`)."""
        n, w, h = len(wins), int(wins[0, 2]), int(wins[0, 3])
        mx, my, ar_w, ar_h = self._window_buffers(n, w, h)
        x0, y0 = wins[:, 0, None], wins[:, 1, None]
        np.copyto(mx, (s * (x0 + ar_w) + tx)[:, None, :], casting="same_kind")
        np.copyto(my, (s * (y0 + ar_h) + ty)[:, :, None], casting="same_kind")
        grey = cv2.remap(arr, mx.reshape(n * h, w), my.reshape(n * h, w), interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
        noise = np.concatenate([bank[oy + b:oy + b + h, ox + a:ox + a + w] for a, b in wins[:, :2].tolist()])
        return self._add_noise(grey, noise, negative).reshape(n, h, w)

    def _frame_compiled(self, state, oy, ox, negative) -> np.ndarray | None:
        """The whole frame of a flat scene at a translation by the compiled render (its one window the frame),
        where the compiled backend is in use; else None (the caller's portable path renders it)."""
        lv = state[2]
        if lv is None or not _compiled.available():
            return None
        _, tr = self._level_map(lv[1], state[0])
        if tr is None:
            return None
        s, tx, ty = tr
        w, h = self.width, self.height
        out = np.empty((1, h, w), self.dtype)
        if not _compiled.render(lv[0], s, tx, ty, np.array([[0, 0, w, h]], np.int64), self._bank, oy, ox, negative,
                                self._kernel_noise(), out):
            return None
        return out[0]

    def _kernel_noise(self) -> tuple:
        """:meth:`_add_noise`'s setting as the compiled render takes it: (mode, 1/gain, read variance, read σ,
        largest grey level), the constants as the float32 values the Python path multiplies and adds (kept
        while the camera's noise settings stay)."""
        key = (self.gain_e_per_grey, self.read_noise_grey, self.full_scale_grey)
        memo = self._noise_memo
        if memo is not None and memo[0] == key:
            return memo[1]
        if self.gain_e_per_grey is not None:
            mode = _compiled.NOISE_SHOT
        else:
            mode = _compiled.NOISE_READ if self.read_noise_grey > 0 else _compiled.NOISE_NONE
        inv_gain = float(np.float32(1.0 / self.gain_e_per_grey)) if self.gain_e_per_grey is not None else 0.0
        noise = (mode, inv_gain, float(np.float32(self.read_noise_grey ** 2)), float(np.float32(self.read_noise_grey)),
                 int(self.full_scale_grey))
        self._noise_memo = (key, noise)
        return noise

    def _window_buffers(self, n: int, w: int, h: int):
        """Map buffers ``(n, h, w)`` float32 for :meth:`render_windows`, and ``arange(w)``, ``arange(h)``;
        built once per size."""
        key = (n, w, h)
        got = self._window_cache.get(key)
        if got is None:
            got = (np.empty((n, h, w), np.float32), np.empty((n, h, w), np.float32), np.arange(w), np.arange(h))
            if len(self._window_cache) > 8:
                self._window_cache.clear()
            self._window_cache[key] = got
        return got

    def _render_exposure(self, motion, blocks, oy, ox, negative) -> np.ndarray:
        """The frame of ``blocks`` integrated over the poses ``motion`` (trapezoid weights), noise once."""
        n = len(motion)
        weights = np.full(n, 1.0 / max(n - 1, 1))
        if n > 1:
            weights[[0, -1]] *= 0.5
        else:
            weights[0] = 1.0
        greys = [np.zeros((h, w), np.float32) for _, _, w, h in blocks]
        for p, wgt in zip(motion, weights):
            state = self._frame_state(tuple(float(v) for v in p))  # one pose at a time: its window and levels
            for g, (x0, y0, w, h) in zip(greys, blocks):
                blk = self._grey_block(state, x0, y0, w, h)
                if wgt != 1.0:
                    blk *= np.float32(wgt)
                g += blk
        frame = np.zeros((self.height, self.width), self.dtype)
        for g, (x0, y0, w, h) in zip(greys, blocks):
            frame[y0:y0 + h, x0:x0 + w] = self._add_noise(g, self._bank[oy + y0:oy + y0 + h, ox + x0:ox + x0 + w],
                                                          negative)
        return frame

    def exposure_motion(self, t_s, poses, t_end_s: float):
        """The poses :meth:`render` integrates over for a frame taken at ``t_end_s``, or None.

        ``(t_s, poses)`` is the stage's record, (K,) times (s) and (K, 4) true poses
        (X, Y, Z, theta), covering [t_end_s - exposure_s, t_end_s]; it is read as
        piecewise linear. Returns None when ``exposure_s`` is 0, else (N, 4) poses at
        N times spaced uniformly over the window, the last at ``t_end_s``, with
        ``N = 1 + ceil(EXPOSURE_SAMPLES_PER_PX · L)`` (at most ``MAX_EXPOSURE_SAMPLES``),
        L the largest path length in pixels that a corner of the frame travels over the
        window (:meth:`image_motion_px`); a stage at rest gives N = 1.
        """
        if self.exposure_s == 0.0:
            return None
        t = np.asarray(t_s, dtype=float).ravel()
        p = np.asarray(poses, dtype=float)
        t_end = float(t_end_s)
        t0 = t_end - self.exposure_s
        tol = 1e-9 * max(1.0, abs(t_end))
        if (p.shape != (len(t), 4) or len(t) < 1 or not np.all(np.isfinite(p)) or not np.all(np.diff(t) > 0)
                or t[0] > t0 + tol or t[-1] < t_end - tol):
            raise InputError(f"the stage record (times {t[:1].tolist()}..{t[-1:].tolist()} s, poses of shape "
                             f"{p.shape}) is not allowed for a frame at t = {t_end!r} s: it must be increasing "
                             f"times with (K, 4) finite poses covering the exposure [{t0!r}, {t_end!r}] s")

        def at(times):
            return np.column_stack([np.interp(times, t, p[:, j]) for j in range(4)])

        inside = t[(t > t0) & (t < t_end)]
        length = self.image_motion_px(at(np.concatenate(([t0], inside, [t_end]))))
        n = min(MAX_EXPOSURE_SAMPLES, 1 + math.ceil(EXPOSURE_SAMPLES_PER_PX * length))
        return at(np.linspace(t0, t_end, n) if n > 1 else np.array([t_end]))

    def image_motion_px(self, path) -> float:
        """Largest path length (px) that a corner of the frame travels through the poses ``path`` ((K, 4))."""
        path = np.asarray(path, dtype=float)
        o = self.optics
        w, h = self.width, self.height
        corners = part_from_pixels(np.array([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]]),
                                   path[-1], o.magnification, o.pixel_pitch_m, o.image_size, **o.mount)
        px = np.array([project_part_points(corners, q, o.magnification, o.pixel_pitch_m, o.image_size,
                                           **o.mount)[0] for q in path])
        if len(px) < 2:
            return 0.0
        return float(np.max(np.sum(np.hypot(*np.moveaxis(np.diff(px, axis=0), -1, 0)), axis=0)))

    def expected_grey(self, pose, rois=None) -> np.ndarray:
        """The noise-free, unquantized frame (float32 grey levels) at ``pose``; 0 outside ``rois``."""
        pose = self._check_pose(pose)
        state = self._frame_state(pose)
        out = np.zeros((self.height, self.width), np.float32)
        for x0, y0, w, h in self._check_rois(rois):
            out[y0:y0 + h, x0:x0 + w] = self._grey_block(state, x0, y0, w, h)
        return out

    def add_noise(self, grey: np.ndarray, frame_index: int) -> np.ndarray:
        """Frame ``frame_index`` of the noise-free whole-frame grey levels ``grey`` (float32, (H, W), used as
        scratch): the noise :meth:`render` adds to its own, then quantized and saturated to the bit depth. For
        a caller that composes a frame of several scenes (:mod:`microservo.cosim.task.bodies`)."""
        if grey.shape != (self.height, self.width) or grey.dtype != np.float32:
            raise InputError(f"grey of shape {grey.shape} and dtype {grey.dtype} is not allowed; it must be float32 "
                             f"({self.height}, {self.width})")
        oy, ox, negative = self._noise_draw(int(frame_index))
        return self._add_noise(grey, self._bank[oy:oy + self.height, ox:ox + self.width], negative)

    def noise_sigma_grey(self, grey):
        """Noise σ (grey levels) at mean grey level ``grey``: ``sqrt(read² + max(grey, 0) / gain)``."""
        g = np.asarray(grey, dtype=np.float32)
        var = np.float32(self.read_noise_grey ** 2)
        if self.gain_e_per_grey is not None:
            var = var + np.maximum(g, 0) / np.float32(self.gain_e_per_grey)
        out = np.sqrt(var, dtype=np.float32) * np.ones_like(g)
        return float(out) if out.ndim == 0 else out

    def psf_sigma_px(self, dz_m) -> tuple[float, float]:
        """Total image-blur σ in pixels (x, y) at defocus dz (metres): optics PSF and pixel box in quadrature."""
        s = float(self.optics.blur_sigma_m(dz_m))
        return tuple(math.hypot(s / p, PIXEL_BOX_SIGMA_PX) for p in self.object_pixel_m)

    # ------------------------------------------------------------------ validation

    @staticmethod
    def _check_pose(pose):
        try:
            vals = tuple(float(v) for v in pose)
        except (TypeError, ValueError):
            raise InputError(f"pose = {pose!r} is not allowed; it must be (X, Y, Z, theta) in metres and "
                              "radians") from None
        if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
            raise InputError(f"pose = {pose!r} is not allowed; it must be 4 finite numbers (X, Y, Z, theta) in "
                              "metres and radians")
        return vals

    @staticmethod
    def _check_motion(motion) -> np.ndarray:
        m = np.asarray(motion, dtype=float)
        if m.ndim != 2 or m.shape[1] != 4 or len(m) == 0 or not np.all(np.isfinite(m)):
            raise InputError(f"motion of shape {np.shape(motion)} is not allowed; it must be (N, 4) finite poses "
                             "(X, Y, Z, theta) in metres and radians, N >= 1")
        return m

    def _check_rois(self, rois):
        if rois is None:
            return [(0, 0, self.width, self.height)]
        out = []
        for k, r in enumerate(rois):
            try:
                x0, y0, w, h = r
                ints = ((type(x0) is int and type(y0) is int and type(w) is int and type(h) is int)  # the usual case
                        or all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (x0, y0, w, h)))
            except (TypeError, ValueError):
                ints = False
            if not ints or w < 1 or h < 1:
                raise InputError(f"rois[{k}] = {r!r} is not allowed; it must be (x0, y0, w, h) integers in "
                                  "pixels with w, h >= 1")
            xa, ya = max(int(x0), 0), max(int(y0), 0)
            xb, yb = min(int(x0) + int(w), self.width), min(int(y0) + int(h), self.height)
            if xb > xa and yb > ya:
                out.append((xa, ya, xb - xa, yb - ya))
        return out

    # ------------------------------------------------------------------ geometry and rasters

    def _affine(self, pose) -> np.ndarray:
        """2×3 map from pixel (column, row) to global part-lattice sample coordinates (J, I).

        The part points of pixels (0, 0), (1, 0) and (0, 1) by
        :func:`~microservo.controllers.projection.part_from_pixels`'s arithmetic, written out on
        floats (the same IEEE operations in the same order: the same bits, without a dozen array
        calls on three points). The three points' camera-frame coordinates do not depend on the pose:
        they are kept per optics and raster pitch (:meth:`_affine_points`)."""
        a, b, c, d, e, f = self._affine_rows(pose)
        return np.array([[a, b, c], [d, e, f]])

    def _affine_rows(self, pose) -> tuple:
        """:meth:`_affine`'s map ``[[a, b, c], [d, e, f]]`` as the floats ``(a, b, c, d, e, f)``."""
        x, y, _z, theta = pose
        x, y, theta = float(x), float(y), float(theta)
        if theta == 0.0:  # cos(+-0) = 1 and sin(+-0) = +-0 exactly
            c, s = 1.0, theta
        else:
            c, s = float(np.cos(theta)), float(np.sin(theta))
        points, dx, dy = self._affine_points()
        (xt0, yt0), (xt1, yt1), (xt2, yt2) = points
        ex, ey = xt0 - x, yt0 - y
        j0, i0 = (c * ex + s * ey) / dx, -(-s * ex + c * ey) / dy  # J = p_x / dx, I = -p_y / dy
        ex, ey = xt1 - x, yt1 - y
        j1, i1 = (c * ex + s * ey) / dx, -(-s * ex + c * ey) / dy
        ex, ey = xt2 - x, yt2 - y
        j2, i2 = (c * ex + s * ey) / dx, -(-s * ex + c * ey) / dy
        return (j1 - j0, j2 - j0, j0, i1 - i0, i2 - i0, i0)

    def _affine_points(self):
        """The camera-frame points (m, Y up) of pixels (0, 0), (1, 0) and (0, 1) and the raster pitch (dx, dy):
        :func:`~microservo.controllers.projection.part_from_pixels`'s first steps, kept per optics and pitch."""
        o, pitch = self.optics, self.raster_pixel_m
        memo = self._points_memo
        if memo is None or memo[0] is not o or memo[1] != pitch:
            cx, cy = image_centre_px(o.image_size)
            sx, sy = o.pixel_pitch_m
            mag = o.magnification
            mounted = is_mounted(o.camera_rotation_rad, o.camera_flip)
            a = mount_matrix(o.camera_rotation_rad, o.camera_flip).tolist() if mounted else None
            points = []
            for u, v in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0)):
                xt = (u - cx) * sx / mag
                yt = (v - cy) * sy / mag
                if mounted:
                    xt, yt = a[0][0] * xt + a[1][0] * yt, a[0][1] * xt + a[1][1] * yt
                points.append((xt, -yt))
            memo = self._points_memo = (o, pitch, (tuple(points), *pitch))
        return memo[2]

    def _sigma_raster(self, sigma_obj_m) -> tuple[float, float]:
        """Raster-sample σ (x, y) of optics σ (metres) with the pixel box in quadrature."""
        return tuple(self.oversample * math.hypot(sigma_obj_m / p, PIXEL_BOX_SIGMA_PX) for p in self.object_pixel_m)

    def _ensure_window(self, rows, guard):
        """Rasterize a new window when the frame of the global map ``rows`` (:meth:`_affine_rows`), ``guard``
        samples around it, leaves the current one; whether it did."""
        w, h = self.width, self.height
        a, b, c, d, e, f = rows
        corners = ((-0.5, -0.5), (w - 0.5, -0.5), (-0.5, h - 0.5), (w - 0.5, h - 0.5))
        js = [a * x + b * y + c for x, y in corners]
        is_ = [d * x + e * y + f for x, y in corners]
        j_lo, i_lo = min(js) - guard, min(is_) - guard
        j_hi, i_hi = max(js) + guard, max(is_) + guard
        if self._window is not None:
            gi0, gj0, ny, nx = self._window
            if j_lo >= gj0 and i_lo >= gi0 and j_hi <= gj0 + nx - 1 and i_hi <= gi0 + ny - 1:
                return False
        margin = self.window_margin * max(j_hi - j_lo, i_hi - i_lo)
        gj0 = int(math.floor((j_lo - margin) / _WINDOW_SNAP)) * _WINDOW_SNAP
        gi0 = int(math.floor((i_lo - margin) / _WINDOW_SNAP)) * _WINDOW_SNAP
        nx = int(math.ceil((j_hi + margin + 1 - gj0) / _WINDOW_SNAP)) * _WINDOW_SNAP
        ny = int(math.ceil((i_hi + margin + 1 - gi0) / _WINDOW_SNAP)) * _WINDOW_SNAP
        dx, dy = self.raster_pixel_m
        refl, height = self.scene.raster((dx, dy), (gj0 * dx, -gi0 * dy), (ny, nx))
        self._window = (gi0, gj0, ny, nx)
        self._refl, self._height = refl, height
        self._height_range = (0.0, 0.0) if height is None else (float(height.min()), float(height.max()))
        self._pyramid, self._levels = self._level_store(refl)
        self._resampled.clear()
        self.rasterizations += 1
        return True

    def _level_store(self, refl):
        """A new window's raster pyramid and level cache: shared with the cameras that rasterized the same
        window of the same scene (:meth:`microservo.cosim.microscope.scene.Scene.cache_key`) with the same
        optics, PSF and grey scale (the last :data:`_MAX_SHARED_WINDOWS` such windows in this process; a
        level is a function of those alone), else new."""
        scene_key = self.scene.cache_key()
        if scene_key is None:
            return [refl], OrderedDict()
        o = self.optics
        key = (type(self.scene), scene_key, self._window, self.raster_pixel_m, self.oversample, self.psf,
               self.white_grey, self.black_level_grey, o.wavelength_m, o.numerical_aperture, o.refractive_index,
               tuple(o.object_pixel_m))
        got = _SHARED_WINDOWS.get(key)
        if got is None:
            got = _SHARED_WINDOWS[key] = ([refl], OrderedDict())
            while len(_SHARED_WINDOWS) > _MAX_SHARED_WINDOWS:
                _SHARED_WINDOWS.popitem(last=False)
        else:
            _SHARED_WINDOWS.move_to_end(key)
        return got

    def _level(self, key, sigma_obj_m) -> tuple[np.ndarray, int]:
        """Prefiltered raster in grey levels for optics σ (metres), cached under ``key``.

        Returns ``(arr, k)``: float32 grey levels ``black + white · blurred reflectance`` and
        the number k of pyrDown steps (sample spacing 2^k base samples). The last
        ``_MAX_CACHED_LEVELS`` exact levels are kept; stack levels are kept for the window.
        """
        lv = self._levels.get(key)
        if lv is not None:
            self._levels.move_to_end(key)
            return lv
        sx, sy = self._sigma_raster(sigma_obj_m)
        k = 0  # decimate only large blurs, keeping >= 4 level samples per σ
        while k < 6 and 2.0 ** (k + 1) <= min(sx, sy) / 4.0:
            k += 1
        while len(self._pyramid) <= k:
            self._pyramid.append(cv2.pyrDown(self._pyramid[-1], borderType=cv2.BORDER_REFLECT))
        scale = 2.0 ** k
        # variance already in the image, base samples²: the scene's one-sample edge ramp (1/12), k pyrDown
        # kernels ((4^k - 1)/3) and, on average over sub-sample positions, the bilinear resampling
        # (mean of t(1-t) = 1/6 level samples², i.e. 4^k / 6 base samples²)
        acc = _RAMP_VARIANCE + (4.0 ** k - 1.0) / 3.0 + _BILINEAR_MEAN_VARIANCE * 4.0 ** k
        if self.psf == "pupil":
            arr = self._pupil_blur(self._pyramid[k], k, sigma_obj_m, acc)
        else:
            rx = math.sqrt(max(sx * sx - acc, 0.0)) / scale
            ry = math.sqrt(max(sy * sy - acc, 0.0)) / scale
            arr = cv2.GaussianBlur(self._pyramid[k], (0, 0), sigmaX=max(rx, 1e-3), sigmaY=max(ry, 1e-3),
                                   borderType=cv2.BORDER_REFLECT)
        arr *= np.float32(self.white_grey)
        arr += np.float32(self.black_level_grey)
        lv = (arr, k)
        self._levels[key] = lv
        if key[0] == "exact" and sum(1 for q in self._levels if q[0] == "exact") > _MAX_CACHED_LEVELS:
            del self._levels[next(q for q in self._levels if q[0] == "exact")]
        return lv

    def _pupil_blur(self, img: np.ndarray, k: int, sigma_obj_m: float, acc: float) -> np.ndarray:
        """Level ``img`` (``k`` pyrDown steps of the raster) through the pupil PSF at the defocus of
        Gaussian-equivalent σ ``sigma_obj_m`` (metres) and the pixel box, less the Gaussian blur of
        variance ``acc`` (base samples²) already in the image; float32 of ``img``'s shape."""
        o = self.optics
        dz = defocus_from_sigma(sigma_obj_m, o.wavelength_m, o.numerical_aperture, o.refractive_index)
        scale = 2.0 ** k
        dxm, dym = self.raster_pixel_m[0] * scale, self.raster_pixel_m[1] * scale  # level spacing, m
        reach_m = dz * math.tan(o.aperture_half_angle_rad) + _PUPIL_TAIL_AIRY_RADII * pupil_psf.airy_first_zero_m(
            o.wavelength_m, o.numerical_aperture)
        ny, nx = img.shape
        px = min(int(math.ceil(reach_m / dxm)) + 2, nx - 1)
        py = min(int(math.ceil(reach_m / dym)) + 2, ny - 1)
        padded = cv2.copyMakeBorder(img, py, py, px, px, cv2.BORDER_REFLECT)
        import scipy.fft as scipy_fft  # deliberate lazy import: only the pupil PSF needs it (0.3-0.5 s a process)

        shape = (scipy_fft.next_fast_len(padded.shape[0], real=True), scipy_fft.next_fast_len(padded.shape[1], real=True))
        fy = np.fft.fftfreq(shape[0])[:, None]  # cycles per level sample
        fx = np.fft.rfftfreq(shape[1])[None, :]
        h = pupil_psf.otf(fx / dxm, fy / dym, dz, o.wavelength_m, o.numerical_aperture, o.refractive_index)
        box = self.oversample / scale  # the pixel's width in level samples
        h *= np.sinc(fx * box) * np.sinc(fy * box)
        # undo what the image already has: the raster's ramp and the resampling as the Gaussians the Gaussian
        # path subtracts, and the k pyrDown kernels [1 4 6 4 1]/16 exactly (transfer cos^4(pi f) at each step)
        gauss = acc - (4.0 ** k - 1.0) / 3.0
        h *= np.exp(2.0 * math.pi ** 2 * (gauss / (scale * scale)) * (fx * fx + fy * fy))
        for j in range(k):
            step = 2.0 ** (j - k)  # that pyrDown's sample spacing in level samples
            h /= np.maximum((np.cos(np.pi * fx * step) * np.cos(np.pi * fy * step)) ** 4, 0.25 ** 2)
        np.clip(h, -1.0, 1.0, out=h)
        spec = scipy_fft.rfft2(padded, s=shape)
        spec *= h.astype(np.float32)
        out = scipy_fft.irfft2(spec, s=shape)
        return np.ascontiguousarray(out[py:py + ny, px:px + nx], dtype=np.float32)

    def _sample(self, lv, m_window, x0, y0, w, h, out=None) -> np.ndarray:
        """Bilinear resampling of a level at the pixels of block (x0, y0, w, h); float32 (h, w).

        Translation (theta = 0, integer stride): ``cv2.warpAffine`` with the offset rounded
        to OpenCV's 1/32-sample interpolation grid, so that every fixed-point coordinate is
        exact and a block equals the full frame bit for bit (at most 1/64 sample of
        position error, 1/128 px at the default oversampling). Otherwise ``cv2.remap``
        (same 1/32 grid) with maps computed per pixel from absolute pixel coordinates.
        """
        arr, k = lv
        m, tr = self._level_map(k, m_window)
        if tr is not None:
            return _warp_translation(arr, *tr, x0, y0, w, h, out)
        cols = np.arange(x0, x0 + w, dtype=np.float64)[None, :]
        rows = np.arange(y0, y0 + h, dtype=np.float64)[:, None]
        mx = np.add((m[0, 0] * cols).astype(np.float32), (m[0, 1] * rows + m[0, 2]).astype(np.float32))
        my = np.add((m[1, 0] * cols).astype(np.float32), (m[1, 1] * rows + m[1, 2]).astype(np.float32))
        return cv2.remap(arr, mx, my, dst=out, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    @staticmethod
    def _level_map_uncached(k, rows, oversample):
        scale = 2.0 ** k
        a, b, c, d, e, f = (v / scale for v in rows)  # m_window / 2^k, same bits
        stride = oversample / scale
        s = int(round(stride))
        tol = 1e-9
        if (abs(stride - s) < tol and s >= 1 and abs(a - s) < tol and abs(e - s) < tol
                and abs(b) < tol and abs(d) < tol):
            return None, (s, round(c * _INTER_TAB) / _INTER_TAB, round(f * _INTER_TAB) / _INTER_TAB)
        return np.array([[a, b, c], [d, e, f]]), None

    def _level_map(self, k, m_window):
        """The pixel -> level-sample map of level ``k`` (None for a translation, which needs only the
        rest) and, for a pure translation with an integer stride, ``(s, tx, ty)``: stride and offset
        rounded to OpenCV's 1/32-sample grid (else None)."""
        return self._level_map_rows(k, tuple(m_window.ravel().tolist()))

    def _level_map_rows(self, k, rows):
        """:meth:`_level_map` of the window map ``rows`` (its six floats, :meth:`_frame_rows`). Memoized for the
        last map (every block of a frame asks for the same); a map that is not a translation is kept only under
        its exact bits (a zero's sign included)."""
        memo = self._map_memo
        if memo is not None and memo[0] == k and memo[1] == rows and (memo[2][1] is not None or memo[3] == repr(rows)):
            return memo[2]
        got = self._level_map_uncached(k, rows, self.oversample)
        self._map_memo = (k, rows, got, None if got[1] is not None else repr(rows))
        return got

    def _frame_state(self, pose):
        """Per-frame work shared by all blocks: the window affine (2 x 3), and the blur level (flat scenes)."""
        (a, b, c, d, e, f), z_stage, lv = self._frame_rows(pose)
        return np.array([[a, b, c], [d, e, f]]), z_stage, lv

    def _frame_rows(self, pose):
        """:meth:`_frame_state` with the window affine as its six floats ``(a, b, c, d, e, f)``."""
        g = self._affine_rows(pose)
        z_stage = pose[2]
        for _ in range(2):  # a height scene's dz range is known only once its window is rasterized
            guard, sig = self._blur_at(z_stage)
            if not self._ensure_window(g, guard):
                break
        gi0, gj0, _, _ = self._window
        a, b, c, d, e, f = g
        rows = (a, b, c - gj0, d, e, f - gi0)
        if self._height is None:
            return rows, z_stage, self._level(("exact", sig), sig)
        return rows, z_stage, None

    def _blur_at(self, z_stage):
        """``(guard, sigma)`` at stage Z: the raster guard (samples) for the largest defocus over
        the scene's height range, and the quantized PSF σ (metres) of the part plane. Memoized
        for the last (Z, focus, height range): a stage holding Z does not recompute them."""
        key = (z_stage, self.focus_z_m, self._height_range)
        if self._blur_memo is None or self._blur_memo[0] != key:
            opt = self.optics
            hmin, hmax = self._height_range
            dz_max = max(abs(z_stage + hmin - self.focus_z_m), abs(z_stage + hmax - self.focus_z_m))
            guard = 4.0 * max(self._sigma_raster(float(opt.blur_sigma_m(dz_max)))) + 3.0 + self.oversample
            sig = quantized_sigma_m(float(opt.blur_sigma_m(-(z_stage - self.focus_z_m))))
            self._blur_memo = (key, guard, sig)
        return self._blur_memo[1], self._blur_memo[2]

    def _grey_block(self, state, x0, y0, w, h) -> np.ndarray:
        """Noise-free grey levels (float32, a fresh array) of the pixel block (x0, y0, w, h)."""
        m_window, z_stage, lv = state
        if lv is not None:
            return self._sample(lv, m_window, x0, y0, w, h)
        return self._blend_levels(m_window, z_stage, x0, y0, w, h)

    def _blend_levels(self, m_window, z_stage, x0, y0, w, h) -> np.ndarray:
        """Depth-dependent blur from a stack of levels σ_l = σ_diff · r^l, r = LEVEL_RATIO (PUPIL_LEVEL_RATIO).

        Each pixel blends the two levels that bracket its σ (from its own dz), with the
        weight that makes the blend's variance the pixel's: ``w = (σ² - σ_l²) / (σ_{l+1}² - σ_l²)``.
        A level is resampled and added only over the rectangle of the pixels that use it (a
        rectangle of a frame is the frame's pixels, :meth:`_sample`; elsewhere in it the weight is 0,
        which adds exactly nothing): the pixels of every level's blend over the whole block, bit for bit.
        """
        height = self._resample(("height",), (self._height, 0), m_window, x0, y0, w, h)
        flat_rows = h > 1 and bool((height == height[:1]).all())  # a surface that varies along x only
        hgt = height[:1] if flat_rows else height  # per-pixel values are then those of one row
        dz = -(np.float64(z_stage) + hgt.astype(np.float64) - self.focus_z_m)
        var = np.asarray(self.optics.blur_sigma_m(dz), dtype=np.float64) ** 2
        s0 = self._sigma_focus_m
        ratio = self._level_ratio
        lvl = np.floor(np.log(np.maximum(var / (s0 * s0), 1.0)) / (2.0 * math.log(ratio))).astype(np.int64)
        l_min, l_max = int(lvl.min()), int(lvl.max())
        v_table = (s0 * ratio ** np.arange(l_min, l_max + 1)) ** 2  # (s0 r^l)^2 of every level in the range
        v_lo = v_table[lvl - l_min]
        frac = np.clip((var - v_lo) / (v_lo * (ratio ** 2 - 1.0)), 0.0, 1.0).astype(np.float32)
        w_lo = 1.0 - frac  # float32, as the reference's weights
        # the columns and rows where each level can be used: [min, max + 1] of the levels there
        c_lo, c_hi = lvl.min(axis=0), lvl.max(axis=0) + 1
        r_lo, r_hi = (np.full(h, l_min), np.full(h, l_max + 1)) if flat_rows else (lvl.min(axis=1),
                                                                                  lvl.max(axis=1) + 1)
        out = np.zeros((h, w), np.float32)
        for l in range(l_min, l_max + 2):
            cols = np.flatnonzero((c_lo <= l) & (c_hi >= l))
            rows = np.flatnonzero((r_lo <= l) & (r_hi >= l))
            if not cols.size or not rows.size:
                continue
            ca, cb, ra, rb = int(cols[0]), int(cols[-1]) + 1, int(rows[0]), int(rows[-1]) + 1
            rs = slice(0, 1) if flat_rows else slice(ra, rb)  # one row of weights serves every row
            lv_b, fr_b, wl_b = lvl[rs, ca:cb], frac[rs, ca:cb], w_lo[rs, ca:cb]
            wgt = np.where(lv_b == l, wl_b, 0.0) + np.where(lv_b == l - 1, fr_b, 0.0)
            if not wgt.any():
                continue
            key = ("stack", l)
            arr = self._resample(key, None, m_window, x0, y0, w, h, sigma_m=s0 * ratio ** l, part=(ra, rb, ca, cb))
            out[ra:rb, ca:cb] += arr * wgt
        return out

    def _resample(self, key, lv, m_window, x0, y0, w, h, *, sigma_m=None, part=None) -> np.ndarray:
        """:meth:`_sample` of a level (``lv``, or :meth:`_level` of ``key`` at ``sigma_m``) over the block
        (x0, y0, w, h), or its rows ``ra:rb`` and columns ``ca:cb`` of ``part`` (the same pixels). A whole
        frame's resampling is kept, one per level, while its map stays the same (a focal stack moves Z only:
        every frame of it then blends levels resampled once); blocks smaller than a frame are not kept."""
        full = (x0, y0, w, h) == (0, 0, self.width, self.height)
        if lv is None:
            lv = self._level(key, sigma_m)
        if not full:
            if part is None:
                return self._sample(lv, m_window, x0, y0, w, h)
            ra, rb, ca, cb = part
            return self._sample(lv, m_window, x0 + ca, y0 + ra, cb - ca, rb - ra)
        k = lv[1]
        tr = self._level_map(k, m_window)[1]
        mkey = (k, tr) if tr is not None else (k, m_window.tobytes())  # what decides the resampled pixels
        got = self._resampled.get(key)
        if got is None or got[0] != mkey:
            got = self._resampled[key] = (mkey, self._sample(lv, m_window, x0, y0, w, h))
        arr = got[1]
        if part is None:
            return arr
        ra, rb, ca, cb = part
        return arr[ra:rb, ca:cb]

    # ------------------------------------------------------------------ noise

    def _noise_draw(self, frame_index: int) -> tuple[int, int, bool]:
        """Frame ``frame_index``'s bank offset (rows, columns) and sign, from ``default_rng([seed, frame_index])``.

        Drawn for ``_NOISE_DRAW_BATCH`` successive frames at once and kept: the same numbers,
        but a frame loop then finds them ready instead of building a generator each frame
        (which costs several times more between a loop's other work than in a tight loop).
        The numbers come from :func:`frame_draws.frame_draws` (the generator's definitions in C, or
        in Python integers) where they are the generator's own, which they are checked against
        once per process.
        """
        got = self._noise_draws.get(frame_index)
        if got is None:
            if len(self._noise_draws) > 4 * _NOISE_DRAW_BATCH:
                self._noise_draws.clear()
            draws = frame_draws.frame_draws(self.seed, frame_index, _NOISE_DRAW_BATCH, NOISE_BANK_MARGIN)
            self._noise_draws.update(zip(range(frame_index, frame_index + _NOISE_DRAW_BATCH), draws))
            got = self._noise_draws[frame_index]
        return got

    def _add_noise(self, grey: np.ndarray, bank: np.ndarray, negative: bool) -> np.ndarray:
        """``round(grey ± σ(grey) · bank)`` saturated to the bit depth (round half to even, clip
        to [0, 2^b - 1]; uint8 for 8 bits, uint16 for more).

        Only per-element IEEE operations (multiply, add, sqrt), so a block's pixels do not
        depend on the block. ``grey`` (float32) is used as scratch.
        """
        depth = cv2.CV_8U if self.bit_depth == 8 else cv2.CV_16U
        if self.gain_e_per_grey is not None:
            t = grey * np.float32(1.0 / self.gain_e_per_grey)
            t += np.float32(self.read_noise_grey ** 2)
            cv2.sqrt(t, t)
            cv2.multiply(t, bank, t)
        elif self.read_noise_grey > 0:
            t = bank * np.float32(self.read_noise_grey)
        else:
            return self._saturate(cv2.add(grey, 0.0, dtype=depth))
        return self._saturate((cv2.subtract if negative else cv2.add)(grey, t, dtype=depth))

    def _saturate(self, frame: np.ndarray) -> np.ndarray:
        """Clip a uint16 frame of fewer than 16 bits to 2^b - 1 (uint8 and 16 bits saturate in the cast)."""
        if self.bit_depth not in (8, 16):
            np.minimum(frame, np.uint16(self.full_scale_grey), out=frame)
        return frame
