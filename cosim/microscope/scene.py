"""Scenes: a flat textured part (reflectance in [0, 1]) plus an optional height map (metres).

A scene lives in part coordinates (metres, see :mod:`microservo.controllers.projection`: p_x
right, p_y up when the stage angle is 0, p_z the surface height). It rasterizes
itself for a sampling the camera asks for::

    reflectance, height = scene.raster(pixel_m=(dx, dy), origin_m=(x0, y0), shape=(ny, nx))

Sample ``(i, j)`` is the part point ``(x0 + j dx, y0 - i dy)``: rows go down the
part's y axis, so a raster is the part seen at stage angle 0, in image
orientation. ``reflectance`` is float32 in [0, 1]; ``height`` is float32 metres or
``None`` for a flat part (height 0). A scene's value at a part point does not
depend on the window asked for, so a camera may re-rasterize a moved window and
the texture stays put. Scenes anti-alias themselves for the sampling asked for:
edges are ramps one sample wide and texture finer than 1.5 samples is left out
(a pixel averages it away). A scene with a :meth:`Scene.cache_key` (the procedural ones) keeps
its last rasters: the cameras of repeated runs (seeds) do not rasterize a window again, in this
process nor, through the disk cache of :mod:`microservo.cosim.microscope.raster_cache`, in the next.

Procedural scenes shipped in code (no data files): :func:`electrostatic_column`
(rings and holes at several scales, for tracking at 20X..500X) and
:func:`file_serration` (a triangular ridge 220 µm tall, for depth from defocus);
:func:`from_image` for a user's PNG/TIFF; :func:`uniform` and
:func:`function_scene` for tests and experiments.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from microservo.cosim.microscope import raster_cache
from microservo.cosim.output.images import read_image, to_unit_float
from microservo.errors import InputError


def _check_raster_args(pixel_m, origin_m, shape):
    try:
        dx, dy = (float(v) for v in pixel_m)
    except (TypeError, ValueError):
        raise InputError(f"pixel_m = {pixel_m!r} is not allowed; it must be (dx, dy) in metres, both > 0") from None
    if not (dx > 0 and dy > 0 and math.isfinite(dx) and math.isfinite(dy)):
        raise InputError(f"pixel_m = {pixel_m!r} is not allowed; it must be (dx, dy) in metres, both > 0")
    try:
        x0, y0 = (float(v) for v in origin_m)
    except (TypeError, ValueError):
        raise InputError(f"origin_m = {origin_m!r} is not allowed; it must be (x0, y0) in metres") from None
    try:
        ny, nx = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise InputError(f"shape = {shape!r} is not allowed; it must be (rows, columns), integers >= 1") from None
    if ny < 1 or nx < 1:
        raise InputError(f"shape = {shape!r} is not allowed; it must be (rows, columns), integers >= 1")
    return dx, dy, x0, y0, ny, nx


def grid_coordinates(pixel_m, origin_m, shape) -> tuple[np.ndarray, np.ndarray]:
    """Part coordinates of a raster's samples: ``x[j] = x0 + j dx`` (1, nx) and ``y[i] = y0 - i dy`` (ny, 1), metres."""
    dx, dy, x0, y0, ny, nx = _check_raster_args(pixel_m, origin_m, shape)
    return (x0 + dx * np.arange(nx))[None, :], (y0 - dy * np.arange(ny))[:, None]


