"""Camera: projection (eqs. 5/6), ROI = full frame, defocus blur, seeded noise."""
import math

import numpy as np
import pytest
from scipy.optimize import curve_fit
from scipy.special import erf

from microservo.controllers.projection import project_part_points
from microservo.cosim.microscope import optics, scene
from microservo.cosim.microscope.camera import Camera
from microservo.errors import InputError


def _dots_scene(centres_m, sigma_m, amplitude=0.7, background=0.1):
    """Gaussian bright dots: smooth (band-limited), so a centroid locates them without bias."""
    c = np.asarray(centres_m, float)

    def refl(x, y, _px):
        out = np.full(np.broadcast(x, y).shape, background)
        for cx, cy in c:
            out = out + amplitude * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma_m ** 2))
        return out
    return scene.function_scene(refl, name="dots")


def _quiet(o, sc, **kw):
    return Camera(o, sc, seed=0, read_noise_grey=0.0, full_well_e=None, **kw)


def _centroid(img, col, row, half=9, background=None):
    c0, r0 = int(round(col)), int(round(row))
    win = img[r0 - half:r0 + half + 1, c0 - half:c0 + half + 1].astype(float)
    win = win - (np.median(img) if background is None else background)
    rr, cc = np.mgrid[r0 - half:r0 + half + 1, c0 - half:c0 + half + 1]
    return (win * cc).sum() / win.sum(), (win * rr).sum() / win.sum()


@pytest.mark.parametrize("name", ["20X", "500X"])
def test_rendered_dots_land_where_eqs_5_6_say(name):
    o = optics.objective(name)
    px = o.object_pixel_m[0]
    centres = np.array([[0.0, 0.0], [60 * px, 35 * px], [-90 * px, 50 * px], [70 * px, -80 * px]])
    cam = _quiet(o, _dots_scene(centres, 1.2 * px))
    black = cam.black_level_grey + 0.1 * cam.white_grey
    rng = np.random.default_rng(7)
    for theta in (0.0, 0.05, -0.4):
        for _ in range(3):
            pose = (rng.uniform(-20, 20) * px, rng.uniform(-20, 20) * px, 0.0, theta)
            frame = cam.render(pose, 0)
            grey = cam.expected_grey(pose)
            pix, _ = project_part_points(centres, pose, o.magnification, o.pixel_pitch_m, o.image_size)
            for col, row in pix:
                c, r = _centroid(frame, col, row, background=black)
                # 0.05 px: the brief's bound; 8-bit quantization and bilinear resampling stay well inside it
                assert abs(c - col) < 0.05 and abs(r - row) < 0.05, (theta, col, row, c, r)
                c, r = _centroid(grey, col, row, background=black)
                # before quantization: OpenCV's 1/32-sample grid at 2 samples/px gives <= 1/128 px
                assert abs(c - col) < 0.01 and abs(r - row) < 0.01, (theta, col, row, c, r)


def test_stage_z_does_not_move_the_image():
    o = optics.objective("100X")
    px = o.object_pixel_m[0]
    cam = _quiet(o, _dots_scene([[0.0, 0.0]], 1.5 * px))
    black = cam.black_level_grey + 0.1 * cam.white_grey
    cols = []
    for z in (-3e-6, 0.0, 5e-6):
        frame = cam.render((3.3 * px, -2.2 * px, z, 0.0), 0)
        cols.append(_centroid(frame, 319.5 + 3.3, 239.5 + 2.2, background=black))
    # 0.02 px: defocus widens the dot symmetrically; only quantization moves the centroid
    assert np.allclose(cols, [(322.8, 241.7)] * 3, atol=0.02)


def _mask(shape, rois):
    m = np.zeros(shape, bool)
    for x, y, w, h in rois:
        m[max(y, 0):y + h, max(x, 0):x + w] = True
    return m


@pytest.mark.parametrize("name, make_scene", [("20X", scene.electrostatic_column), ("500X", scene.electrostatic_column),
                                              ("100X", scene.file_serration)])
