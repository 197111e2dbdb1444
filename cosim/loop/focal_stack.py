"""Focal stacks: acquisition in co-simulation, and a synthetic stack for tests.

:func:`acquire_focal_stack` moves the stage's Z axis to each requested z with a position
move, waits until the move has settled, renders a
frame with the camera at the stage's *true* pose and records the *encoder* z of
that frame (what a real system knows) beside the true z (what the simulation knows).

:func:`synthetic_focal_stack` makes a stack without camera or stage: seeded texture
blurred by a Gaussian whose width grows with the distance from focus.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from microservo.cosim.loop.moves import move_and_settle
from microservo.cosim.vision.depth import check_z_positions, uniform_z_positions
from microservo.errors import InputError
from microservo.fmus.axes import AXIS_INDEX

AXIS_Z = AXIS_INDEX["z"]


@dataclass(frozen=True)
class FocalStack:
    """Frames of one focal stack with the stage z of each.

    Attributes
    ----------
    frames : ndarray (K, H, W)
        Grey images (from the camera: uint8 at 8 bits, uint16 at 10 to 16).
    z_encoder_m : ndarray (K,)
        Stage Z read by the encoder when each frame was taken, metres.
    z_true_m : ndarray (K,)
        True stage Z at each frame, metres.
    seed : int or None
        Seed of the camera noise (or of the synthetic stack).
    settle_time_s : ndarray (K,)
        Simulated time spent moving and settling before each frame, seconds.
    poses_true : ndarray (K, 4)
        True stage pose (X, Y, Z, theta) at which each frame was rendered (m, rad).
    meta : dict
        Free-form record (objective, tolerances, ...).
    """

    frames: np.ndarray
    z_encoder_m: np.ndarray
    z_true_m: np.ndarray
    seed: int | None = None
    settle_time_s: np.ndarray | None = None
    poses_true: np.ndarray | None = None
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
    :mod:`microservo.cosim.microscope.camera` at 100X: ``kappa = tan(asin NA) / 2 / p_obj`` = 1.67e5 px/m
    (NA 0.28, 0.875 µm object pixel) and ``sigma0`` = the diffraction PSF and the
    pixel box in quadrature, 0.56 px.
    """
    d = np.asarray(depth_true_m, float)
    z = np.asarray(z_positions_m, float).ravel()
    if d.ndim != 2:
        raise InputError(f"depth_true_m: shape {d.shape} is not a 2-D map")
    tex = seeded_texture(d.shape, seed) if texture is None else np.asarray(texture, np.float32)
    if tex.shape != d.shape:
        raise InputError(f"texture: shape {tex.shape} differs from depth_true_m's {d.shape}")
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


# --------------------------------------------------------------------------- acquisition


def default_z_positions(optics, n_frames: int = 30, *, z_start_m: float = 0.0, step_m: float | None = None) -> np.ndarray:
    """``z_start + k step`` for k = 0..n-1, the step defaulting to the objective's depth of
    field Δ (eq. 19; 8.6 µm at 100X)."""
    if isinstance(n_frames, bool) or int(n_frames) != n_frames or n_frames < 3:
        raise InputError(f"n_frames={n_frames!r}: a focal stack needs an integer >= 3 frames")
    step = float(optics.depth_of_field_m) if step_m is None else step_m
    return uniform_z_positions(int(n_frames), step, float(z_start_m))


def acquire_focal_stack(stage, camera, z_positions_m=None, *, n_frames: int = 30, step_m: float | None = None,
                        z_start_m: float | None = None, settle_tol_m: float = 0.25e-6, poll_s: float = 1e-3,
                        settle_polls: int = 3, timeout_s: float = 2.0, frame_index_start: int = 0) -> FocalStack:
    """Acquire a focal stack in co-simulation.

    For each z (in order): move the stage's Z axis there with a position move
    (:func:`microservo.cosim.loop.moves.move_and_settle`), render a frame with ``camera`` at the
    stage's **true** pose ``x_true`` (X, Y, Z, THETA) and record the **encoder** z
    ``x_enc[Z]`` (and the true z) of that frame.

    Parameters
    ----------
    stage : microservo.fmus.interface.Stage
        A stage whose Z axis takes position targets.
    camera : microservo.cosim.microscope.camera.Camera
        ``render(pose, frame_index) -> (H, W)`` grey frame; its ``optics`` sets the default step.
    z_positions_m : array, optional
        Stage z of each frame, metres, strictly increasing. Default: ``n_frames``
        positions from ``z_start_m`` (default: the current encoder z) in steps of
        ``step_m`` (default: the depth of field Δ of ``camera.optics``).
    settle_tol_m, poll_s, settle_polls, timeout_s
        Settling criterion (see :func:`microservo.cosim.loop.moves.move_and_settle`); 0.25 µm is two counts
        of the default Z encoder (8000 counts/mm) and 3 % of Δ at 100X.
    frame_index_start : int
        Frame index of the first frame (fixes the camera noise with its seed).

    Returns
    -------
    FocalStack
        ``frames`` (K, H, W) of the camera's dtype, ``z_encoder_m``, ``z_true_m``, ``seed`` (the camera's),
        ``settle_time_s`` per frame and ``meta`` (step, tolerance, objective).
    """
    if z_positions_m is None:
        start = float(stage.state().x_enc[AXIS_Z]) if z_start_m is None else float(z_start_m)
        z = default_z_positions(camera.optics, n_frames, z_start_m=start, step_m=step_m)
    else:
        z = np.asarray(z_positions_m, dtype=float).ravel()
        if z.size < 3:
            raise InputError(f"z_positions_m: has {z.size} positions; a focal stack needs at least 3")
        z = check_z_positions(z, z.size, name="z_positions_m")
    if not (settle_tol_m > 0 and poll_s > 0 and timeout_s > 0 and settle_polls >= 1):
        raise InputError(f"settling: settle_tol_m={settle_tol_m!r}, poll_s={poll_s!r}, timeout_s={timeout_s!r} "
                              f"must be > 0 and settle_polls={settle_polls!r} >= 1")
    frames, z_enc, z_true, t_settle, poses = [], [], [], [], []
    for k, zk in enumerate(z):
        state, elapsed = move_and_settle(stage, {"z": zk}, settle_tol_m=settle_tol_m, poll_s=poll_s,
                                         settle_polls=settle_polls, timeout_s=timeout_s)
        pose = tuple(float(v) for v in state.x_true)
        frames.append(camera.render(pose, frame_index_start + k))
        z_enc.append(float(state.x_enc[AXIS_Z]))
        z_true.append(float(state.x_true[AXIS_Z]))
        t_settle.append(elapsed)
        poses.append(pose)
    optics = getattr(camera, "optics", None)
    return FocalStack(
        frames=np.stack(frames), z_encoder_m=np.array(z_enc), z_true_m=np.array(z_true),
        seed=getattr(camera, "seed", None), settle_time_s=np.array(t_settle), poses_true=np.array(poses),
        meta={"z_requested_m": z.tolist(), "settle_tol_m": settle_tol_m, "poll_s": poll_s,
              "settle_polls": settle_polls, "frame_index_start": frame_index_start,
              "objective": getattr(optics, "name", None),
              "step_m": float(np.median(np.diff(z)))})
