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