@pytest.mark.slow
def test_roi_mode_equals_full_frame_exactly(name, make_scene):
    cam = Camera(optics.objective(name), make_scene(), seed=11)
    rois = [(0, 0, 48, 48), (301, 207, 48, 48), (600, 440, 48, 48), (17, 333, 5, 7), (620, -10, 48, 48)]
    px = cam.object_pixel_m[0]
    for k, pose in enumerate([(1.37 * px, -0.61 * px, 0.0, 0.0), (-7.3 * px, 2.9 * px, 2e-6, 0.02),
                              (12.25 * px, 4.5 * px, -5e-6, -0.5)]):
        full = cam.render(pose, k)
        part = cam.render(pose, k, rois=rois)
        m = _mask(full.shape, rois)
        np.testing.assert_array_equal(part[m], full[m])
        assert not part[~m].any()


def _edge_width_px(img, half=60):
    """Edge-spread width: σ of the Gaussian-blurred step (erf) fitted to the row-averaged ESF.

    Only ``half`` px either side of the edge are fitted; least squares on the ESF is robust to noise
    where the moments of its derivative are not.
    """
    esf = img.astype(float).mean(axis=0)
    c = int(np.argmax(np.abs(np.diff(esf))))
    x = np.arange(max(c - half, 0), min(c + half + 1, esf.size))
    y = esf[x]
    model = lambda x, a, b, mu, s: a + b * 0.5 * (1 + erf((x - mu) / (np.sqrt(2) * s)))  # noqa: E731
    p, _ = curve_fit(model, x, y, p0=(y[0], y[-1] - y[0], c + 0.5, 2.0))
    return abs(p[3])


EDGE = scene.function_scene(lambda x, y, px: 0.2 + 0.6 * np.clip(0.5 + x / px, 0, 1) + 0 * y, name="edge")


@pytest.mark.parametrize("name", ["20X", "100X", "500X"])
def test_blur_widens_with_defocus_symmetrically(name):
    o = optics.objective(name)
    cam = Camera(o, EDGE, seed=2, read_noise_grey=1.0, full_well_e=None)
    d = o.depth_of_field_m
    px = o.object_pixel_m[0]
    widths = {}
    for dz in (-2 * d, -d, 0.0, d, 2 * d):
        widths[dz] = _edge_width_px(cam.render((0.3 * px, 0.0, -dz, 0.0), 3))  # stage Z = -dz: Z_C = dz
    assert widths[0.0] < widths[d] < widths[2 * d]
    for dz in (d, 2 * d):
        # symmetric about focus: 3 % covers the 8-bit quantization of the (noisy) ESF
        assert widths[-dz] == pytest.approx(widths[dz], rel=0.03)
        # and it follows the model σ² = σ_diff² + (|dz| tan θ / 2)² plus the pixel box: 6 % covers the
        # bilinear resampling and the raster's one-sample edge ramp
        assert widths[dz] == pytest.approx(cam.psf_sigma_px(dz)[0], rel=0.06)
    # in focus the optics' blur has FWHM = R: the measured width is the model's; 8 % covers the resampling
    # blur, which varies as t(1 - t) with the sub-sample position t (the prefilter removes only its mean)
    assert widths[0.0] == pytest.approx(cam.psf_sigma_px(0.0)[0], rel=0.08)


def test_height_map_blur_matches_flat_blur_at_the_same_depth():
    o = optics.objective("100X")
    d = o.depth_of_field_m
    px = o.object_pixel_m[0]
    refl = lambda x, y, p: 0.2 + 0.6 * np.clip(0.5 + x / p, 0, 1) + 0 * y  # noqa: E731
    for h in (0.0, 1.3 * d, -2.6 * d):
        flat = _quiet(o, EDGE)
        raised = _quiet(o, scene.function_scene(refl, height=lambda x, y: np.full(np.broadcast(x, y).shape, h)))
        w_flat = _edge_width_px(flat.expected_grey((0.3 * px, 0.0, h, 0.0)))
        w_raised = _edge_width_px(raised.expected_grey((0.3 * px, 0.0, 0.0, 0.0)))
        # the stack blends levels 2^(1/3) apart in σ: a blend of two Gaussians is within 2 % of the exact width
        assert w_raised == pytest.approx(w_flat, rel=0.02), h


