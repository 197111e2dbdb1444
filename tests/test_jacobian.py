"""Image and stage Jacobians against central finite differences of the projection itself."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from microservo.controllers import projection as proj
from microservo.controllers.jacobian import CAMERA_COLUMNS, image_jacobian, select_dofs, stage_jacobian
from microservo.errors import InputError
from microservo.fmus.axes import AXES


@dataclass(frozen=True)
class Optics:
    """Local stand-in for microservo.cosim.microscope.optics.Optics (duck-typed fields only)."""
    magnification: float
    pixel_pitch_m: tuple
    image_size: tuple
    tube_length_m: float
    eyepiece_image_distance_m: float
    objective_focal_m: float
    eyepiece_focal_m: float


def make_optics(m, pitch=(87.5e-6, 87.5e-6), g=0.16, fe=0.025, c=0.05, size=(640, 480)):
    return Optics(m, tuple(pitch), size, g, c, g * c / (m * fe), fe)


def project_camera(P_c, optics, fo=None, fe=None, c=None):
    """Eqs. (4)-(6) for camera-frame points with (optionally changed) focal lengths -> pixels."""
    m = proj.magnification(optics.tube_length_m,
                           optics.eyepiece_image_distance_m if c is None else c,
                           optics.objective_focal_m if fo is None else fo,
                           optics.eyepiece_focal_m if fe is None else fe)
    return proj.sensor_from_camera(P_c, m, optics.pixel_pitch_m) + proj.image_centre_px(optics.image_size)


def camera_points(points_px, optics, Z_c):
    """Camera-frame points seen at ``points_px`` with depths Z_c (inverse of eqs. 5, 6)."""
    xs = np.asarray(points_px, float) - proj.image_centre_px(optics.image_size)
    sx, sy = optics.pixel_pitch_m
    m = optics.magnification
    return np.column_stack((xs[:, 0] * sx / m, xs[:, 1] * sy / m, np.broadcast_to(Z_c, len(xs))))


def moved_camera_pixels(P_c, optics, v, omega, dt):
    """Pixels of fixed points after the camera moved by v dt and turned by omega dt (its own frame)."""
    R = Rotation.from_rotvec(np.asarray(omega, float) * dt).as_matrix()
    return project_camera((P_c - np.asarray(v, float) * dt) @ R, optics)   # rows: R^T (P - v dt)


POINTS_PX = np.array([[10.0, 20.0], [600.5, 70.0], [319.5, 239.5], [100.0, 470.0], [500.0, 300.0]])
Z_C = np.array([0.0, -40e-6, 15e-6, 120e-6, -3e-6])


@pytest.mark.parametrize("m", [20.0, 100.0, 200.0, 500.0])
@pytest.mark.parametrize("pitch", [(87.5e-6, 87.5e-6), (87.5e-6, 60e-6)])
def test_every_column_matches_finite_differences(m, pitch):
    optics = make_optics(m, pitch)
    J = image_jacobian(POINTS_PX, optics, Z_C)
    assert J.shape == (2 * len(POINTS_PX), 8)
    P = camera_points(POINTS_PX, optics, Z_C)
    fd = np.empty_like(J)
    for j in range(6):
        e = np.zeros(6)
        e[j] = 1.0
        h = 1e-7 if j < 3 else 1e-5   # m and rad: tiny against the field of view, far above rounding
        plus = moved_camera_pixels(P, optics, e[:3], e[3:], h)
        minus = moved_camera_pixels(P, optics, e[:3], e[3:], -h)
        fd[:, j] = ((plus - minus) / (2 * h)).ravel()
    fo, fe, c = optics.objective_focal_m, optics.eyepiece_focal_m, optics.eyepiece_image_distance_m
    h = 1e-6 * fo
    fd[:, 6] = ((project_camera(P, optics, fo=fo + h) - project_camera(P, optics, fo=fo - h)) / (2 * h)).ravel()
    h = 1e-6 * fe   # c + f_e' is constant (eq. 7): c moves by -h
    fd[:, 7] = ((project_camera(P, optics, fe=fe + h, c=c - h)
                 - project_camera(P, optics, fe=fe - h, c=c + h)) / (2 * h)).ravel()
    for j, name in enumerate(CAMERA_COLUMNS):
        scale = np.abs(fd[:, j]).max() + np.abs(J[:, j]).max()
        # Central differences: truncation O(h^2) ~ 1e-10 relative (rotation by 1e-5 rad, focal
        # steps of 1e-6 relative); rounding ~ 1e-16 * 320 px / (2h) per column scale. 1e-6 of
        # the column's scale leaves margin while any sign or factor error (>= 100 %) fails.
        np.testing.assert_allclose(J[:, j], fd[:, j], rtol=0, atol=1e-6 * max(scale, 1e-300), err_msg=name)


def test_vz_column_is_exactly_zero_and_depth_only_enters_tilts():
    optics = make_optics(100.0)
    J0 = image_jacobian(POINTS_PX, optics, 0.0)
    J1 = image_jacobian(POINTS_PX, optics, Z_C)
    assert np.all(J1[:, 2] == 0.0)
    changed = np.any(J0 != J1, axis=0)
    assert changed.tolist() == [False, False, False, True, True, False, False, False]
    assert np.all(J0[:, 3:5] == 0.0)      # focal-plane points: camera tilt does not move them


def test_scalar_depth_equals_per_point_depth():
    optics = make_optics(200.0)
    np.testing.assert_array_equal(image_jacobian(POINTS_PX, optics, 7e-6),
                                  image_jacobian(POINTS_PX, optics, np.full(len(POINTS_PX), 7e-6)))


@pytest.mark.parametrize("m", [20.0, 500.0])
def test_stage_jacobian_matches_finite_differences_of_project_part_points(m):
    optics = make_optics(m, (87.5e-6, 70e-6))
    rng = np.random.default_rng(4)
    # part points within the field of view at this magnification, some above/below focus
    fov = np.array(optics.image_size) * np.array(optics.pixel_pitch_m) / m
    parts = np.column_stack((rng.uniform(-0.4, 0.4, (5, 2)) * fov, rng.uniform(-50e-6, 50e-6, 5)))
    pose = np.array([0.1 * fov[0], -0.1 * fov[1], 10e-6, 0.3])   # chuck axis off the optical axis
    pix, z_c = proj.project_part_points(parts, pose, m, optics.pixel_pitch_m, optics.image_size)
    J = stage_jacobian(pix, optics, pose, AXES, z_c)
    assert J.shape == (10, 4)
    for j, name in enumerate(AXES):
        h = 1e-6 if name == "theta" else 1e-7    # rad / m: small motions, far above rounding
        dp = np.zeros(4)
        dp[j] = h
        plus, _ = proj.project_part_points(parts, pose + dp, m, optics.pixel_pitch_m, optics.image_size)
        minus, _ = proj.project_part_points(parts, pose - dp, m, optics.pixel_pitch_m, optics.image_size)
        fd = ((plus - minus) / (2 * h)).ravel()
        scale = np.abs(fd).max() + np.abs(J[:, j]).max()
        # x, y, z are linear in the pose (error = rounding only); theta's central difference
        # is O(h^2) = 1e-12 relative. 1e-6 of the column scale is far above both.
        np.testing.assert_allclose(J[:, j], fd, rtol=0, atol=1e-6 * max(scale, 1e-300), err_msg=name)
    assert np.all(J[:, 2] == 0.0)
    # sign convention between {C} and {T}: +x_T moves features right, +y_T moves them up the image
    assert np.all(J[0::2, 0] > 0) and np.all(J[1::2, 1] < 0)


def test_dof_selection_order_and_select_dofs():
    optics = make_optics(100.0)
    pose = (1e-4, -2e-4, 0.0, 0.1)
    full = stage_jacobian(POINTS_PX, optics, pose, AXES)
    sub = stage_jacobian(POINTS_PX, optics, pose, ("theta", "x"))
    np.testing.assert_array_equal(sub, full[:, [3, 0]])
    np.testing.assert_array_equal(select_dofs(full, ("y", "theta")), full[:, [1, 3]])
    Ji = image_jacobian(POINTS_PX, optics)
    np.testing.assert_array_equal(select_dofs(Ji, ("omega_z", "v_x"), CAMERA_COLUMNS), Ji[:, [5, 0]])


# Table 1 of the paper: (objective, total magnification, step_px, step_um)
TABLE1_STEPS = [("20X", 20, 50, 218.75), ("100X", 100, 50, 43.21), ("200X", 200, 50, 21.875),
                ("500X", 500, 50, 8.75)]


@pytest.mark.parametrize("objective, m, step_px, step_um", TABLE1_STEPS)
def test_table1_step_is_fifty_pixels(objective, m, step_px, step_um):
    J = stage_jacobian([[319.5, 239.5]], make_optics(float(m)), (0, 0, 0, 0))
    # Table 1's step column is 50 px of the 87.5 um effective pitch; its 100X entry is
    # printed 43.21 um where 50 px is 43.75 um (1.2 % low), hence 1.5 %.
    assert J[0, 0] * step_um * 1e-6 == pytest.approx(step_px, rel=0.015)
    assert -J[1, 1] * step_um * 1e-6 == pytest.approx(step_px, rel=0.015)


@pytest.mark.parametrize("points, z, msg", [
    (np.zeros((3, 3)), 0.0, "points_px"),
    (np.zeros((0, 2)), 0.0, "points_px"),
    ([[1.0, np.nan]], 0.0, "points_px"),
    (np.zeros((3, 2)), np.zeros(2), "Z_c"),
    (np.zeros((3, 2)), np.inf, "Z_c"),
])
def test_bad_input_names_the_field(points, z, msg):
    with pytest.raises(InputError, match=msg):
        image_jacobian(points, make_optics(20.0), z)


@pytest.mark.parametrize("dofs", [(), ("x", "x"), ("rx",), ["y", "phi"]])
def test_bad_dofs_rejected(dofs):
    with pytest.raises(InputError, match="dofs"):
        stage_jacobian(POINTS_PX, make_optics(20.0), (0, 0, 0, 0), dofs)
    with pytest.raises(InputError, match="stage_pose"):
        stage_jacobian(POINTS_PX, make_optics(20.0), (0, 0, 0), ("x",))


# ---------------------------------------------------------------- the camera mount
MOUNTS = [(90.0, "none"), (30.0, "none"), (0.0, "horizontal"), (0.0, "vertical"), (-30.0, "vertical")]


def mounted_optics(m, rot_deg, flip, pitch=(87.5e-6, 70e-6)):
    from microservo.cosim.microscope.optics import Optics as RealOptics
    return RealOptics.from_magnification("mounted", m, 0.28, pixel_pitch_m=pitch,
                                         camera_rotation_rad=np.deg2rad(rot_deg), camera_flip=flip)


@pytest.mark.parametrize("rot_deg, flip", MOUNTS)
def test_stage_jacobian_with_a_mount_matches_finite_differences(rot_deg, flip):
    """Every stage column of a turned or mirrored camera against the projection it renders with."""
    optics = mounted_optics(100.0, rot_deg, flip)
    m, pitch, size, mount = optics.magnification, optics.pixel_pitch_m, optics.image_size, optics.mount
    rng = np.random.default_rng(5)
    fov = np.array(size) * np.array(pitch) / m
    parts = np.column_stack((rng.uniform(-0.3, 0.3, (5, 2)) * fov, rng.uniform(-50e-6, 50e-6, 5)))
    pose = np.array([0.1 * fov[0], -0.1 * fov[1], 10e-6, 0.3])
    pix, z_c = proj.project_part_points(parts, pose, m, pitch, size, **mount)
    J = stage_jacobian(pix, optics, pose, AXES, z_c)
    for j, name in enumerate(AXES):
        h = 1e-6 if name == "theta" else 1e-7
        dp = np.zeros(4)
        dp[j] = h
        plus, _ = proj.project_part_points(parts, pose + dp, m, pitch, size, **mount)
        minus, _ = proj.project_part_points(parts, pose - dp, m, pitch, size, **mount)
        fd = ((plus - minus) / (2 * h)).ravel()
        scale = np.abs(fd).max() + np.abs(J[:, j]).max()
        np.testing.assert_allclose(J[:, j], fd, rtol=0, atol=1e-6 * max(scale, 1e-300), err_msg=name)
    # the model the controller computes without the mount is another map: M^-1 of the true one
    model = stage_jacobian(pix, optics.without_mount(), pose, ("x", "y"))
    M = proj.mount_pixel_matrix(optics.camera_rotation_rad, flip, pitch)
    np.testing.assert_allclose(J[:, :2], np.kron(np.eye(len(pix)), M) @ model, rtol=1e-12, atol=1e-6)
    assert np.abs(J[:, :2] - model).max() > 0.1 * np.abs(model).max()


@pytest.mark.parametrize("rot_deg, flip", MOUNTS)
def test_image_jacobian_with_a_mount_matches_finite_differences(rot_deg, flip):
    """The eight {C} columns of a mounted camera: camera motion, then the mount, then eqs. 5/6."""
    optics = mounted_optics(200.0, rot_deg, flip)
    A = proj.mount_matrix(optics.camera_rotation_rad, flip)
    c = np.array(proj.image_centre_px(optics.image_size))
    sq = make_optics(200.0, optics.pixel_pitch_m)

    def pixels(P_c, fo=None, fe=None, cc=None):
        m = proj.magnification(sq.tube_length_m, sq.eyepiece_image_distance_m if cc is None else cc,
                               sq.objective_focal_m if fo is None else fo, sq.eyepiece_focal_m if fe is None else fe)
        mounted = np.column_stack((P_c[:, :2] @ A.T, P_c[:, 2]))
        return proj.sensor_from_camera(mounted, m, optics.pixel_pitch_m) + c

    # camera-frame points seen at POINTS_PX by the mounted camera
    P = proj.camera_from_task(proj.task_from_part(proj.part_from_pixels(
        POINTS_PX, np.zeros(4), optics.magnification, optics.pixel_pitch_m, optics.image_size, **optics.mount),
        np.zeros(4)))
    P[:, 2] = Z_C
    np.testing.assert_allclose(pixels(P), POINTS_PX, atol=1e-9)
    J = image_jacobian(POINTS_PX, optics, Z_C)
    fd = np.empty_like(J)
    for j in range(6):
        e = np.zeros(6)
        e[j] = 1.0
        h = 1e-7 if j < 3 else 1e-5
        R_p = Rotation.from_rotvec(e[3:] * h).as_matrix()
        R_m = Rotation.from_rotvec(-e[3:] * h).as_matrix()
        fd[:, j] = ((pixels((P - e[:3] * h) @ R_p) - pixels((P + e[:3] * h) @ R_m)) / (2 * h)).ravel()
    fo, fe, cc = sq.objective_focal_m, sq.eyepiece_focal_m, sq.eyepiece_image_distance_m
    h = 1e-6 * fo
    fd[:, 6] = ((pixels(P, fo=fo + h) - pixels(P, fo=fo - h)) / (2 * h)).ravel()
    h = 1e-6 * fe
    fd[:, 7] = ((pixels(P, fe=fe + h, cc=cc - h) - pixels(P, fe=fe - h, cc=cc + h)) / (2 * h)).ravel()
    for j, name in enumerate(CAMERA_COLUMNS):
        scale = np.abs(fd[:, j]).max() + np.abs(J[:, j]).max()
        np.testing.assert_allclose(J[:, j], fd[:, j], rtol=0, atol=1e-6 * max(scale, 1e-300), err_msg=name)


def test_no_mount_jacobian_is_bit_identical_to_the_square_camera():
    real = mounted_optics(100.0, 0.0, "none", pitch=(87.5e-6, 87.5e-6))
    square = make_optics(100.0)
    pose = (1e-4, -2e-4, 0.0, 0.1)
    assert np.array_equal(stage_jacobian(POINTS_PX, real, pose, AXES), stage_jacobian(POINTS_PX, square, pose, AXES))
    assert np.array_equal(image_jacobian(POINTS_PX, real, Z_C), image_jacobian(POINTS_PX, square, Z_C))
