"""The two bodies of a microassembly scene and the frame they make together.

The **target** lies on the stage: the scenario's ``[scene]``, its surface at the stage's Z. The
**part** is held by the manipulator: a square chip ``part.size_um`` wide with a texture of its own
(:class:`Chip`), its lower face at the manipulator's Z while it is held. The microscope is fixed
(eye-to-hand): both bodies move under it.

A frame is composed per pixel (:class:`TwoBodyImager`)::

    grey = (1 - a) g_target + a g_part,        then the camera's noise and quantization,

``g_b`` the noise-free grey level of body ``b`` alone, rendered by a camera of its own at its own
pose and defocus (its surface height against the focal plane, eq. 19's blur), and ``a`` the part's
coverage: its footprint rendered through the part's camera (the edge blurred at the part's defocus).
The part hides the target where it lies over it; light reflected between them is not modelled.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from microservo.controllers.projection import part_from_pixels, project_part_points
from microservo.cosim.microscope.camera import Camera
from microservo.cosim.microscope.optics import Optics
from microservo.cosim.microscope.scene import (
    OCTAVE_VAR,
    MultiscaleTexture,
    Scene,
    grid_coordinates,
    ramp_coverage,
    textured,
)


class Chip(Scene):
    """A square chip of side ``size_m`` centred at the part origin: a bright face (reflectance ``base``)
    carrying a multi-scale texture (cells from 0.4 µm, so that 16-px templates find texture at every
    catalog objective), reflectance 0 outside (the coverage scene hides it there)."""

    name = "chip"

    def __init__(self, size_m: float, seed: int = 0, base: float = 0.7, texture_contrast: float = 1.0):
        self.size_m, self.seed, self.base = float(size_m), int(seed), float(base)
        self.texture_contrast = float(texture_contrast)
        n = max(1, int(math.ceil(math.log2(max(self.size_m, 1e-6) / 0.4e-6))))
        w = 2.0 ** (-0.25 * np.arange(n))
        self.texture = MultiscaleTexture(self.seed, 0.4e-6, n, weights=w / np.sqrt((w * w).sum() * OCTAVE_VAR))

    def cache_key(self):
        return (self.size_m, self.seed, self.base, self.texture_contrast)

    def _raster(self, pixel_m, origin_m, shape):
        tex = self.texture.evaluate(pixel_m, origin_m, shape)
        refl = textured(np.full(shape, self.base, np.float32), tex, self.texture_contrast)
        return refl * footprint(self.size_m, pixel_m, origin_m, shape), None


class ChipCoverage(Scene):
    """The chip's footprint as a reflectance: 1 on the chip, 0 beside it, edges anti-aliased."""

    name = "chip_coverage"

    def __init__(self, size_m: float):
        self.size_m = float(size_m)

    def cache_key(self):
        return (self.size_m,)

    def _raster(self, pixel_m, origin_m, shape):
        return footprint(self.size_m, pixel_m, origin_m, shape), None


class Uncached(Scene):
    """A scene seen through a zoom: rasterized anew at each magnification, kept neither in this process nor on
    disk (a zoom's settings are each seen for a few frames)."""

    def __init__(self, inner: Scene):
        self.inner = inner
        self.name, self.has_height = inner.name, inner.has_height

    def _raster(self, pixel_m, origin_m, shape):
        return self.inner._raster(pixel_m, origin_m, shape)


def footprint(size_m: float, pixel_m, origin_m, shape) -> np.ndarray:
    """Coverage (float32, 0..1) of the square ``|x|, |y| <= size_m / 2`` on a raster grid."""
    x, y = grid_coordinates(pixel_m, origin_m, shape)
    px = math.sqrt(pixel_m[0] * pixel_m[1])
    half = size_m / 2.0
    cx = ramp_coverage((np.abs(x) - half) / px)
    cy = ramp_coverage((np.abs(y) - half) / px)
    return (cy * cx).astype(np.float32)


@dataclasses.dataclass
class BodyPoses:
    """Where the bodies are for one frame, in the world frame of the fixed microscope (metres).

    ``target`` and ``part`` are (X, Y, Z): the origin of each body's own coordinates and the height of
    its imaged surface; ``focal_z_m`` the height in focus; ``axis_m`` (x, y) the optical axis' offset
    (an objective's parcentric error)."""

    target: np.ndarray
    part: np.ndarray
    focal_z_m: float
    axis_m: tuple = (0.0, 0.0)