def test_depth_dependent_blur_on_a_height_step():
    o = optics.objective("100X")
    d = o.depth_of_field_m
    px = o.object_pixel_m[0]
    # edges at x = -100 px and x = +100 px; the right half of the part is raised by 3 Δ
    refl = lambda x, y, p: (0.2 + 0.6 * np.clip(0.5 + (x + 100 * px) / p, 0, 1)  # noqa: E731
                            - 0.6 * np.clip(0.5 + (x - 100 * px) / p, 0, 1) + 0 * y)
    height = lambda x, y: np.where(x > 0, 3 * d, 0.0) + 0 * y  # noqa: E731
    cam = _quiet(o, scene.function_scene(refl, height=height))
    img = cam.expected_grey((0.0, 0.0, 0.0, 0.0))
    left = _edge_width_px(img[:, 120:320])
    right = _edge_width_px(-img[:, 320:520])
    # the left edge is in focus, the right one 3 Δ out; 8 %: resampling (see above) and the level blend
    assert left == pytest.approx(cam.psf_sigma_px(0.0)[0], rel=0.08)
    assert right == pytest.approx(cam.psf_sigma_px(3 * d)[0], rel=0.08)
    assert right > 3 * left


def test_noise_is_reproducible_and_per_frame():
    o = optics.objective("200X")
    col = scene.electrostatic_column()
    a, b = Camera(o, col, seed=5), Camera(o, col, seed=5)
    pose = (1e-6, 2e-6, 0.0, 0.0)
    np.testing.assert_array_equal(a.render(pose, 4), b.render(pose, 4))
    np.testing.assert_array_equal(a.render(pose, 4), a.render(pose, 4))
    assert (a.render(pose, 4) != a.render(pose, 5)).mean() > 0.3
    assert (a.render(pose, 4) != Camera(o, col, seed=6).render(pose, 4)).mean() > 0.3


def test_noise_sigma_on_a_flat_scene_equals_the_configured_value():
    o = optics.objective("20X")
    flat = scene.uniform(0.5)
    n = 640 * 480
    # read noise only
    cam = Camera(o, flat, seed=1, read_noise_grey=2.0, full_well_e=None)
    mean = cam.black_level_grey + 0.5 * cam.white_grey
    f = cam.render((0.0, 0.0, 0.0, 0.0), 0).astype(float)
    # quantization adds 1/12 grey²; the σ estimate's standard error is σ / sqrt(2 N) = 0.13 %: 1 % tolerance
    assert f.std() == pytest.approx(math.sqrt(2.0 ** 2 + 1 / 12), rel=0.01)
    assert f.mean() == pytest.approx(mean, abs=5 * 2.0 / math.sqrt(n))  # 5 standard errors of the mean
    # read + shot noise: variance read² + S / gain, gain = full well / 255
    cam = Camera(o, flat, seed=1, read_noise_grey=2.0, full_well_e=20000.0)
    f = cam.render((0.0, 0.0, 0.0, 0.0), 1).astype(float)
    expected = math.sqrt(2.0 ** 2 + mean / (20000.0 / 255.0))
    assert cam.noise_sigma_grey(mean) == pytest.approx(expected, rel=1e-6)
    assert f.std() == pytest.approx(math.hypot(expected, math.sqrt(1 / 12)), rel=0.01)
    # successive frames' noise is uncorrelated (the bank is read at a new offset and sign)
    g = cam.render((0.0, 0.0, 0.0, 0.0), 2).astype(float)
    r = np.corrcoef((f - mean).ravel(), (g - mean).ravel())[0, 1]
    assert abs(r) < 5 / math.sqrt(n)  # 5 standard errors of a zero correlation