class Scene:
    """Base class: a part's reflectance (and optional height) in part coordinates.

    Subclasses implement :meth:`_raster`; :meth:`raster` validates the request.
    """

    name: str = "scene"
    #: True when the scene has a height map (surfaces that are not flat).
    has_height: bool = False

    def raster(self, pixel_m, origin_m, shape) -> tuple[np.ndarray, np.ndarray | None]:
        """Sample the scene on a grid; see the module docstring for the grid convention.

        Parameters
        ----------
        pixel_m : (float, float)
            Sample spacing (dx, dy), metres.
        origin_m : (float, float)
            Part point (x0, y0) of sample (0, 0), metres.
        shape : (int, int)
            (rows, columns).

        Returns
        -------
        reflectance : ndarray, float32, (rows, columns), in [0, 1]
        height : ndarray, float32, metres, or None (flat part at height 0)
        """
        dx, dy, x0, y0, ny, nx = _check_raster_args(pixel_m, origin_m, shape)
        key = self.cache_key()
        got = disk_key = None
        if key is not None:
            key = (type(self), key, dx, dy, x0, y0, ny, nx)
            got = _RASTERS.get(key)
            if got is not None:
                _RASTERS.move_to_end(key)
                return got[0].copy(), None if got[1] is None else got[1].copy()
            disk_key = raster_cache.raster_key(type(self), key[1], (dx, dy), (x0, y0), (ny, nx))
            got = raster_cache.load(disk_key, (ny, nx))
        if got is not None:
            refl, height = got
        else:
            refl, height = self._raster((dx, dy), (x0, y0), (ny, nx))
            refl = np.clip(np.asarray(refl, dtype=np.float32), 0.0, 1.0)
            if height is not None:
                height = np.ascontiguousarray(np.broadcast_to(np.asarray(height, dtype=np.float32), (ny, nx)))
            refl = np.ascontiguousarray(np.broadcast_to(refl, (ny, nx)))
            if disk_key is not None:
                raster_cache.store(disk_key, refl, height)
        if key is not None:
            _RASTERS[key] = (refl.copy(), None if height is None else height.copy())
            while len(_RASTERS) > _MAX_CACHED_RASTERS:
                _RASTERS.popitem(last=False)
        return refl, height

    def cache_key(self):
        """What decides this scene's rasters (a hashable value), or None: a scene with a key has its
        rasters kept (the last :data:`_MAX_CACHED_RASTERS`, in this process) and shared with every scene of
        its type and key, so that the cameras of repeated runs do not rasterize the same window again."""
        return None

    def _raster(self, pixel_m, origin_m, shape):  # pragma: no cover - abstract
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r}>"


#: Rasters of scenes with a :meth:`Scene.cache_key` kept per process (key -> (reflectance, height)).
_RASTERS: OrderedDict = OrderedDict()
#: How many such rasters are kept (a window of the serration at 100X is about 40 MB).
_MAX_CACHED_RASTERS = 2


# --------------------------------------------------------------------------- texture


