"""Focal stacks: acquisition in co-simulation, and a synthetic stack for tests.

:func:`acquire_focal_stack` drives the stage FMU's Z axis with its position-move
command (mode 1) to each requested z, waits until the move has settled, renders a
frame with the camera at the stage's *true* pose and records the *encoder* z of
that frame (what a real system knows) beside the true z (what the simulation knows).

:func:`synthetic_focal_stack` makes a stack without camera or stage: seeded texture
blurred by a Gaussian whose width grows with the distance from focus.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from cosim.focus import StackInputError

#: Axis order of the stage FMU's per-axis arrays.
AXIS_X, AXIS_Y, AXIS_Z, AXIS_THETA = 0, 1, 2, 3


@dataclass(frozen=True)
class FocalStack:
    """Frames of one focal stack with the stage z of each.

    Attributes
    ----------
    frames : ndarray (K, H, W)
        Grey images (uint8 from the camera).
    z_encoder_m : ndarray (K,)
        Stage Z read by the encoder when each frame was taken, metres.
    z_true_m : ndarray (K,)
        True stage Z at each frame, metres.
    seed : int or None
        Seed of the camera noise (or of the synthetic stack).
    settle_time_s : ndarray (K,)
        Simulated time spent moving and settling before each frame, seconds.
    meta : dict
        Free-form record (objective, tolerances, ...).
    """

    frames: np.ndarray
    z_encoder_m: np.ndarray
    z_true_m: np.ndarray
    seed: int | None = None
    settle_time_s: np.ndarray | None = None
    meta: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- synthetic

def seeded_texture(shape_hw, seed: int, *, mean_grey: float = 128.0, contrast_grey: float = 40.0,
                   corr_px: float = 1.0) -> np.ndarray:
    """Seeded random texture (float32 grey levels): white noise smoothed by a Gaussian of
    ``corr_px`` pixels, scaled to standard deviation ``contrast_grey`` around ``mean_grey``."""
    rng = np.random.default_rng(seed)
    t = rng.standard_normal(tuple(shape_hw)).astype(np.float32)
    if corr_px > 0:
        t = cv2.GaussianBlur(t, (0, 0), corr_px)
    t = (t - t.mean()) / max(float(t.std()), 1e-12)
    return (mean_grey + contrast_grey * t).astype(np.float32)


def defocus_sigma_px(dz_m, *, blur_px_per_m: float, sigma0_px: float = 0.5):
    """Gaussian blur of the synthetic model: ``sigma = sqrt(sigma0^2 + (kappa dz)^2)`` pixels,
    ``kappa = blur_px_per_m`` (pixels of blur per metre of defocus)."""
    return np.sqrt(sigma0_px ** 2 + (blur_px_per_m * np.asarray(dz_m, float)) ** 2)


def synthetic_focal_stack(depth_true_m, z_positions_m, *, seed: int = 0, blur_px_per_m: float = 1.67e5,
                          sigma0_px: float = 0.56, noise_grey: float = 2.0, texture=None,
                          n_levels: int = 48) -> FocalStack:
    """A focal stack of seeded texture whose in-focus stage z is ``depth_true_m`` per pixel.

    Frame k at stage z_k shows each pixel blurred by a Gaussian of
    :func:`defocus_sigma_px` ``(z_k - depth_true)``. A per-pixel blur is made by blurring the
    whole frame at ``n_levels`` sigmas (log-spaced) and interpolating linearly between
    the two nearest levels per pixel. Read noise: Gaussian, ``noise_grey`` standard
    deviation, from ``default_rng(seed + 1)``; the texture from ``default_rng(seed)``.
    Frames are rounded and clipped to uint8. The default blur matches
    :mod:`cosim.camera` at 100X: ``kappa = tan(asin NA) / 2 / p_obj`` = 1.67e5 px/m
    (NA 0.28, 0.875 µm object pixel) and ``sigma0`` = the diffraction PSF and the
    pixel box in quadrature, 0.56 px.
    """
    d = np.asarray(depth_true_m, float)
    z = np.asarray(z_positions_m, float).ravel()
    if d.ndim != 2:
        raise StackInputError(f"depth_true_m: shape {d.shape} is not a 2-D map")
    tex = seeded_texture(d.shape, seed) if texture is None else np.asarray(texture, np.float32)
    if tex.shape != d.shape:
        raise StackInputError(f"texture: shape {tex.shape} differs from depth_true_m's {d.shape}")
    sig = defocus_sigma_px(z[:, None, None] - d[None], blur_px_per_m=blur_px_per_m, sigma0_px=sigma0_px)
    levels = np.geomspace(max(sigma0_px, 0.05), max(float(sig.max()), sigma0_px * 1.01), n_levels)
    blurred = np.stack([cv2.GaussianBlur(tex, (0, 0), s, borderType=cv2.BORDER_REFLECT_101) for s in levels])
    rng = np.random.default_rng(seed + 1)
    frames = np.empty((z.size,) + d.shape, np.uint8)
    logl = np.log(levels)
    for k in range(z.size):
        pos = np.interp(np.log(sig[k]), logl, np.arange(n_levels, dtype=float))
        lo = np.floor(pos).astype(int)
        hi = np.minimum(lo + 1, n_levels - 1)
        a = (pos - lo).astype(np.float32)
        img = (np.take_along_axis(blurred, lo[None], 0)[0] * (1 - a)
               + np.take_along_axis(blurred, hi[None], 0)[0] * a)
        if noise_grey > 0:
            img = img + rng.normal(0.0, noise_grey, img.shape).astype(np.float32)
        frames[k] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return FocalStack(frames=frames, z_encoder_m=z.copy(), z_true_m=z.copy(), seed=seed,
                      meta={"synthetic": True, "blur_px_per_m": blur_px_per_m, "sigma0_px": sigma0_px,
                            "noise_grey": noise_grey})