def test_bad_requests_name_the_field():
    cam = Camera(optics.objective("20X"), scene.uniform(0.5), seed=0)
    with pytest.raises(InputError, match="pose"):
        cam.render((0.0, 0.0, 0.0), 0)
    with pytest.raises(InputError, match="pose"):
        cam.render((0.0, float("nan"), 0.0, 0.0), 0)
    with pytest.raises(InputError, match="frame_index"):
        cam.render((0.0, 0.0, 0.0, 0.0), -1)
    with pytest.raises(InputError, match=r"rois\[1\]"):
        cam.render((0.0, 0.0, 0.0, 0.0), 0, rois=[(0, 0, 4, 4), (0, 0, 0, 4)])
    with pytest.raises(InputError, match="seed"):
        Camera(optics.objective("20X"), scene.uniform(0.5), seed=-1)
    with pytest.raises(InputError, match="white_grey"):
        Camera(optics.objective("20X"), scene.uniform(0.5), seed=0, white_grey=250.0)


def test_window_follows_the_stage_without_moving_the_texture():
    """Re-rasterizing a new window keeps the part's texture in place (the tracker must not see a jump)."""
    o = optics.objective("500X")
    a = _quiet(o, scene.electrostatic_column())
    b = _quiet(o, scene.electrostatic_column())
    px = o.object_pixel_m[0]
    far = (300.25 * px, -200.5 * px, 0.0, 0.0)
    a.render((0.0, 0.0, 0.0, 0.0), 0)
    a.render((150 * px, -100 * px, 0.0, 0.0), 0)
    fa = a.expected_grey(far)  # reached through two window moves
    fb = b.expected_grey(far)  # rasterized directly
    assert a.rasterizations >= 2 and b.rasterizations == 1
    # a different window gives the same texture up to OpenCV's 1/32-cell interpolation grid: 0.5 grey
    assert np.abs(fa - fb).max() < 0.5


# ---------------------------------------------------------------- the camera mount
MOUNTS = [(90.0, "none"), (30.0, "none"), (0.0, "horizontal"), (0.0, "vertical")]


def _mounted(name, rot_deg, flip):
    import dataclasses
    return dataclasses.replace(optics.objective(name), camera_rotation_rad=math.radians(rot_deg), camera_flip=flip)


@pytest.mark.parametrize("rot_deg, flip", MOUNTS)
def test_rendered_dots_land_where_the_mounted_projection_says(rot_deg, flip):
    o = _mounted("100X", rot_deg, flip)
    px = o.object_pixel_m[0]
    centres = np.array([[0.0, 0.0], [60 * px, 35 * px], [-90 * px, 50 * px], [70 * px, -80 * px]])
    cam = _quiet(o, _dots_scene(centres, 1.2 * px))
    black = cam.black_level_grey + 0.1 * cam.white_grey
    for pose in ((3.3 * px, -7.1 * px, 0.0, 0.0), (-11.6 * px, 4.2 * px, 0.0, 0.05)):
        frame = cam.render(pose, 1)
        grey = cam.expected_grey(pose)
        pix, _ = project_part_points(centres, pose, o.magnification, o.pixel_pitch_m, o.image_size, **o.mount)
        square, _ = project_part_points(centres, pose, o.magnification, o.pixel_pitch_m, o.image_size)
        assert np.abs(pix - square).max() > 10  # the mount moves the dots (the test can fail)
        for col, row in pix:
            c, r = _centroid(frame, col, row, background=black)
            assert abs(c - col) < 0.05 and abs(r - row) < 0.05, (pose, col, row, c, r)
            c, r = _centroid(grey, col, row, background=black)
            assert abs(c - col) < 0.01 and abs(r - row) < 0.01, (pose, col, row, c, r)
        rois = [(100, 100, 40, 40), (301, 207, 48, 48), (600, 440, 48, 48)]
        part = cam.render(pose, 1, rois=rois)
        m = _mask(frame.shape, rois)
        np.testing.assert_array_equal(part[m], frame[m])


