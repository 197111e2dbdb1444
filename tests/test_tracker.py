"""SSD tracker: sub-pixel accuracy, rotation, pyramid, lost flags, texture refusal, ROI windows."""
import numpy as np
import pytest

from microservo.controllers.projection import part_from_pixels, project_part_points
from microservo.cosim.microscope.camera import Camera
from microservo.cosim.microscope.optics import objective
from microservo.cosim.microscope.scene import electrostatic_column
from microservo.cosim.vision.tracker import SSDTracker, TrackResult
from microservo.errors import TrackerError

H, W = 200, 240
SIGMA_GREY = 2.0  # the read noise of the accuracy goal


def periodic_texture(seed: int, shape=(H, W), blur_px: float = 1.5, contrast_grey: float = 40.0) -> np.ndarray:
    """Seeded band-limited periodic texture (float grey levels about 128) held as its spectrum."""
    rng = np.random.default_rng(seed)
    spec = np.fft.fft2(rng.normal(size=shape))
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.fftfreq(shape[1])[None, :]
    spec *= np.exp(-2 * (np.pi * blur_px) ** 2 * (fx ** 2 + fy ** 2))  # Gaussian blur
    img = np.real(np.fft.ifft2(spec))
    return spec * (contrast_grey / img.std())


def shifted_frame(spec, shift_px, rng, sigma_grey=SIGMA_GREY) -> np.ndarray:
    """The texture moved by ``shift_px`` = (d_col, d_row), exactly (Fourier shift theorem), + noise, uint8."""
    fy = np.fft.fftfreq(spec.shape[0])[:, None]
    fx = np.fft.fftfreq(spec.shape[1])[None, :]
    img = 128 + np.real(np.fft.ifft2(spec * np.exp(-2j * np.pi * (fx * shift_px[0] + fy * shift_px[1]))))
    if sigma_grey:
        img = img + rng.normal(0, sigma_grey, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def texture():
    return periodic_texture(7)


POINTS = np.array([[60.3, 50.0], [170.0, 60.7], [120.5, 100.2], [60.0, 150.0], [180.0, 150.0]])


def test_recovers_subpixel_shifts_with_noise(texture):
    rng = np.random.default_rng(11)
    tr = SSDTracker()
    f0 = shifted_frame(texture, (0, 0), rng)
    tr.select(f0, POINTS)
    errs, resid = [], []
    for _ in range(20):
        d = rng.uniform(-8, 8, 2)
        res = tr.track(shifted_frame(texture, d, rng), predicted=POINTS)
        assert not res.lost.any()
        errs.append(res.positions - (POINTS + d))
        resid.append(res.residuals)
    rms = np.sqrt(np.mean(np.square(errs)))
    # Noise of sigma = 2 grey levels in both template and frame over a 16x16 template with
    # RMS gradient ~13 grey/px gives a Cramer-Rao error ~ sqrt(2) * 2 / sqrt(256 * 170) = 0.014 px
    # per axis; bilinear interpolation adds a little. 0.03 px is the goal.
    assert rms < 0.03, rms
    # Residual floor: two sigma = 2 noises after the 0.8 px pre-smoothing, which divides
    # white-noise variance by 4 pi 0.8^2 = 8.0: 2 sigma^2 / 8.0 = 1.0 grey^2. Bilinear
    # interpolation of this texture at fractional shifts adds a few grey^2 (measured median 2.9).
    assert 0.8 < np.min(resid) and np.median(resid) < 8.0


def test_prediction_lets_large_motion_through_a_small_window(texture):
    rng = np.random.default_rng(3)
    tr = SSDTracker(search_radius_px=3)
    tr.select(shifted_frame(texture, (0, 0), rng), POINTS)
    d = np.array([23.4, -17.8])  # far beyond the window without a prediction
    res = tr.track(shifted_frame(texture, d, rng), predicted=POINTS + d + [1.6, -2.1])
    assert not res.lost.any()
    # One frame, ten coordinates: each within 4 sigma of the ~0.015 px noise error above.
    np.testing.assert_allclose(res.positions, POINTS + d, atol=0.06)


def test_pyramid_reaches_search_radius_times_two_to_the_levels(texture):
    rng = np.random.default_rng(4)
    pts = np.array([[120.0, 100.0], [100.0, 90.0]])
    tr = SSDTracker(search_radius_px=4, pyramid_levels=3)  # reach 4 * 4 = 16 px
    tr.select(shifted_frame(texture, (0, 0), rng), pts)
    d = np.array([-13.3, 11.6])
    res = tr.track(shifted_frame(texture, d, rng))
    assert not res.lost.any()
    np.testing.assert_allclose(res.positions, pts + d, atol=0.06)  # same noise bound as above
    single = SSDTracker(search_radius_px=4)
    single.select(shifted_frame(texture, (0, 0), rng), pts)
    assert np.abs(single.track(shifted_frame(texture, d, rng)).positions - (pts + d)).max() > 1.0


def rotated_frame(spec, theta, shift, rng, rects, scale=1.0, gain=1.0, offset=0.0):
    """The texture turned by theta (rad, +column towards +row) and scaled by ``scale`` about the image
    centre and moved, lit by ``gain`` and ``offset``, rendered only inside ``rects`` (x0, y0, w, h),
    zero elsewhere.

    Exact: the periodic texture's Fourier series (its terms above 1e-3 of the largest)
    summed at the back-rotated points, no interpolation.
    """
    c0 = np.array([(W - 1) / 2, (H - 1) / 2])
    mask = np.zeros((H, W), bool)
    for x0, y0, w, h in rects:
        mask[y0:y0 + h, x0:x0 + w] = True
    yy, xx = np.nonzero(mask)
    qx, qy = xx - c0[0] - shift[0], yy - c0[1] - shift[1]
    c, s = np.cos(theta), np.sin(theta)
    px, py = (c * qx + s * qy) / scale + c0[0], (-s * qx + c * qy) / scale + c0[1]
    fy = np.fft.fftfreq(spec.shape[0])
    fx = np.fft.fftfreq(spec.shape[1])
    ky, kx = np.nonzero(np.abs(spec) > 1e-3 * np.abs(spec).max())
    coef = spec[ky, kx] / spec.size
    val = np.real(np.exp(2j * np.pi * (np.outer(px, fx[kx]) + np.outer(py, fy[ky]))) @ coef)
    img = np.zeros((H, W))
    img[mask] = gain * (128 + val) + offset + rng.normal(0, SIGMA_GREY, len(val))
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def smooth_texture():
    # A 64 px period (longer than any search window) keeps the Fourier series short.
    return periodic_texture(5, shape=(64, 64), blur_px=2.0, contrast_grey=50.0)


def test_rotation_mode_recovers_small_rotations(smooth_texture):
    rng = np.random.default_rng(8)
    pts = POINTS[[0, 2, 4]]
    rot, plain = SSDTracker(rotation=True), SSDTracker()
    context = [(int(x) - 12, int(y) - 12, 25, 25) for x, y in pts]  # template + gradient border
    f0 = rotated_frame(smooth_texture, 0.0, (0, 0), rng, context)
    rot.select(f0, pts)
    plain.select(f0, pts)
    theta, d = 0.06, np.array([1.7, -2.4])
    c0 = np.array([(W - 1) / 2, (H - 1) / 2])
    c, s = np.cos(theta), np.sin(theta)
    truth = (pts - c0) @ np.array([[c, s], [-s, c]]) + c0 + d
    frame = rotated_frame(smooth_texture, theta, d, rng, rot.windows(truth))
    r = rot.track(frame, predicted=truth)
    p = plain.track(frame, predicted=truth)
    assert not r.lost.any()
    # The translation-only fit is biased by the unmodelled rotation; the rigid fit is not:
    # its error stays at the noise level (0.03 px per coordinate, as above, with a lower
    # gradient texture) and its angle within 0.01 rad (noise / template radius ~ 0.02 / 5 px, x2.5).
    assert np.abs(r.positions - truth).max() < 0.05
    np.testing.assert_allclose(r.angles_rad, theta, atol=0.01)
    assert np.sqrt(np.mean((r.positions - truth) ** 2)) < np.sqrt(np.mean((p.positions - truth) ** 2))
    np.testing.assert_array_equal(p.angles_rad, 0.0)


def test_feature_leaving_the_frame_is_lost_and_others_are_not(texture):
    rng = np.random.default_rng(5)
    tr = SSDTracker()
    tr.select(shifted_frame(texture, (0, 0), rng), POINTS)
    pred = POINTS.copy()
    pred[3] = [5.0, 150.0]  # window reaches past column 0
    frame = shifted_frame(texture, (0, 0), rng)
    res = tr.track(frame, predicted=pred)
    np.testing.assert_array_equal(res.lost, [False, False, False, True, False])
    assert np.isnan(res.residuals[3]) and np.isfinite(res.residuals[[0, 1, 2, 4]]).all()
    np.testing.assert_array_equal(res.positions[3], pred[3])
    x0, y0, w, h = tr.windows(pred)[3]
    assert x0 < 0
    e = tr.error(POINTS, deadband_px=0.5)
    assert np.isnan(e[3]).all() and (e[[0, 1, 2, 4]] == 0).all()  # within 0.5 px: deadband


def test_wrong_template_is_lost_by_residual(texture):
    rng = np.random.default_rng(6)
    tr = SSDTracker(lost_residual=100.0)
    tr.select(shifted_frame(texture, (0, 0), rng), POINTS)
    other = shifted_frame(periodic_texture(99), (0, 0), rng)  # a different scene entirely
    res = tr.track(other)
    assert res.lost.all()
    # Two independent textures of 40 grey RMS differ by ~ 2 * 40^2 = 3200 grey^2; SSD search
    # picks the best of ~400 shifts, still far above 100.
    assert (res.residuals > 300).all()


def test_flat_template_refused_with_numbers(texture):
    rng = np.random.default_rng(1)
    frame = shifted_frame(texture, (0, 0), rng)
    frame[30:80, 120:200] = 90  # a flat patch around (160, 55)
    tr = SSDTracker(min_texture=10.0)
    with pytest.raises(TrackerError) as info:
        tr.select(frame, [[60.0, 50.0], [160.4, 55.0]])
    msg = str(info.value)
    assert "feature 1" in msg and "(160.40, 55.00)" in msg and "min_texture=10" in msg
    assert "eigenvalue" in msg and " 0 (grey/px)^2" in msg
    assert tr.n_features == 0  # nothing half-selected


def test_automatic_selection_spreads_strong_corners(texture):
    rng = np.random.default_rng(2)
    frame = shifted_frame(texture, (0, 0), rng)
    frame[:, :100] = 100  # the left part is flat: corners must come from the right part
    tr = SSDTracker()
    pts = tr.select(frame, n=5)
    assert pts.shape == (5, 2)
    assert (pts[:, 0] > 100).all()
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=2) + 1e9 * np.eye(5)
    assert dist.min() >= 16  # at least one template apart
    margin = tr._window_half()
    assert (pts >= margin).all() and (pts[:, 0] <= W - 1 - margin).all() and (pts[:, 1] <= H - 1 - margin).all()
    res = tr.track(frame)
    np.testing.assert_allclose(res.positions, pts, atol=1e-9)  # same frame: LK stops at once


