"""Natural textures for the vision benchmarks, split into a tuned part and a held-out part.

The images ship with scikit-image (``skimage.data``; no download). The split was fixed
before any tracker or depth-map setting was chosen: settings were only ever tried on
``TUNED``; ``HELD_OUT`` is measured and reported, never tuned on.

* ``TUNED``: brick (regular masonry), camera (a photograph: large flat areas and edges),
  moon (soft craters).
* ``HELD_OUT``: grass (fine directional strands), gravel (granular), rocket (a
  photograph: sky, a gantry), astronaut (a photograph, grey), coffee (a photograph,
  grey), immunohistochemistry (a stained tissue section, grey).

Frames (:func:`shifted_frames`) are rendered in the Fourier domain at the 100X objective:
the texture, one texture pixel per object pixel (0.875 µm), extended by mirroring to a
periodic image, multiplied by the optics' transfer (the in-focus Gaussian PSF of
:func:`microservo.cosim.microscope.optics.defocus_sigma` with the pixel box as a Gaussian, or the
pupil OTF of :mod:`microservo.cosim.microscope.psf` times the box's sinc) and by the phase of
a known sub-pixel shift, then lit (grey = black + white x reflectance, the camera's 8-bit
levels, times a lamp gain plus an offset and a slow gradient), given σ = 2 grey levels of
noise and rounded to 8 bits.
"""
from __future__ import annotations

import numpy as np

from microservo.cosim.microscope import psf as pupil
from microservo.cosim.microscope.camera import BLACK_LEVEL_GREY_8BIT, PIXEL_BOX_SIGMA_PX, WHITE_GREY_8BIT
from microservo.cosim.microscope.optics import defocus_sigma, objective

TUNED = ("brick", "camera", "moon")
HELD_OUT = ("grass", "gravel", "rocket", "astronaut", "coffee", "immunohistochemistry")
PART = {**{n: "tuned" for n in TUNED}, **{n: "held-out" for n in HELD_OUT}}


def texture(name: str, size: int = 384) -> np.ndarray:
    """The ``size x size`` centre of scikit-image's ``name`` image as reflectance in [0, 1] (grey)."""
    import skimage.data

    img = getattr(skimage.data, name)()
    if img.ndim == 3:
        img = img[..., :3].astype(float) @ np.array([0.299, 0.587, 0.114])
    img = np.asarray(img, float) / 255.0
    h, w = img.shape
    s = min(size, h, w)
    r0, c0 = (h - s) // 2, (w - s) // 2
    return img[r0:r0 + s, c0:c0 + s]


def transfer(shape, psf: str, dz_m: float = 0.0, name: str = "100X") -> np.ndarray:
    """The optics' transfer on the DFT grid of ``shape`` (pixels of the objective ``name``)."""
    o = objective(name)
    p = o.object_pixel_m[0]
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.fftfreq(shape[1])[None, :]
    if psf == "gaussian":
        s_px = np.hypot(float(defocus_sigma(dz_m, o.wavelength_m, o.numerical_aperture)) / p, PIXEL_BOX_SIGMA_PX)
        return np.exp(-2 * np.pi ** 2 * s_px ** 2 * (fx ** 2 + fy ** 2))
    h = pupil.otf(fx / p, fy / p, dz_m, o.wavelength_m, o.numerical_aperture)
    return h * np.sinc(fx) * np.sinc(fy)