@pytest.mark.parametrize("flip, axis", [("horizontal", 1), ("vertical", 0)])
def test_a_flipped_camera_sees_the_mirror_image(flip, axis):
    """Pure translation: the square camera resamples by warpAffine, the flipped one by remap; the images
    must be mirrors of each other (to OpenCV's 1/32-sample interpolation grid, 0.5 grey)."""
    col = scene.electrostatic_column()
    square = _quiet(optics.objective("200X"), col)
    flipped = _quiet(_mounted("200X", 0.0, flip), col)
    px = square.object_pixel_m[0]
    pose = (2.37 * px, -1.61 * px, 0.0, 0.0)
    a, b = square.expected_grey(pose), flipped.expected_grey(pose)
    assert np.abs(a - b).max() > 20  # not symmetric by itself
    assert np.abs(np.flip(a, axis=axis) - b).max() < 0.5


# ---------------------------------------------------------------- bit depth
def test_a_12_bit_frame_is_16_times_the_8_bit_frame():
    o, col, pose = optics.objective("100X"), scene.electrostatic_column(), (1e-6, -2e-6, 0.0, 0.0)
    c8 = Camera(o, col, seed=3, read_noise_grey=2.0)
    c12 = Camera(o, col, seed=3, read_noise_grey=32.0, bit_depth=12)  # the same noise relative to the scale
    f8, f12 = c8.render(pose, 2), c12.render(pose, 2)
    assert f8.dtype == np.uint8 and f12.dtype == np.uint16
    assert (c12.white_grey, c12.black_level_grey, c12.full_scale_grey) == (3200.0, 160.0, 4095.0)
    assert c12.gain_e_per_grey == pytest.approx(c8.gain_e_per_grey / 16, rel=1e-15)
    np.testing.assert_array_equal(c12.expected_grey(pose), 16 * c8.expected_grey(pose))
    # per pixel round(16 g) / 16 - round(g) lies in [-17/32, 17/32]; its mean over 307200 pixels is ~0
    assert np.abs(f12 / 16.0 - f8).max() <= 17 / 32
    assert f12.mean() / 16 == pytest.approx(f8.mean(), abs=0.01)
    assert f12.max() <= 4095 and f12.std() > 16 * 10


@pytest.mark.parametrize("bits, dtype", [(8, np.uint8), (10, np.uint16), (12, np.uint16), (16, np.uint16)])
def test_frames_saturate_at_the_bit_depth(bits, dtype):
    full = 2 ** bits - 1
    cam = Camera(optics.objective("20X"), scene.uniform(1.0), seed=0, read_noise_grey=0.05 * full,
                 full_well_e=None, bit_depth=bits, white_grey=0.97 * full, black_level_grey=0.02 * full)
    f = cam.render((0.0, 0.0, 0.0, 0.0), 0)
    assert f.dtype == dtype and int(f.max()) == full  # the mean sits 1 % under full scale: noise clips
    rois = cam.render((0.0, 0.0, 0.0, 0.0), 0, rois=[(10, 10, 20, 20)])
    assert rois.dtype == dtype and np.array_equal(rois[10:30, 10:30], f[10:30, 10:30])
    with pytest.raises(InputError, match=f"<= {full}"):
        Camera(optics.objective("20X"), scene.uniform(1.0), seed=0, bit_depth=bits, white_grey=full)
    with pytest.raises(InputError, match="bit_depth = 14"):
        Camera(optics.objective("20X"), scene.uniform(1.0), seed=0, bit_depth=14)


# ---------------------------------------------------------------- exposure
def _moving_record(v_px_s, direction_rad, px_m, n=11, period_s=1 / 30):
    """A stage record over one frame period moving the image at v px/s along ``direction`` (column, row),
    ending at the origin."""
    t = np.linspace(0.0, period_s, n)
    u = np.array([math.cos(direction_rad), math.sin(direction_rad)])
    poses = np.zeros((n, 4))
    poses[:, 0] = v_px_s * u[0] * px_m * (t - t[-1])   # +column = +X_T
    poses[:, 1] = -v_px_s * u[1] * px_m * (t - t[-1])  # +row = -Y_T
    return t, poses, u


