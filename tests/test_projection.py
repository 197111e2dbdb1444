"""The projection with the camera mount: round trip, the rotation and flip conventions, no mount = as before."""
import math

import numpy as np
import pytest

from microservo.controllers import projection as proj
from microservo.errors import InputError

M, PITCH, SIZE = 100.0, (87.5e-6, 60e-6), (640, 480)
POSE = np.array([3e-6, -5e-6, 1e-6, 0.1])
MOUNTS = [(math.radians(90.0), "none"), (math.radians(30.0), "none"), (0.0, "horizontal"), (0.0, "vertical"),
          (math.radians(-30.0), "horizontal")]
PIXELS = np.array([[10.0, 20.0], [600.5, 70.0], [319.5, 239.5], [100.0, 470.0], [500.0, 300.0]])


def _project(part, pose, rot, flip):
    return proj.project_part_points(part, pose, M, PITCH, SIZE, rotation_rad=rot, flip=flip)[0]


@pytest.mark.parametrize("rot, flip", MOUNTS)
def test_round_trip_pixels_part_pixels(rot, flip):
    part = proj.part_from_pixels(PIXELS, POSE, M, PITCH, SIZE, rotation_rad=rot, flip=flip)
    np.testing.assert_allclose(_project(part, POSE, rot, flip), PIXELS, atol=1e-9)


@pytest.mark.parametrize("phi_deg", [90.0, 30.0, -30.0])
def test_rotation_turns_the_stage_axes_in_the_image(phi_deg):
    """Columns are +X turned by phi from +X towards +Y: a stage move along +X shows as
    (cos phi, sin phi) in (column, row); one along +Y as (sin phi, -cos phi), times m/s."""
    phi = math.radians(phi_deg)
    part = np.array([[0.0, 0.0]])
    d = 1e-6
    base = _project(part, np.zeros(4), phi, "none")[0]
    along_x = (_project(part, np.array([d, 0, 0, 0]), phi, "none")[0] - base) / d
    along_y = (_project(part, np.array([0, d, 0, 0]), phi, "none")[0] - base) / d
    k = M / np.array(PITCH)
    np.testing.assert_allclose(along_x, k * (math.cos(phi), math.sin(phi)), rtol=1e-9, atol=1e-3)
    np.testing.assert_allclose(along_y, k * (math.sin(phi), -math.cos(phi)), rtol=1e-9, atol=1e-3)


@pytest.mark.parametrize("flip, mirrored", [("horizontal", 0), ("vertical", 1)])
def test_flip_reverses_columns_or_rows_about_the_centre(flip, mirrored):
    part = proj.part_from_pixels(PIXELS, POSE, M, PITCH, SIZE)  # what the square camera sees there
    got = _project(part, POSE, 0.0, flip)
    expect = PIXELS.copy()
    expect[:, mirrored] = (SIZE[mirrored] - 1) - PIXELS[:, mirrored]
    np.testing.assert_allclose(got, expect, atol=1e-9)


def test_flip_comes_after_the_rotation():
    """Horizontal flip after a 90 deg turn: a stage move along +X (which the turn puts on +row)
    stays on +row, and one along +Y (on +column) becomes -column."""
    phi = math.radians(90.0)
    part = np.array([[0.0, 0.0]])
    d = 1e-6
    base = _project(part, np.zeros(4), phi, "horizontal")[0]
    along_x = _project(part, np.array([d, 0, 0, 0]), phi, "horizontal")[0] - base
    along_y = _project(part, np.array([0, d, 0, 0]), phi, "horizontal")[0] - base
    assert along_x[1] > 0 and abs(along_x[0]) < 1e-9 * abs(along_x[1])
    assert along_y[0] < 0 and abs(along_y[1]) < 1e-9 * abs(along_y[0])


def test_mount_pixel_matrix_maps_square_to_mounted_pixels():
    for rot, flip in MOUNTS:
        part = proj.part_from_pixels(PIXELS, POSE, M, PITCH, SIZE)
        c = np.array(proj.image_centre_px(SIZE))
        mounted = _project(part, POSE, rot, flip) - c
        square = PIXELS - c
        np.testing.assert_allclose(mounted, square @ proj.mount_pixel_matrix(rot, flip, PITCH).T, atol=1e-9)


def test_no_mount_is_bit_identical_to_the_square_camera():
    part = np.array([[1e-5, -2e-5, 3e-6], [0.0, 4e-5, 0.0]])
    a = proj.project_part_points(part, POSE, M, PITCH, SIZE, 0.0)
    b = proj.project_part_points(part, POSE, M, PITCH, SIZE, 0.0, rotation_rad=0.0, flip="none")
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    # the part_from_pixels of before the mount existed: -(row - c_y) s_y / m for Y_T
    cx, cy = proj.image_centre_px(SIZE)
    xt = (PIXELS[:, 0] - cx) * PITCH[0] / M
    yt = -(PIXELS[:, 1] - cy) * PITCH[1] / M
    c, s = np.cos(POSE[3]), np.sin(POSE[3])
    old = np.stack((c * (xt - POSE[0]) + s * (yt - POSE[1]), -s * (xt - POSE[0]) + c * (yt - POSE[1])), axis=-1)
    assert np.array_equal(proj.part_from_pixels(PIXELS, POSE, M, PITCH, SIZE), old)


def test_bad_mount_names_the_value():
    with pytest.raises(InputError, match="flip = 'diagonal'"):
        proj.project_part_points([[0.0, 0.0]], POSE, M, PITCH, SIZE, flip="diagonal")
    with pytest.raises(InputError, match="rotation_rad = nan"):
        proj.part_from_pixels(PIXELS, POSE, M, PITCH, SIZE, rotation_rad=float("nan"))
