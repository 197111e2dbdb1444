"""Microscope projection: part -> task frame {T} -> camera frame {C} -> sensor pixels.

This is the one projection that the camera model (microservo.cosim.microscope.camera) renders with and
that the image Jacobian (microservo.controllers.jacobian) is the derivative of.

Frames and sign conventions (SI units: metres, radians)
-------------------------------------------------------
* Part frame: coordinates of a point fixed to the part on the stage chuck,
  ``p = (p_x, p_y, p_z)``; ``p_z`` is the surface height.
* Task frame {T}: the probe station's stage frame. X_T, Y_T horizontal, Z_T up
  (towards the objective). The stage pose ``(X, Y, Z, theta)`` carries the part:
  ``P_T = R_z(theta) p + (X, Y, Z)``, theta counter-clockwise seen from above.
* Camera frame {C}: origin on the optical axis in the focal plane (the plane in
  focus when the stage Z equals ``focus_z_m``), X_C along image columns (right),
  Y_C along image rows (down), Z_C along the optical axis away from the camera
  (into the part). {C} is {T} turned by pi about X_T:
  ``X_C = X_T``, ``Y_C = -Y_T``, ``Z_C = -(Z_T - focus_z_m)``.
  A point above the focal plane (towards the objective) has Z_C < 0.
* Sensor: eqs. (5), (6) ``x_s = m X_C / s_x``, ``y_s = m Y_C / s_y`` in pixels
  from the image centre; pixel coordinates ``col = c_x + x_s``, ``row = c_y + y_s``
  with ``(c_x, c_y) = ((W - 1)/2, (H - 1)/2)`` so that (0, 0) is the centre of the
  top-left pixel. The microscope projection is a scaled orthographic one: motion
  along Z_C does not move a feature (depth must come from focus).
"""
from __future__ import annotations

import numpy as np


def magnification(tube_length_m: float, eyepiece_image_distance_m: float,
                  objective_focal_m: float, eyepiece_focal_m: float) -> float:
    """Total linear magnification, eq. (4): ``m = g c / (f_o' f_e')`` (dimensionless)."""
    return tube_length_m * eyepiece_image_distance_m / (objective_focal_m * eyepiece_focal_m)


def task_from_part(points_part_m, pose) -> np.ndarray:
    """Task-frame coordinates of part points for stage pose ``(X, Y, Z, theta)``.

    ``P_T = R_z(theta) p + (X, Y, Z)``; ``points_part_m`` has shape (N, 2) or (N, 3)
    (a missing p_z is 0). Returns shape (N, 3), metres.
    """
    p = np.atleast_2d(np.asarray(points_part_m, dtype=float))
    x, y, z, theta = (float(v) for v in pose)
    c, s = np.cos(theta), np.sin(theta)
    pz = p[:, 2] if p.shape[1] > 2 else np.zeros(len(p))
    return np.column_stack((c * p[:, 0] - s * p[:, 1] + x, s * p[:, 0] + c * p[:, 1] + y, pz + z))


def camera_from_task(points_task_m, focus_z_m: float = 0.0) -> np.ndarray:
    """Camera-frame coordinates of task-frame points: ``(X_T, -Y_T, -(Z_T - focus_z))``, metres."""
    p = np.atleast_2d(np.asarray(points_task_m, dtype=float))
    return np.column_stack((p[:, 0], -p[:, 1], -(p[:, 2] - focus_z_m)))


def sensor_from_camera(points_camera_m, magnification: float, pixel_pitch_m) -> np.ndarray:
    """Eqs. (5), (6): sensor coordinates ``(x_s, y_s) = (m X_C / s_x, m Y_C / s_y)`` in pixels
    from the image centre. ``pixel_pitch_m`` is ``(s_x, s_y)`` in metres. Shape (N, 2)."""
    p = np.atleast_2d(np.asarray(points_camera_m, dtype=float))
    sx, sy = pixel_pitch_m
    return np.column_stack((magnification * p[:, 0] / sx, magnification * p[:, 1] / sy))


def image_centre_px(image_size) -> tuple[float, float]:
    """Pixel coordinates of the optical axis for an image ``(width, height)``: ``((W-1)/2, (H-1)/2)``."""
    w, h = image_size
    return (w - 1) / 2.0, (h - 1) / 2.0


def project_part_points(points_part_m, pose, magnification: float, pixel_pitch_m, image_size,
                        focus_z_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Project part points seen at stage pose ``(X, Y, Z, theta)`` to pixel coordinates.

    Returns ``(pixels, z_c)``: pixels of shape (N, 2) as (column, row) with (0, 0) the
    centre of the top-left pixel, and the camera-frame depth Z_C (metres, negative
    above the focal plane) of each point, which sets its defocus.
    """
    pc = camera_from_task(task_from_part(points_part_m, pose), focus_z_m)
    xs = sensor_from_camera(pc, magnification, pixel_pitch_m)
    cx, cy = image_centre_px(image_size)
    return xs + (cx, cy), pc[:, 2]


def part_from_pixels(pixels, pose, magnification: float, pixel_pitch_m, image_size) -> np.ndarray:
    """Inverse of :func:`project_part_points` in the plane: the part (p_x, p_y) seen at each pixel.

    ``pixels`` is (..., 2) as (column, row); returns (..., 2) in metres. The camera
    renders by sampling the scene at these points.
    """
    px = np.asarray(pixels, dtype=float)
    cx, cy = image_centre_px(image_size)
    sx, sy = pixel_pitch_m
    xt = (px[..., 0] - cx) * sx / magnification
    yt = -(px[..., 1] - cy) * sy / magnification
    x, y, _z, theta = (float(v) for v in pose)
    c, s = np.cos(theta), np.sin(theta)
    dx, dy = xt - x, yt - y
    return np.stack((c * dx + s * dy, -s * dx + c * dy), axis=-1)