def _moments(img, background):
    w = np.clip(img.astype(float) - background, 0.0, None)
    rr, cc = np.mgrid[:img.shape[0], :img.shape[1]]
    m = w.sum()
    mean = np.array([(w * cc).sum(), (w * rr).sum()]) / m
    d = np.stack((cc - mean[0], rr - mean[1]))
    cov = np.einsum("iyx,jyx,yx->ij", d, d, w) / m
    return mean, cov


@pytest.mark.parametrize("v_px_s, exposure_s, direction_rad", [(300.0, 0.02, 0.0), (900.0, 0.03, 0.5)])
def test_motion_blur_streak_is_speed_times_exposure(v_px_s, exposure_s, direction_rad):
    o = optics.objective("100X")
    px = o.object_pixel_m[0]
    dot = _dots_scene([[0.0, 0.0]], 0.8 * px, amplitude=0.8, background=0.05)
    cam = _quiet(o, dot, exposure_s=exposure_s, bit_depth=16)  # 16 bits: the streak's faint ends are not rounded off
    background = cam.black_level_grey + 0.05 * cam.white_grey
    t, poses, u = _moving_record(v_px_s, direction_rad, px)
    motion = cam.exposure_motion(t, poses, t[-1])
    length = v_px_s * exposure_s  # 6 px and 27 px
    assert 1 + 4 * length <= len(motion) <= 2 + 4 * length  # one sample per quarter pixel
    np.testing.assert_allclose(motion[-1], poses[-1], atol=1e-15)
    streak = cam.render(poses[-1], 1, motion=motion)
    (mean, cov), (mean0, cov0) = _moments(streak, background), _moments(cam.expected_grey(poses[-1]), background)
    # a uniform streak of length L adds L^2 / 12 to the variance along the motion, nothing across it
    along = math.sqrt(12 * (u @ cov @ u - u @ cov0 @ u))
    v = np.array([-u[1], u[0]])
    # Trapezoid samples h <= 1/4 px apart add h^2 / 6 < 0.011 px^2. The bilinear resampling adds t (1 - t)
    # samples^2 at sub-sample offset t: the static frame sits at t = 0, the streak averages over t, up to
    # 1/4 sample^2 = 1/16 px^2 more on either axis (the prefilter removes only its mean). Hence 1 % of the
    # length along the motion and 1/16 px^2 across it.
    assert along == pytest.approx(length, rel=0.01)
    assert v @ cov @ v == pytest.approx(v @ cov0 @ v, abs=1 / 16)
    # and it is centred half-way along the path that ends at the frame's pose
    np.testing.assert_allclose(mean, mean0 - 0.5 * length * u, atol=0.05)


def test_no_exposure_is_the_instantaneous_frame_bit_for_bit():
    o = optics.objective("100X")
    col = scene.electrostatic_column()
    cam, timed = Camera(o, col, seed=4), Camera(o, col, seed=4, exposure_s=0.01)
    px = o.object_pixel_m[0]
    t, poses, _ = _moving_record(300.0, 0.3, px)
    assert cam.exposure_motion(t, poses, t[-1]) is None  # exposure_s = 0: nothing to integrate
    pose = tuple(poses[-1])
    rois = [(100, 100, 40, 40), (300, 200, 40, 40)]
    for r in (None, rois):
        np.testing.assert_array_equal(cam.render(pose, 3, rois=r), cam.render(pose, 3, rois=r, motion=[pose]))
    # a stage at rest during the exposure: one sample, the instantaneous frame
    rest = np.tile(poses[-1], (len(t), 1))
    motion = timed.exposure_motion(t, rest, t[-1])
    assert motion.shape == (1, 4)
    np.testing.assert_array_equal(timed.render(pose, 3, motion=motion), cam.render(pose, 3))
    # exposure ROI frames equal the full exposure frame
    motion = timed.exposure_motion(t, poses, t[-1])
    full, part = timed.render(pose, 3, motion=motion), timed.render(pose, 3, rois=rois, motion=motion)
    m = _mask(full.shape, rois)
    np.testing.assert_array_equal(part[m], full[m])
    with pytest.raises(InputError, match="covering the exposure"):
        timed.exposure_motion(t[8:], poses[8:], t[-1])
    with pytest.raises(InputError, match="motion of shape"):
        cam.render(pose, 3, motion=np.zeros((2, 3)))