class MultiscaleTexture:
    """Zero-mean band-pass texture: a sum of octaves of smooth (bicubic) value noise.

    Octave k has lattice cell ``L_k = cell_min_m * 2**k``; its lattice is a periodic
    ``tile × tile`` array of standard normals drawn from ``default_rng(seed)``, turned
    by a random angle and shifted by a random offset, so that lattices of different
    octaves do not line up. Octave k contributes ``weights[k]`` times its noise.
    Evaluation on a raster leaves out octaves whose cell is under ``min_cell_samples``
    samples (the pixel averages them to their zero mean). The value at a part
    point does not depend on the window evaluated (up to OpenCV's 1/32-cell
    interpolation grid).
    """

    def __init__(self, seed: int, cell_min_m: float, n_octaves: int, weights=None, tile: int = 256,
                 min_cell_samples: float = 1.5):
        if not (cell_min_m > 0):
            raise InputError(f"cell_min_m = {cell_min_m!r} is not allowed; it must be > 0 metres")
        if int(n_octaves) < 1:
            raise InputError(f"n_octaves = {n_octaves!r} is not allowed; it must be an integer >= 1")
        self.seed = seed
        self.cells_m = cell_min_m * 2.0 ** np.arange(int(n_octaves))
        w = np.ones(int(n_octaves)) if weights is None else np.asarray(weights, dtype=float)
        if w.shape != self.cells_m.shape:
            raise InputError(f"weights has {w.size} entries; it must have n_octaves = {n_octaves} entries")
        self.weights = w
        self.tile = int(tile)
        self.min_cell_samples = float(min_cell_samples)
        self._lattices = None  # drawn on first use (:meth:`_draw`): a raster read from disk needs none

    def _draw(self) -> None:
        """The octaves' lattices, angles and offsets, drawn from ``default_rng(seed)`` in that order."""
        rng = np.random.default_rng(self.seed)
        self._lattices = [rng.standard_normal((self.tile, self.tile)).astype(np.float32) for _ in self.cells_m]
        self._angles = rng.uniform(0.0, np.pi, len(self.cells_m))
        self._offsets = rng.uniform(0.0, self.tile, (len(self.cells_m), 2))

    def evaluate(self, pixel_m, origin_m, shape) -> np.ndarray:
        """Texture on a raster grid (float32, shape (rows, columns)); grid convention as :meth:`Scene.raster`.

        An octave whose cell spans at least 8 f samples (f = 2, 4, 8, up to
        ``_COARSE``) is evaluated on a grid f times coarser, summed with the other
        octaves of that f and upsampled once (bicubic): it is smooth there, and a window costs a few full-size passes
        instead of one per octave. The coarse grids are aligned to the window origin,
        so windows whose origins differ by multiples of 8 samples (the camera's do)
        agree exactly; other windows agree to the upsampling's error (~1e-2).
        """
        dx, dy, x0, y0, ny, nx = _check_raster_args(pixel_m, origin_m, shape)
        d = max(dx, dy)
        groups: dict[int, list[int]] = {}
        for k, cell in enumerate(self.cells_m):
            if self.weights[k] == 0.0 or cell < self.min_cell_samples * d:
                continue
            f = 1
            while 2 * f <= _COARSE and cell >= 8 * (2 * f) * d:
                f *= 2
            groups.setdefault(f, []).append(k)
        out = np.zeros((ny, nx), np.float32)
        for f, octaves in sorted(groups.items()):
            if f == 1:
                self._accumulate(out, octaves, dx, dy, x0, y0)
                continue
            pad = 2  # coarse samples beyond each edge, so the bicubic upsampling never reaches a border
            nyc, nxc = -(-ny // f) + 2 * pad, -(-nx // f) + 2 * pad
            # cv2.resize by f puts coarse sample q at fine position (q + 0.5) f - 0.5
            off = (0.5 * f - 0.5) - pad * f
            acc = np.zeros((nyc, nxc), np.float32)
            self._accumulate(acc, octaves, f * dx, f * dy, x0 + off * dx, y0 - off * dy)
            up = cv2.resize(acc, (nxc * f, nyc * f), interpolation=cv2.INTER_CUBIC)
            out += up[pad * f:pad * f + ny, pad * f:pad * f + nx]
        return out

    def _accumulate(self, out, octaves, dx, dy, x0, y0) -> None:
        if self._lattices is None:
            self._draw()
        ny, nx = out.shape
        corners = np.array([[0, 0], [nx - 1, 0], [0, ny - 1], [nx - 1, ny - 1]], float)  # (j, i)
        for k in octaves:
            cell, wk, lat, ang = self.cells_m[k], self.weights[k], self._lattices[k], self._angles[k]
            ou, ov = self._offsets[k]
            c, s = math.cos(ang), math.sin(ang)
            # lattice coordinates of part point (x, y): u = (c x + s y)/L + ou, v = (-s x + c y)/L + ov,
            # with x = x0 + j dx, y = y0 - i dy: an affine map of (j, i).
            m = np.array([[c * dx / cell, -s * dy / cell, (c * x0 + s * y0) / cell + ou],
                          [-s * dx / cell, -c * dy / cell, (-s * x0 + c * y0) / cell + ov]])
            uv = corners @ m[:, :2].T + m[:, 2]
            u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 2
            u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 3
            patch = lat[np.ix_(np.arange(v0, v1) % self.tile, np.arange(u0, u1) % self.tile)]
            m[0, 2] -= u0
            m[1, 2] -= v0
            warped = cv2.warpAffine(patch, m, (nx, ny), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                                    borderMode=cv2.BORDER_REFLECT)
            cv2.scaleAdd(warped, float(wk), out, dst=out)


#: Largest coarse-grid factor for the smooth octaves of :class:`MultiscaleTexture` (a power of 2
#: dividing the camera's 32-sample window lattice). 1 evaluates every octave at full resolution.
#: 8 (the default) makes a window ~2.5x cheaper to rasterize and changes the texture by ~1 % of its σ.
_COARSE = 8

#: Variance of one octave of bicubic value noise over unit-variance lattice values (measured, ~0.72):
#: weights divided by sqrt(n · this) give a texture of unit variance.
OCTAVE_VAR = 0.72


def ramp_coverage(distance_px):
    """Anti-aliased coverage of a region whose signed distance is ``distance_px`` samples (< 0 inside)."""
    return np.clip(0.5 - distance_px, 0.0, 1.0)


def textured(base: np.ndarray, texture: np.ndarray, contrast: float) -> np.ndarray:
    """Texture a reflectance map in logit space: ``sigmoid(logit(base) + contrast · texture)``.

    Keeps reflectance inside (0, 1) without clipping (no flat saturated patches) and
    leaves texture visible in dark holes as on bright lands.
    """
    b = np.clip(base, 1e-3, 1 - 1e-3).astype(np.float32)
    z = cv2.log(b / (np.float32(1.0) - b))
    cv2.scaleAdd(texture.astype(np.float32), float(contrast), z, dst=z)
    cv2.exp(-z, z)
    z += np.float32(1.0)
    return cv2.divide(1.0, z)


# --------------------------------------------------------------------------- procedural scenes


class ElectrostaticColumn(Scene):
    """A miniature SEM electrostatic column seen from above (like the paper's Figure 4).

    Concentric grooves and lands (radii 12 µm to 1.6 mm), rings of holes at
    several scales (radius 1 µm at r = 26 µm up to 90 µm at r = 880 µm), a
    surrounding substrate, and a multiplicative multi-scale machining texture
    (value-noise octaves with cells 0.4 µm .. 0.8 mm), so that 16×16 templates are
    trackable at every objective from 20X (field 2.8 mm) to 500X (field 112 µm)
    anywhere within ±0.5 mm of the centre. Flat (height 0). Centred at the part origin.
    """

    name = "electrostatic_column"
    background = 0.62
    substrate = 0.30
    outer_radius_m = 1.6e-3
    # (inner radius, outer radius, reflectance) of grooves/lands, µm
    bands_um = ((0, 12, 0.08), (18, 20, 0.30), (32, 36, 0.28), (70, 78, 0.25), (140, 155, 0.30),
                (260, 290, 0.25), (450, 500, 0.30), (700, 760, 0.75), (1000, 1080, 0.25), (1300, 1400, 0.30))
    # (ring radius, hole radius, count, reflectance) of hole rings, µm
    holes_um = ((26, 1.0, 12, 0.10), (50, 2.5, 16, 0.10), (110, 6.0, 12, 0.10), (210, 15.0, 10, 0.10),
                (380, 35.0, 8, 0.10), (620, 60.0, 6, 0.10), (880, 90.0, 8, 0.10), (1200, 60.0, 12, 0.10))

    def __init__(self, seed: int = 0, texture_contrast: float = 1.0):
        self.seed = seed
        self.texture_contrast = float(texture_contrast)
        # weights fall by 2^(-1/4) per octave from the finest: the finer octaves, seen only at high
        # magnification through a PSF that attenuates them, carry more variance
        w = 2.0 ** (-0.25 * np.arange(12))
        self.texture = MultiscaleTexture(seed, 0.4e-6, 12, weights=w / np.sqrt((w * w).sum() * OCTAVE_VAR))
        rng = np.random.default_rng([seed, 1])
        self._hole_phase = rng.uniform(0, 2 * np.pi, len(self.holes_um))

    def cache_key(self):
        """The seed and texture contrast (everything else is fixed in the class)."""
        return (self.seed, self.texture_contrast)

    def _raster(self, pixel_m, origin_m, shape):
        dx, dy = pixel_m
        px = math.sqrt(dx * dy)
        x, y = grid_coordinates(pixel_m, origin_m, shape)
        r = np.hypot(x, y)
        # radial profile: a 1-D anti-aliased table (step px / 4) looked up with np.interp
        r_lo, r_hi = float(r.min()), float(r.max())
        step = px / 4.0  # table nodes k · step on a lattice fixed in r, so windows agree
        table_r = step * np.arange(max(int(r_lo / step) - 8, 0), int(r_hi / step) + 9)
        prof = np.full(table_r.shape, self.background)
        for r0, r1, val in self.bands_um:
            inside = ramp_coverage((table_r - r1 * 1e-6) / px) * ramp_coverage((r0 * 1e-6 - table_r) / px)
            prof += inside * (val - prof)
        outside = ramp_coverage((self.outer_radius_m - table_r) / px)
        prof += outside * (self.substrate - prof)
        if table_r.size < 32000:  # cv2.remap's coordinate limit; linear lookup on the uniform table
            mx = ((r - table_r[0]) / step).astype(np.float32)
            refl = cv2.remap(prof.astype(np.float32)[None, :], mx, np.zeros_like(mx), cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE)
        else:
            refl = np.interp(r, table_r, prof).astype(np.float32)
        # holes, each within its bounding box
        x_min, x_max, y_min, y_max = x[0, 0], x[0, -1], y[-1, 0], y[0, 0]
        for (ring, rad, count, val), phase in zip(self.holes_um, self._hole_phase):
            ring, rad = ring * 1e-6, rad * 1e-6
            for a in phase + 2 * np.pi * np.arange(count) / count:
                cx, cy = ring * math.cos(a), ring * math.sin(a)
                if cx + rad + px < x_min or cx - rad - px > x_max or cy + rad + px < y_min or cy - rad - px > y_max:
                    continue
                j0 = max(int(math.floor((cx - rad - x_min) / dx)) - 1, 0)
                j1 = min(int(math.ceil((cx + rad - x_min) / dx)) + 2, refl.shape[1])
                i0 = max(int(math.floor((y_max - cy - rad) / dy)) - 1, 0)
                i1 = min(int(math.ceil((y_max - cy + rad) / dy)) + 2, refl.shape[0])
                d = np.hypot(x[:, j0:j1] - cx, y[i0:i1, :] - cy)
                cov = ramp_coverage((d - rad) / px).astype(np.float32)
                sub = refl[i0:i1, j0:j1]
                sub += cov * (np.float32(val) - sub)
        tex = self.texture.evaluate(pixel_m, origin_m, shape)
        return textured(refl, tex, self.texture_contrast), None


class FileSerration(Scene):
    """Serrations of a file (the paper's Figure 6): triangular ridges for depth from defocus.

    Height ``h = height_m · tri(u / period_m)`` with ``u`` the part coordinate across
    the ridges (angle ``ridge_angle_rad`` from p_y), crests at ``u = k · period_m`` and
    valleys (h = 0) halfway; default one crest 220 µm tall through the part origin,
    flanks 300 µm wide (slope about 36°). The two flanks reflect differently (0.55,
    0.42) and carry a fine multiplicative texture (cells 1 µm .. 64 µm) so that focus
    is measurable at 100X (object pixel 0.875 µm).
    """

    name = "file_serration"

    def __init__(self, seed: int = 0, height_m: float = 220e-6, period_m: float = 600e-6,
                 ridge_angle_rad: float = 0.0, texture_contrast: float = 1.0):
        if not (height_m > 0):
            raise InputError(f"height_m = {height_m!r} is not allowed; it must be > 0 metres")
        if not (period_m > 0):
            raise InputError(f"period_m = {period_m!r} is not allowed; it must be > 0 metres")
        self.seed = seed
        self.height_m = float(height_m)
        self.period_m = float(period_m)
        self.ridge_angle_rad = float(ridge_angle_rad)
        self.texture_contrast = float(texture_contrast)
        self.texture = MultiscaleTexture(seed, 1.0e-6, 7, weights=np.full(7, 1.0 / math.sqrt(7 * OCTAVE_VAR)))

    has_height = True

    def height_at(self, x_m, y_m) -> np.ndarray:
        """Surface height (metres) at part points."""
        c, s = math.cos(self.ridge_angle_rad), math.sin(self.ridge_angle_rad)
        u = (np.asarray(x_m) * c + np.asarray(y_m) * s) / self.period_m
        frac = u - np.floor(u + 0.5)  # in [-0.5, 0.5), 0 at a crest
        return self.height_m * (1.0 - 2.0 * np.abs(frac))

    def cache_key(self):
        """The seed, ridge geometry and texture contrast."""
        return (self.seed, self.height_m, self.period_m, self.ridge_angle_rad, self.texture_contrast)

    def _raster(self, pixel_m, origin_m, shape):
        x, y = grid_coordinates(pixel_m, origin_m, shape)
        c, s = math.cos(self.ridge_angle_rad), math.sin(self.ridge_angle_rad)
        u = (x * c + y * s) / self.period_m
        frac = u - np.floor(u + 0.5)
        height = (self.height_m * (1.0 - 2.0 * np.abs(frac))).astype(np.float32)
        px = math.sqrt(pixel_m[0] * pixel_m[1]) / self.period_m
        # flank reflectances with an anti-aliased change at crests and valleys
        left = ramp_coverage(frac / px)  # 1 on the flank before the crest (frac < 0)
        side = (0.42 + (0.55 - 0.42) * left).astype(np.float32)
        tex = self.texture.evaluate(pixel_m, origin_m, shape)
        return textured(side, tex, self.texture_contrast), height


class UniformScene(Scene):
    """A flat part of one reflectance (for noise and photometry checks)."""

    name = "uniform"

    def __init__(self, reflectance: float = 0.5, height_m: float | None = None):
        if not (0.0 <= reflectance <= 1.0):
            raise InputError(f"reflectance = {reflectance!r} is not allowed; it must be in [0, 1]")
        self.reflectance = float(reflectance)
        self.height_m = None if height_m is None else float(height_m)
        self.has_height = height_m is not None

    def _raster(self, pixel_m, origin_m, shape):
        h = None if self.height_m is None else np.full(shape, self.height_m, np.float32)
        return np.full(shape, self.reflectance, np.float32), h


class FunctionScene(Scene):
    """A scene from callables ``reflectance(x_m, y_m, pixel_m)`` and optional ``height(x_m, y_m)``.

    ``x_m`` has shape (1, nx) and ``y_m`` (ny, 1) (broadcast them); ``pixel_m`` is the
    sample size (metres) for the callable's own anti-aliasing. Returns must broadcast
    to (ny, nx): reflectance in [0, 1], height in metres.
    """

    def __init__(self, reflectance: Callable, height: Callable | None = None, name: str = "function"):
        if not callable(reflectance):
            raise InputError(f"reflectance = {reflectance!r} is not allowed; it must be a callable")
        if height is not None and not callable(height):
            raise InputError(f"height = {height!r} is not allowed; it must be a callable or None")
        self._refl, self._height, self.name = reflectance, height, name
        self.has_height = height is not None

    def _raster(self, pixel_m, origin_m, shape):
        x, y = grid_coordinates(pixel_m, origin_m, shape)
        refl = self._refl(x, y, math.sqrt(pixel_m[0] * pixel_m[1]))
        h = None if self._height is None else self._height(x, y)
        return refl, h


class ImageScene(Scene):
    """A user's texture image (grey, [0, 1]) with its physical pixel size, centred on the part origin.

    Image pixel (column c, row r) is the part point ``((c - (W-1)/2) s_x, -(r - (H-1)/2) s_y)``.
    Outside the image the part has the image's mean reflectance and height 0.
    Sampling coarser than the image is prefiltered with a Gaussian (σ = sqrt(f² - 1)/2
    image pixels for a downsampling factor f) before bilinear interpolation.
    """

    def __init__(self, image: np.ndarray, pixel_size_m, height_m: np.ndarray | None = None, name: str = "image"):
        img = np.asarray(image, dtype=np.float32)
        if img.ndim != 2 or min(img.shape) < 2:
            raise InputError(f"image shape = {img.shape!r} is not allowed; it must be a 2-D grey image >= 2×2")
        if not np.all(np.isfinite(img)) or img.min() < 0 or img.max() > 1:
            raise InputError("image values are not allowed; reflectance must be finite and in [0, 1]")
        try:
            sx, sy = ((float(pixel_size_m),) * 2 if np.isscalar(pixel_size_m) else (float(v) for v in pixel_size_m))
        except (TypeError, ValueError):
            sx = sy = float("nan")
        if not (sx > 0 and sy > 0):
            raise InputError(f"pixel_size_m = {pixel_size_m!r} is not allowed; it must be > 0 metres "
                             "(one number or (s_x, s_y))")
        if height_m is not None:
            height_m = np.asarray(height_m, dtype=np.float32)
            if height_m.shape != img.shape:
                raise InputError(f"height map shape = {height_m.shape!r} is not allowed; it must equal the "
                                 f"image's shape {img.shape!r}")
        self.image, self.height_map, self.pixel_size_m, self.name = img, height_m, (sx, sy), name
        self.has_height = height_m is not None
        self.background = float(img.mean())
        self._prefiltered: dict = {}

    def _sample(self, arr, key, pixel_m, origin_m, shape, border_value):
        (dx, dy), (x0, y0), (ny, nx) = pixel_m, origin_m, shape
        sx, sy = self.pixel_size_m
        fx, fy = dx / sx, dy / sy
        ck = (key, round(fx, 6), round(fy, 6))
        if ck not in self._prefiltered:
            gx, gy = 0.5 * math.sqrt(max(fx * fx - 1, 0)), 0.5 * math.sqrt(max(fy * fy - 1, 0))
            self._prefiltered[ck] = arr if max(gx, gy) < 0.05 else cv2.GaussianBlur(
                arr, (0, 0), sigmaX=max(gx, 1e-3), sigmaY=max(gy, 1e-3), borderType=cv2.BORDER_REFLECT)
        src = self._prefiltered[ck]
        h, w = arr.shape
        # image column c = x / s_x + (W-1)/2 with x = x0 + j dx; row r = -y / s_y + (H-1)/2 with y = y0 - i dy
        m = np.array([[fx, 0.0, x0 / sx + (w - 1) / 2.0], [0.0, fy, -y0 / sy + (h - 1) / 2.0]])
        return cv2.warpAffine(src, m, (nx, ny), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=border_value)

    def _raster(self, pixel_m, origin_m, shape):
        refl = self._sample(self.image, "r", pixel_m, origin_m, shape, self.background)
        h = None if self.height_map is None else self._sample(self.height_map, "h", pixel_m, origin_m, shape, 0.0)
        return refl, h


# --------------------------------------------------------------------------- factories


def electrostatic_column(seed: int = 0) -> ElectrostaticColumn:
    """The paper's Figure 4 part: a miniature SEM electrostatic column (flat; see :class:`ElectrostaticColumn`)."""
    return ElectrostaticColumn(seed=seed)


def file_serration(seed: int = 0, height_m: float = 220e-6, period_m: float = 600e-6,
                   ridge_angle_rad: float = 0.0) -> FileSerration:
    """The paper's Figure 6 part: a file serration 220 µm tall (see :class:`FileSerration`)."""
    return FileSerration(seed=seed, height_m=height_m, period_m=period_m, ridge_angle_rad=ridge_angle_rad)


def uniform(reflectance: float = 0.5, height_m: float | None = None) -> UniformScene:
    """A flat part of one reflectance (optionally at a constant height, to exercise the height-map path)."""
    return UniformScene(reflectance, height_m)


def function_scene(reflectance: Callable, height: Callable | None = None, name: str = "function") -> FunctionScene:
    """A scene from callables (see :class:`FunctionScene`)."""
    return FunctionScene(reflectance, height, name)


def from_image(path, pixel_size_m, height_map_path=None, height_scale_m: float = 100e-6) -> ImageScene:
    """A user's texture from a PNG/TIFF file, with its physical pixel size (metres, scalar or (s_x, s_y)).

    The image is converted to grey and scaled to reflectance in [0, 1] by its
    dtype's full scale (255 for 8 bit, 65535 for 16 bit; float images must already
    be in [0, 1]). An optional height map (same size) is scaled the same way to
    [0, 1] and multiplied by ``height_scale_m`` (metres): full scale is that height.
    """
    img = to_unit_float(read_image(path))
    h = None
    if height_map_path is not None:
        if not (height_scale_m > 0):
            raise InputError(f"height_scale_m = {height_scale_m!r} is not allowed with a height map; it must be "
                             "> 0 metres")
        hm = to_unit_float(read_image(height_map_path))
        if hm.shape != img.shape:
            raise InputError(f"height map {height_map_path} has shape {hm.shape}; it must match the image "
                             f"{path} shape {img.shape}")
        h = hm * np.float32(height_scale_m)
    return ImageScene(img, pixel_size_m, h, name=Path(path).stem)
