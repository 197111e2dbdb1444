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

The camera mount (how the camera sits on the microscope)
--------------------------------------------------------
The frames above are those of a camera mounted square to the stage. A real camera
may be turned on its mount and its read-out mirrored; both act on the sensor axes,
between eqs. (5)/(6) and the pixel grid, in this order:

1. **Rotation** ``rotation_rad`` (φ): the sensor's column axis is the stage's +X_T
   turned by φ counter-clockwise as seen from above the stage (from +X_T towards
   +Y_T; the unmounted image shows the stage as seen from above, +X_T to the right
   and +Y_T up, so this is counter-clockwise as seen in the image). The row axis
   stays at 90° clockwise from the column axis (rows run down the image). In
   camera-frame metres, ``(X_S, Y_S) = R (X_C, Y_C)`` with
   ``R = [[cos φ, -sin φ], [sin φ, cos φ]]``; then ``x_s = m X_S / s_x``,
   ``y_s = m Y_S / s_y`` (the pitch belongs to the turned sensor). Effect: a stage
   motion along +X_T moves a feature along (cos φ, sin φ) in (column, row), i.e. φ
   from +column towards +row, which is clockwise on a display whose rows run down;
   the scene appears turned by -φ.
2. **Flip**, applied AFTER the rotation, in the turned sensor's own axes and about
   the image centre (c_x, c_y): ``"horizontal"`` reverses the columns
   (``x_s -> -x_s``, column ``c -> W - 1 - c``), ``"vertical"`` reverses the rows
   (``y_s -> -y_s``, row ``r -> H - 1 - r``), ``"none"`` leaves both.

In sensor pixels from the image centre the mount is the linear map
``(x_s, y_s)_mounted = M (x_s, y_s)_square``, ``M = diag(1/s) F R diag(s)``
(:func:`mount_pixel_matrix`, F = diag(±1) the flip; m cancels). With no mount
(φ = 0, flip "none") nothing of it is computed, so results are the square camera's
bit for bit.
"""
from __future__ import annotations

import math

import numpy as np

from microservo.errors import InputError

#: The camera-mount flips: none, columns reversed, rows reversed (module docstring).
FLIPS = ("none", "horizontal", "vertical")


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


def check_mount(rotation_rad, flip, names=("rotation_rad", "flip")) -> tuple[float, str]:
    """The mount ``(rotation_rad, flip)`` validated: a finite angle (radians) and one of :data:`FLIPS`;
    ``names`` are the two arguments' names for the message."""
    try:
        phi = float(rotation_rad)
    except (TypeError, ValueError):
        phi = float("nan")
    if not math.isfinite(phi):
        raise InputError(f"{names[0]} = {rotation_rad!r} is not allowed; it must be a finite angle in radians")
    if flip not in FLIPS:
        raise InputError(f"{names[1]} = {flip!r} is not allowed; it must be one of {', '.join(map(repr, FLIPS))}")
    return phi, flip


def is_mounted(rotation_rad: float = 0.0, flip: str = "none") -> bool:
    """True unless the camera sits square on the stage (no rotation, no flip)."""
    return rotation_rad != 0.0 or flip != "none"


def mount_matrix(rotation_rad: float = 0.0, flip: str = "none") -> np.ndarray:
    """``F R``, 2×2: camera-frame metres (X_C, Y_C) to the mounted sensor's axes (module docstring)."""
    phi, flip = check_mount(rotation_rad, flip)
    c, s = math.cos(phi), math.sin(phi)
    a = np.array([[c, -s], [s, c]])
    if flip == "horizontal":
        a[0] = -a[0]
    elif flip == "vertical":
        a[1] = -a[1]
    return a


def mount_pixel_matrix(rotation_rad: float, flip: str, pixel_pitch_m) -> np.ndarray:
    """``M = diag(1/s) F R diag(s)``, 2×2: a square camera's sensor pixels (x_s, y_s) from the
    image centre to the mounted camera's, ``pixel_pitch_m = (s_x, s_y)``."""
    sx, sy = (float(v) for v in pixel_pitch_m)
    return mount_matrix(rotation_rad, flip) * np.array([[1.0, sy / sx], [sx / sy, 1.0]])


def project_part_points(points_part_m, pose, magnification: float, pixel_pitch_m, image_size,
                        focus_z_m: float = 0.0, *, rotation_rad: float = 0.0,
                        flip: str = "none") -> tuple[np.ndarray, np.ndarray]:
    """Project part points seen at stage pose ``(X, Y, Z, theta)`` to pixel coordinates.

    Returns ``(pixels, z_c)``: pixels of shape (N, 2) as (column, row) with (0, 0) the
    centre of the top-left pixel, and the camera-frame depth Z_C (metres, negative
    above the focal plane) of each point, which sets its defocus. ``rotation_rad``
    and ``flip`` are the camera mount (module docstring).
    """
    pc = camera_from_task(task_from_part(points_part_m, pose), focus_z_m)
    if is_mounted(rotation_rad, flip):
        pc = np.column_stack((pc[:, :2] @ mount_matrix(rotation_rad, flip).T, pc[:, 2]))
    xs = sensor_from_camera(pc, magnification, pixel_pitch_m)
    cx, cy = image_centre_px(image_size)
    return xs + (cx, cy), pc[:, 2]


def part_from_pixels(pixels, pose, magnification: float, pixel_pitch_m, image_size, *,
                     rotation_rad: float = 0.0, flip: str = "none") -> np.ndarray:
    """Inverse of :func:`project_part_points` in the plane: the part (p_x, p_y) seen at each pixel.

    ``pixels`` is (..., 2) as (column, row); returns (..., 2) in metres. The camera
    renders by sampling the scene at these points. ``rotation_rad`` and ``flip`` are
    the camera mount (module docstring).
    """
    px = np.asarray(pixels, dtype=float)
    cx, cy = image_centre_px(image_size)
    sx, sy = pixel_pitch_m
    xt = (px[..., 0] - cx) * sx / magnification
    yt = (px[..., 1] - cy) * sy / magnification
    if is_mounted(rotation_rad, flip):
        a = mount_matrix(rotation_rad, flip)  # orthogonal: its inverse is its transpose
        xt, yt = a[0, 0] * xt + a[1, 0] * yt, a[0, 1] * xt + a[1, 1] * yt
    yt = -yt
    x, y, _z, theta = (float(v) for v in pose)
    c, s = np.cos(theta), np.sin(theta)
    dx, dy = xt - x, yt - y
    return np.stack((c * dx + s * dy, -s * dx + c * dy), axis=-1)