def _pupil_esf(o, dz_m, x_px):
    """The pupil camera's edge response at ``x_px`` (pixels from the edge): 1/2 plus the sine transform of
    the OTF along f_x times the pixel box, ``ESF(x) = 1/2 + ∫_0^fc OTF(f) sinc(f p) sin(2 π f x) / (π f) df``
    (the OTF is 0 beyond the cutoff fc = 2 NA / λ; ``sin(2 π f x) / (π f) = 2 x sinc(2 f x)``)."""
    from microservo.cosim.microscope import psf

    p = o.object_pixel_m[0]
    f = np.linspace(0.0, 1.0, 8001) * 2 * o.numerical_aperture / o.wavelength_m
    h = psf.otf(f, 0.0, dz_m, o.wavelength_m, o.numerical_aperture) * np.sinc(f * p)
    x = np.asarray(x_px, float)[:, None] * p
    return 0.5 + np.trapezoid(h * 2 * x * np.sinc(2 * f * x), f, axis=1)


@pytest.mark.parametrize("dz_dof", [0.0, 1.0, 3.0])
def test_pupil_psf_renders_the_pupils_edge_response(dz_dof):
    o = optics.objective("100X")
    d = o.depth_of_field_m
    px = o.object_pixel_m[0]
    cam = _quiet(o, EDGE, psf="pupil")
    img = cam.expected_grey((0.3 * px, 0.0, -dz_dof * d, 0.0))
    row = img[200:280].astype(float).mean(axis=0)
    lo, hi = cam.black_level_grey + 0.2 * cam.white_grey, cam.black_level_grey + 0.8 * cam.white_grey
    c = (o.image_size[0] - 1) / 2.0 + 0.3  # the edge: the part's x = 0 with the stage at +0.3 px
    cols = np.arange(round(c) - 40, round(c) + 41)
    want = lo + (hi - lo) * _pupil_esf(o, dz_dof * d, cols - c)
    # within 0.5 % of the step out of focus; in focus 2 % at the two pixels beside the edge, whose
    # values the raster's one-sample edge ramp and the bilinear resampling change with the sub-sample
    # position (the compensation removes only their mean blur)
    tol = 0.02 if dz_dof == 0.0 else 0.005
    assert np.max(np.abs(row[cols] - want)) < tol * (hi - lo), np.max(np.abs(row[cols] - want))
    # defocus is symmetric: the same frame 1 Δ on the other side of focus
    other = cam.expected_grey((0.3 * px, 0.0, dz_dof * d, 0.0))
    np.testing.assert_allclose(other, img, atol=0.02)


def test_pupil_psf_keeps_roi_equal_to_full_frame_and_the_scene_mean():
    o = optics.objective("100X")
    col = scene.electrostatic_column()
    gauss = Camera(o, col, seed=4)
    pupil = Camera(o, col, seed=4, psf="pupil")
    rois = [(0, 0, 48, 48), (301, 207, 48, 48), (600, 440, 48, 48)]
    m = _mask((o.image_size[1], o.image_size[0]), rois)
    for k, z in enumerate((0.0, 6e-6, -20e-6)):
        full = pupil.render((0.0, 0.0, z, 0.0), k)
        part = pupil.render((0.0, 0.0, z, 0.0), k, rois=rois)
        np.testing.assert_array_equal(part[m], full[m])
        # both models keep the scene's mean grey (OTF(0) = 1): within 0.1 grey level
        assert float(pupil.expected_grey((0.0, 0.0, z, 0.0)).mean()) == pytest.approx(
            float(gauss.expected_grey((0.0, 0.0, z, 0.0)).mean()), abs=0.1)
    with pytest.raises(InputError, match="psf = 'airy'"):
        Camera(o, col, seed=4, psf="airy")