def image_map(optics: Optics) -> np.ndarray:
    """J (2x2, px/m): how a body's displacement in the object plane moves its image (eqs. 5-6, the camera's
    mount included); the same for either body and any pose without rotation."""
    pts = np.array([[0.0, 0.0], [1e-6, 0.0], [0.0, 1e-6]])
    px = project_part_points(pts, (0.0, 0.0, 0.0, 0.0), optics.magnification, optics.pixel_pitch_m, optics.image_size,
                             **optics.mount)[0]
    return np.column_stack([px[1] - px[0], px[2] - px[0]]) / 1e-6


def render_pose(body_xyz, focal_z_m: float, axis_m) -> np.ndarray:
    """The camera pose that images a body at ``body_xyz`` (module docstring): moved against the optical
    axis' offset, its Z its surface against the focal plane (the camera's ``focus_z_m`` is 0)."""
    x, y, z = (float(v) for v in body_xyz)
    return np.array([x - axis_m[0], y - axis_m[1], z - focal_z_m, 0.0])


class TwoBodyImager:
    """The frames of the target and the part under one objective (module docstring).

    ``camera_kwargs`` are :class:`~microservo.cosim.microscope.camera.Camera`'s noise and depth settings
    (the scenario's camera); the three cameras share the seed, so frame ``k``'s noise is the one
    camera's frame ``k`` draws."""

    def __init__(self, optics: Optics, target: Scene, chip: Scene, *, seed: int, camera_kwargs: dict):
        self.optics = optics
        self.target_camera = Camera(optics, target, seed=seed, **camera_kwargs)
        self.part_camera = Camera(optics, chip, seed=seed, **camera_kwargs)
        size = chip.inner.size_m if isinstance(chip, Uncached) else chip.size_m
        self.coverage_camera = Camera(optics, ChipCoverage(size), seed=seed, read_noise_grey=0.0,
                                      full_well_e=None, white_grey=1.0, black_level_grey=0.0,
                                      bit_depth=camera_kwargs.get("bit_depth", 8), psf=camera_kwargs.get("psf", "gaussian"))

    def body_grey(self, which: str, poses: BodyPoses) -> np.ndarray:
        """The noise-free grey levels (float32, (H, W)) of one body alone: what the controller's appearance
        model of it predicts, and one term of the frame."""
        cam = self.target_camera if which == "target" else self.part_camera
        xyz = poses.target if which == "target" else poses.part
        return cam.expected_grey(render_pose(xyz, poses.focal_z_m, poses.axis_m))

    def coverage(self, poses: BodyPoses) -> np.ndarray:
        """The part's coverage ``a`` (float32, (H, W), 0..1)."""
        return self.coverage_camera.expected_grey(render_pose(poses.part, poses.focal_z_m, poses.axis_m))

    def render(self, poses: BodyPoses, frame_index: int) -> np.ndarray:
        """Frame ``frame_index`` of the two bodies at ``poses``: quantized, with the camera's noise."""
        a = self.coverage(poses)
        grey = self.body_grey("target", poses)
        grey += a * (self.body_grey("part", poses) - grey)
        return self.target_camera.add_noise(grey, frame_index)

    def to_pixels(self, points_m, body_xyz, poses: BodyPoses) -> np.ndarray:
        """Pixels (N, 2) of body-local points (N, 2) of a body at ``body_xyz`` (eqs. 5-6)."""
        o = self.optics
        pose = render_pose(body_xyz, poses.focal_z_m, poses.axis_m)
        return project_part_points(np.asarray(points_m, float).reshape(-1, 2), pose, o.magnification, o.pixel_pitch_m, o.image_size, **o.mount)[0]

    def to_body(self, pixels, body_xyz, poses: BodyPoses) -> np.ndarray:
        """Body-local points (N, 2) seen at ``pixels`` (N, 2) of a body at ``body_xyz`` (inverse of :meth:`to_pixels`)."""
        o = self.optics
        pose = render_pose(body_xyz, poses.focal_z_m, poses.axis_m)
        return part_from_pixels(np.asarray(pixels, float).reshape(-1, 2), pose, o.magnification, o.pixel_pitch_m,
                                o.image_size, **o.mount)