class Renderer:
    """Frames of one texture under one PSF: :meth:`frame` shifts, lights and adds noise."""

    def __init__(self, name: str, psf: str, seed: int, size: int = 384):
        refl = texture(name, size)
        big = np.block([[refl, refl[:, ::-1]], [refl[::-1], refl[::-1, ::-1]]])  # periodic and continuous
        self.size = refl.shape[0]
        self.spec = np.fft.fft2(big) * transfer(big.shape, psf)
        self.fy = np.fft.fftfreq(big.shape[0])[:, None]
        self.fx = np.fft.fftfreq(big.shape[1])[None, :]
        self.rng = np.random.default_rng(seed)
        self.name, self.psf = name, psf
        self.centre = (self.size - 1) / 2.0
        self._band = None

    def clean(self, shift_px=(0.0, 0.0)) -> np.ndarray:
        """Reflectance moved by ``shift_px`` = (d_col, d_row), noise-free (size x size), float."""
        ph = np.exp(-2j * np.pi * (self.fx * shift_px[0] + self.fy * shift_px[1]))
        # the original quarter of the mirrored image: its neighbours across every edge are its mirror images
        return np.real(np.fft.ifft2(self.spec * ph))[:self.size, :self.size]

    def warped(self, angle_rad: float, scale: float, shift_px=(0.0, 0.0)) -> np.ndarray:
        """Reflectance turned by ``angle_rad`` (from +column towards +row) and scaled by ``scale`` about the
        frame centre :attr:`centre`, then moved by ``shift_px``: frame point ``x`` shows texture point
        ``c + R^-1 (x - c - t) / s`` (a quintic spline of the band-limited texture, noise-free)."""
        from scipy.ndimage import map_coordinates

        if self._band is None:
            self._band = np.real(np.fft.ifft2(self.spec))
        n = self.size
        c = self.centre
        yy, xx = np.mgrid[0:n, 0:n].astype(float)
        dx, dy = xx - c - shift_px[0], yy - c - shift_px[1]
        cs, sn = np.cos(angle_rad), np.sin(angle_rad)
        u = (cs * dx + sn * dy) / scale + c
        v = (-sn * dx + cs * dy) / scale + c
        return map_coordinates(self._band, [v, u], order=5, mode="grid-wrap")

    def truth(self, points, angle_rad: float = 0.0, scale: float = 1.0, shift_px=(0.0, 0.0)) -> np.ndarray:
        """Where frame-0 points (N, 2) lie in the frame of :meth:`warped` (px)."""
        p = np.asarray(points, float) - self.centre
        cs, sn = np.cos(angle_rad), np.sin(angle_rad)
        return self.centre + np.asarray(shift_px) + scale * np.column_stack((cs * p[:, 0] - sn * p[:, 1],
                                                                             sn * p[:, 0] + cs * p[:, 1]))

    def frame(self, shift_px=(0.0, 0.0), gain: float = 1.0, offset: float = 0.0, gradient=(0.0, 0.0),
              sigma: float = 2.0, occlude=None, reflectance=None) -> np.ndarray:
        """An 8-bit frame: ``gain (black + white r) + offset + gx x' + gy y'`` (x', y' in frame widths from the
        centre), noise σ, rounded; ``occlude`` = (x0, y0, w, h) pasted flat grey. ``reflectance``: use this
        image (e.g. from :meth:`warped`) instead of the shifted texture."""
        r = self.clean(shift_px) if reflectance is None else reflectance
        g = BLACK_LEVEL_GREY_8BIT + WHITE_GREY_8BIT * r
        n = self.size
        yy, xx = np.mgrid[0:n, 0:n] / n - 0.5
        g = gain * g + offset + gradient[0] * xx + gradient[1] * yy
        if occlude is not None:
            x0, y0, w, h = occlude
            g[y0:y0 + h, x0:x0 + w] = float(np.mean(g))
        g = g + self.rng.normal(0.0, sigma, g.shape)
        return np.clip(np.round(g), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- focal stacks

#: Peak-to-valley height of the stacks' smooth surfaces, m; and their correlation length, px.
SURFACE_RANGE_M = 40e-6
SURFACE_CORR_PX = 60.0


def surface(shape, seed: int) -> np.ndarray:
    """A smooth seeded surface (metres, 0 .. :data:`SURFACE_RANGE_M`): Gaussian-filtered noise, stretched."""
    import cv2

    rng = np.random.default_rng([seed, 0x5EED])
    h = cv2.GaussianBlur(rng.normal(size=shape), (0, 0), SURFACE_CORR_PX / 2.0, borderType=cv2.BORDER_REFLECT)
    h = (h - h.min()) / (h.max() - h.min())
    return (SURFACE_RANGE_M * h).astype(np.float32)


def focal_stack(name: str, psf: str, seed: int, *, size: int = 384, n_frames: int = 16, offset_dof: float = 0.0,
                bit_depth: int = 8, z_list_m=None):
    """A focal stack of texture ``name`` on the surface :func:`surface` at 100X.

    The camera (``psf``, read noise σ = 2 grey levels of 8 bits, no shot noise) looks at the
    texture (one texture pixel per object pixel) on the surface, frames of ``size x size``
    pixels. The stack runs in steps of Δ from 3 Δ below the lowest surface point's focus,
    shifted by ``offset_dof`` Δ, or at the stage z of ``z_list_m``. Returns ``(frames, z_m,
    truth_m, textured_clean, optics)``: the stage z of best focus per pixel, and the in-focus
    noise-free image (for the definition of textured pixels).
    """
    import dataclasses

    from microservo.cosim.microscope.camera import Camera
    from microservo.cosim.microscope.scene import ImageScene

    o = dataclasses.replace(objective("100X"), image_size=(size, size))
    refl = texture(name, 512)
    hgt = surface(refl.shape, seed)
    sc = ImageScene(refl, o.object_pixel_m[0], height_m=hgt, name=name)
    flat = ImageScene(refl, o.object_pixel_m[0], name=name)
    scale = float(2 ** (bit_depth - 8))
    cam = Camera(o, sc, seed=seed, read_noise_grey=2.0 * scale, full_well_e=None, bit_depth=bit_depth, psf=psf)
    clean = Camera(o, flat, seed=seed, read_noise_grey=0.0, full_well_e=None, bit_depth=bit_depth,
                   psf=psf).expected_grey((0.0, 0.0, 0.0, 0.0))
    from microservo.cosim.experiments.dfd import truth_stage_z

    truth = truth_stage_z(o, sc, (0.0, 0.0, 0.0, 0.0))
    delta = o.depth_of_field_m
    if z_list_m is None:
        z_list_m = float(truth.min()) - 3 * delta + (np.arange(n_frames) + offset_dof) * delta
    z = np.asarray(z_list_m, float)
    frames = np.stack([cam.render((0.0, 0.0, float(zk), 0.0), k) for k, zk in enumerate(z)])
    return frames, z, truth, clean, o
