"""The tracker's measurement error on a scenario's own frames: the noise the analysis' simulated loop carries.

The run's controller sees the features as the tracker measures them: the camera's read and shot noise
through each template's texture, and the sub-pixel bias of the interpolated match, which changes with
the feature's sub-pixel position. At a high magnification a pixel is about one encoder count, and a
measurement error of a hundredth of a pixel decides where a deadbanded loop comes to rest.

:func:`measured_noise_px` measures it with the run's own parts (:mod:`microservo.cosim.components`):
frame 0 rendered at the stage's start pose, the features selected as a run selects them (the step's
region), then ``frames`` frames rendered with the stage moved by seeded uniform offsets of up to one
pixel per axis and tracked from the true positions; the error ``e = x_measured - x_true`` over every
feature, frame and axis gives

    sigma = sqrt(mean(e^2))   (px),

the per-axis error of one feature's measurement, noise and sub-pixel bias together.
"""
from __future__ import annotations

import math

import numpy as np

from microservo.controllers.projection import part_from_pixels
from microservo.cosim import components
from microservo.cosim.loop.master import step_region
from microservo.cosim.loop.record import project_part_points_at_poses
from microservo.errors import InputError

#: Frames :func:`measured_noise_px` tracks, and the stream of its offsets (with ``run.seed``).
NOISE_FRAMES = 12
NOISE_STREAM = 0x7A


def measured_noise_px(scenario, frames: int = NOISE_FRAMES) -> float:
    """The tracker's per-axis measurement error of one feature (px, module docstring) on ``scenario``'s frames.

    Seeded by ``run.seed``; features not found (lost) are left out, NaN when every one is."""
    if int(frames) < 1:
        raise InputError(f"frames = {frames!r}: at least 1 frame is tracked")
    sc = scenario
    optics = components.build_optics(sc)
    scene = components.build_scene(sc)
    camera = components.build_camera(sc, optics, scene)
    tracker = components.build_tracker(sc)
    stage = components.build_stage(sc)
    try:
        pose0 = np.asarray(stage.state().x_true, dtype=float)
    finally:
        stage.close()
    ang = math.radians(sc.step.direction_deg)
    step = sc.step.px * np.array([math.cos(ang), math.sin(ang)])
    frame0 = camera.render(pose0, 0)
    x0 = tracker.select(frame0, points=sc.features.points_px or None, n=sc.features.count,
                        region=step_region(step, optics.image_size))
    part = part_from_pixels(x0, pose0, optics.magnification, optics.pixel_pitch_m, optics.image_size, **optics.mount)
    rng = np.random.default_rng([sc.run.seed, NOISE_STREAM])
    errors = []
    for k in range(1, int(frames) + 1):
        pose = pose0.copy()
        pose[:2] += rng.uniform(-1.0, 1.0, 2) * np.asarray(optics.object_pixel_m, dtype=float)
        truth = project_part_points_at_poses(part, pose[None], optics)[0]
        frame = camera.render(pose, k, rois=tracker.windows(truth))
        res = tracker.track(frame, predicted=truth)
        keep = ~np.asarray(res.lost, dtype=bool)
        errors.append((res.positions - truth)[keep])
    e = np.concatenate(errors) if errors else np.empty((0, 2))
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")