def test_roi_only_frame_gives_identical_result(texture):
    rng = np.random.default_rng(9)
    for kwargs in ({}, {"rotation": True}, {"pyramid_levels": 2}):
        tr = SSDTracker(**kwargs)
        tr.select(shifted_frame(texture, (0, 0), rng), POINTS[[0, 2]] if kwargs.get("pyramid_levels") else POINTS)
        pred = tr.positions + [0.4, -0.3]
        full = shifted_frame(texture, (2.3, -1.6), rng)
        roi = np.zeros_like(full)
        for x0, y0, w, h in tr.windows(pred):
            roi[y0:y0 + h, x0:x0 + w] = full[y0:y0 + h, x0:x0 + w]
        state = (tr._positions.copy(), tr._angles.copy())
        a = tr.track(full, predicted=pred)
        tr._positions, tr._angles = state
        b = tr.track(roi, predicted=pred)
        for name in ("positions", "residuals", "lost", "angles_rad"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{kwargs} {name}")


def test_track_result_is_frozen(texture):
    rng = np.random.default_rng(0)
    tr = SSDTracker()
    tr.select(shifted_frame(texture, (0, 0), rng), POINTS)
    res = tr.track(shifted_frame(texture, (0.5, 0.5), rng))
    assert isinstance(res, TrackResult)
    with pytest.raises(ValueError):
        res.positions[0, 0] = 1.0
    with pytest.raises(AttributeError):
        res.lost = None


@pytest.mark.parametrize("kwargs, field", [({"template_size": 2}, "template_size"),
                                           ({"search_radius_px": 0}, "search_radius_px"),
                                           ({"lost_residual": -1}, "lost_residual"),
                                           ({"min_texture": float("nan")}, "min_texture"),
                                           ({"template_size": 8, "pyramid_levels": 3}, "pyramid_levels")])
def test_bad_parameters_name_the_field(kwargs, field):
    with pytest.raises(TrackerError, match=field):
        SSDTracker(**kwargs)


def test_bad_calls_are_clear(texture):
    rng = np.random.default_rng(0)
    frame = shifted_frame(texture, (0, 0), rng)
    tr = SSDTracker(max_features=2)
    with pytest.raises(TrackerError, match="no features selected"):
        tr.track(frame)
    with pytest.raises(TrackerError, match="max_features=2"):
        tr.select(frame, POINTS)
    with pytest.raises(TrackerError, match=r"feature 0 at \(3.00, 50.00\) px is too close to the border"):
        tr.select(frame, [[3.0, 50.0]])
    with pytest.raises(TrackerError, match="frame has shape"):
        tr.select(np.zeros((4, 4, 3), np.uint8), [[1.0, 1.0]])
    tr.select(frame, POINTS[:2])
    with pytest.raises(TrackerError, match=r"predicted has shape \(3, 2\)"):
        tr.track(frame, predicted=POINTS[:3])
    with pytest.raises(TrackerError, match="desired_px"):
        tr.error(np.zeros((5, 2)))


# ---------------------------------------------------------------- on the camera model's frames
class Rig:
    """Camera at one objective looking at the electrostatic column, sigma = 2 grey (no shot noise)."""

    def __init__(self, name: str, seed: int = 0):
        self.opt = objective(name)
        self.cam = Camera(self.opt, electrostatic_column(seed), seed=seed, read_noise_grey=SIGMA_GREY,
                          full_well_e=None)
        self.pix = np.array(self.opt.object_pixel_m)
        self.frame0 = self.cam.render(np.zeros(4), 0)

    def pose(self, shift_px, theta=0.0):
        """Stage pose moving the image by shift_px (+column = +X_T, +row = -Y_T)."""
        return np.array([shift_px[0] * self.pix[0], -shift_px[1] * self.pix[1], 0.0, theta])

    def truth(self, pts0, pose):
        o = self.opt
        part = part_from_pixels(pts0, np.zeros(4), o.magnification, o.pixel_pitch_m, o.image_size)
        return project_part_points(part, pose, o.magnification, o.pixel_pitch_m, o.image_size)[0]


@pytest.fixture(scope="module")
def rig100():
    return Rig("100X")


@pytest.mark.parametrize("name", ["100X", "500X"])
def test_rendered_frames_subpixel_shifts(name, rig100):
    rig = rig100 if name == "100X" else Rig(name)
    tr = SSDTracker()
    pts = tr.select(rig.frame0, n=5)
    rng = np.random.default_rng(21)
    errs = []
    for k in range(1, 16):
        pose = rig.pose(rng.uniform(-8, 8, 2))
        res = tr.track(rig.cam.render(pose, k, rois=tr.windows(pts)), predicted=pts)
        assert not res.lost.any()
        errs.append(res.positions - rig.truth(pts, pose))
    rms = np.sqrt(np.mean(np.square(errs)))
    # bench/bench_tracker.py measures 0.014 px (100X) and 0.023 px (500X, softer texture) RMS
    # over 100 frames; the issue's goal of 0.03 px bounds both with room for 15 frames' scatter.
    assert rms < 0.03, rms


def test_rendered_frames_rotation(rig100):
    rig = rig100
    rot, plain = SSDTracker(rotation=True), SSDTracker()
    pts = rot.select(rig.frame0, n=5)
    plain.select(rig.frame0, pts)
    theta = -0.05  # stage angle (counter-clockwise seen from above); the image turns by +0.05
    pose = rig.pose((1.3, -0.7), theta)
    truth = rig.truth(pts, pose)
    frame = rig.cam.render(pose, 1)
    r, p = rot.track(frame, predicted=truth), plain.track(frame, predicted=truth)
    assert not r.lost.any()
    # Image rows point down (Y_C = -Y_T), so a stage turn of theta is -theta in (column, row).
    np.testing.assert_allclose(r.angles_rad, -theta, atol=0.01)  # noise / template radius, x2.5
    assert np.abs(r.positions - truth).max() < 0.05  # noise level, as for shifts
    assert np.sqrt(np.mean((r.positions - truth) ** 2)) < np.sqrt(np.mean((p.positions - truth) ** 2))


def test_rendered_roi_frame_gives_identical_result(rig100):
    rig = rig100
    tr = SSDTracker()
    pts = tr.select(rig.frame0, n=5)
    pose = rig.pose((3.4, -5.1))
    pred = pts + (3.0, -5.0)
    full = tr.track(rig.cam.render(pose, 7), predicted=pred)
    roi = tr.track(rig.cam.render(pose, 7, rois=tr.windows(pred)), predicted=pred)
    for name in ("positions", "residuals", "lost"):
        np.testing.assert_array_equal(getattr(full, name), getattr(roi, name))


def test_rendered_feature_leaving_the_frame_is_lost(rig100):
    rig = rig100
    tr = SSDTracker()
    pts = tr.select(rig.frame0, n=5)
    w = rig.opt.image_size[0]
    i = int(np.argmax(pts[:, 0]))  # the right-most feature
    shift = np.array([w - 1 - pts[i, 0] + 3.0, 0.0])  # puts it 3 px past the right edge
    pose = rig.pose(shift)
    truth = rig.truth(pts, pose)
    res = tr.track(rig.cam.render(pose, 2), predicted=truth)
    assert res.lost[i]
    inside = truth[:, 0] < w - 1 - 20  # features still well inside are tracked
    assert not res.lost[inside].any() and inside.any()
    assert np.abs(res.positions[inside] - truth[inside]).max() < 0.06


# ---------------------------------------------------------------- bit depth
def test_thresholds_scale_with_the_full_scale():
    t8, t12 = SSDTracker(), SSDTracker(full_scale_grey=4095)
    assert (t8.lost_residual, t8.min_texture, t8.lk_first_residual) == (400.0, 10.0, 100.0)
    assert (t12.lost_residual, t12.min_texture, t12.lk_first_residual) == (400.0 * 256, 10.0 * 256, 100.0 * 256)
    with pytest.raises(TrackerError, match="full_scale_grey"):
        SSDTracker(full_scale_grey=0.0)


def test_a_12_bit_sequence_tracks_as_well_as_the_8_bit_one():
    """The same poses and the same noise (relative to the grey scale) rendered at 8 and 12 bits."""
    o = objective("100X")
    col = electrostatic_column(0)
    cams = {8: Camera(o, col, seed=3, read_noise_grey=SIGMA_GREY),
            12: Camera(o, col, seed=3, read_noise_grey=16 * SIGMA_GREY, bit_depth=12)}
    pix = np.array(o.object_pixel_m)
    out = {}
    for bits, cam in cams.items():
        tr = SSDTracker(full_scale_grey=2 ** bits - 1)
        frame0 = cam.render(np.zeros(4), 0)
        assert frame0.dtype == (np.uint8 if bits == 8 else np.uint16)
        pts = tr.select(frame0, n=5)
        part = part_from_pixels(pts, np.zeros(4), o.magnification, o.pixel_pitch_m, o.image_size)
        rng = np.random.default_rng(21)
        errs, resid = [], []
        for k in range(1, 21):
            s = rng.uniform(-8, 8, 2)
            pose = np.array([s[0] * pix[0], -s[1] * pix[1], 0.0, 0.0])
            res = tr.track(cam.render(pose, k, rois=tr.windows(pts)), predicted=pts)
            assert not res.lost.any()
            errs.append(res.positions - project_part_points(part, pose, o.magnification, o.pixel_pitch_m,
                                                            o.image_size)[0])
            resid.append(res.residuals)
        out[bits] = pts, np.array(errs), np.array(resid)
    np.testing.assert_array_equal(out[8][0], out[12][0])  # the same corners chosen
    rms8, rms12 = (float(np.sqrt(np.mean(out[b][1] ** 2))) for b in (8, 12))
    assert rms8 < 0.03 and rms12 == pytest.approx(rms8, abs=0.002)  # 12 bits: only finer rounding
    assert np.abs(out[12][1] - out[8][1]).max() < 0.01
    # residuals are in the frames' grey levels: 16^2 times the 8-bit ones (less the 8-bit rounding noise)
    ratio = np.median(out[12][2] / out[8][2])
    assert 200 < ratio < 260


# --------------------------------------------------------------------------- lamp drift, occlusion, similarity


def lit_frame(spec, shift_px, rng, gain=1.0, offset=0.0, ramp=(0.0, 0.0)):
    """:func:`shifted_frame` under another lamp: ``gain (128 + texture) + offset + ramp . (x, y) / size``."""
    fy = np.fft.fftfreq(spec.shape[0])[:, None]
    fx = np.fft.fftfreq(spec.shape[1])[None, :]
    img = 128 + np.real(np.fft.ifft2(spec * np.exp(-2j * np.pi * (fx * shift_px[0] + fy * shift_px[1]))))
    yy, xx = np.mgrid[0:spec.shape[0], 0:spec.shape[1]]
    img = gain * img + offset + ramp[0] * xx / spec.shape[1] + ramp[1] * yy / spec.shape[0]
    img = img + rng.normal(0, SIGMA_GREY, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def test_zncc_is_not_biased_by_lamp_drift_and_flicker_where_ssd_is(texture):
    rng = np.random.default_rng(21)
    f0 = shifted_frame(texture, (0, 0), rng)
    zn, plain = SSDTracker(match="zncc"), SSDTracker()
    zn.select(f0, POINTS)
    plain.select(f0, POINTS)
    ez, ep, lost_p, gains = [], [], 0, []
    for _ in range(20):
        d = rng.uniform(-8, 8, 2)
        g, o = rng.uniform(0.8, 1.2), rng.uniform(-10, 10)
        f = lit_frame(texture, d, rng, g, o, rng.uniform(-10, 10, 2))
        r = zn.track(f, predicted=POINTS)
        p = plain.track(f, predicted=POINTS)
        assert not r.lost.any()
        ez.append(r.positions - (POINTS + d))
        gains.append(r.gains / g)  # fitted over true
        ep.append((p.positions - (POINTS + d))[~p.lost])
        lost_p += int(p.lost.sum())
    rms_z = np.sqrt(np.mean(np.square(ez)))
    rms_p = np.sqrt(np.mean(np.concatenate(ep) ** 2))
    # the same noise bound as a steady lamp (the gain and bias cost two of 256 degrees of freedom)
    assert rms_z < 0.03, rms_z
    # the fitted gain follows the lamp's; it reads low by the contrast that bilinear interpolation at a
    # sub-pixel offset smooths away (up to 5 % at half a pixel) and the 8-bit clipping of the brightest
    # texels under a gain of up to 1.2 (the ramp adds at most 0.4 grey levels across a template)
    gains = np.array(gains)
    assert np.all((gains > 0.85) & (gains < 1.01)), gains
    assert np.std(np.median(gains, axis=1)) < 0.03
    # plain SSD loses features or is pulled off by the lamp
    assert lost_p > 0 or rms_p > 5 * rms_z, (lost_p, rms_p)


def test_zncc_flags_an_occluded_template_and_one_leaving_the_frame(texture):
    rng = np.random.default_rng(22)
    zn = SSDTracker(match="zncc")
    zn.select(shifted_frame(texture, (0, 0), rng), POINTS)
    f = shifted_frame(texture, (0.4, -0.3), rng).copy()
    x, y = np.round(POINTS[2]).astype(int)
    f[y - 10:y + 11, x - 10:x + 11] = 120  # a flat occluder over feature 2's template
    r = zn.track(f, predicted=POINTS + (0.4, -0.3))
    assert r.lost.tolist() == [False, False, True, False, False]
    assert r.gains[2] < 0.5  # a flat patch is the template at a gain near 0
    other = periodic_texture(99)  # another texture in feature 2's place: not correlated with it
    g = shifted_frame(texture, (0.4, -0.3), rng).copy()
    g[y - 10:y + 11, x - 10:x + 11] = shifted_frame(other, (0, 0), rng)[y - 10:y + 11, x - 10:x + 11]
    assert zn.track(g, predicted=POINTS + (0.4, -0.3)).lost.tolist() == [False, False, True, False, False]
    # a template carried out of the frame is lost, not placed
    out = zn.track(shifted_frame(texture, (-70.0, 0.0), rng), predicted=POINTS + (-70.0, 0.0))
    assert out.lost[0] and out.lost[3]  # columns 60 - 70 < 0


def test_similarity_warp_recovers_rotation_and_scale(smooth_texture):
    rng = np.random.default_rng(23)
    pts = np.array([[20.5, 22.5], [44.5, 22.5], [20.5, 44.5], [44.5, 44.5]]) + np.array([(W - 64) / 2, (H - 64) / 2])
    sim, plain = SSDTracker(match="zncc", warp="similarity"), SSDTracker(match="zncc")
    context = [(int(x) - 14, int(y) - 14, 29, 29) for x, y in pts]
    f0 = rotated_frame(smooth_texture, 0.0, (0, 0), rng, context)
    sim.select(f0, pts)
    plain.select(f0, pts)
    c0 = np.array([(W - 1) / 2, (H - 1) / 2])
    for theta, scale in ((0.17, 1.05), (-0.17, 0.95)):  # about 10 degrees, 5 %
        d = np.array([1.2, -0.8])
        c, s = np.cos(theta), np.sin(theta)
        truth = scale * (pts - c0) @ np.array([[c, s], [-s, c]]) + c0 + d
        sim._angles[:], sim._scales[:] = 0.0, 1.0  # each case from the selection
        frame = rotated_frame(smooth_texture, theta, d, rng, sim.windows(truth) + plain.windows(truth),
                              scale=scale, gain=1.1, offset=-6.0)
        r = sim.track(frame, predicted=truth + rng.uniform(-1, 1, truth.shape))
        p = plain.track(frame, predicted=truth)
        assert not r.lost.any()
        # noise / template radius for the angle and the scale (x3), the noise level for the position
        np.testing.assert_allclose(r.angles_rad, theta, atol=0.015)
        np.testing.assert_allclose(r.scales, scale, atol=0.015)
        assert np.abs(r.positions - truth).max() < 0.06
        assert np.sqrt(np.mean((r.positions - truth) ** 2)) < 0.5 * np.sqrt(np.mean((p.positions - truth) ** 2))


@pytest.mark.parametrize("kwargs, field", [({"match": "ncc"}, "match"), ({"warp": "affine"}, "warp"),
                                           ({"min_correlation": 1.0}, "min_correlation")])
def test_bad_match_and_warp_name_the_field(kwargs, field):
    with pytest.raises(TrackerError, match=field):
        SSDTracker(**kwargs)


def test_the_scenario_picks_the_match_and_the_warp():
    from microservo.cosim import components
    from microservo.cosim import scenario as scenario_mod

    t = components.build_tracker(scenario_mod.load(None, []))
    assert (t.match, t.warp) == ("ssd", "translation")  # the paper's tracker, unchanged
    sc = scenario_mod.load(None, ['features.match="zncc"', 'controller.dofs=["x", "y", "theta"]'])
    t = components.build_tracker(sc)
    assert (t.match, t.warp) == ("zncc", "rigid")  # a theta servo gets the rotation-aware warp
    sc = scenario_mod.load(None, ['features.warp="similarity"'])
    assert components.build_tracker(sc).warp == "similarity"
