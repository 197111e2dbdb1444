"""The closed loop's fast paths compute what the plain paths compute: the tracker's
prediction-first LK (and its fall-back to the coarse search), StageFMU.step_samples
against step() calls, the camera's grouped ROI blocks against the full frame, and
the stacked windows (Camera.render_windows, SSDTracker.track_windows) against a frame holding
them, the camera's float affine against part_from_pixels, the LK loop's float stopping rules
against the array ones it replaced, and the ROI loop with and without the stack, all bit for bit."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from microservo.controllers.deadband import apply_deadband
from microservo.controllers.law import limit_velocity
from microservo.controllers.projection import part_from_pixels
from microservo.cosim import scenario
from microservo.cosim.loop.master import Master
from microservo.cosim.microscope import optics, scene
from microservo.cosim.microscope.camera import Camera
from microservo.cosim.vision import lk
from microservo.cosim.vision.tracker import SSDTracker
from microservo.errors import FMUParameterError, InputError, TrackerError
from microservo.fmus.stage import StageFMU

H, W = 160, 200
CV_CPU_AVX2 = 11  # OpenCV's CPU feature id of AVX2 (cv2.checkHardwareSupport)
POINTS = np.array([[50.3, 45.0], [140.0, 50.7], [100.5, 80.2], [55.0, 115.0], [150.0, 118.0]])


def texture_frame(shift_px, rng, sigma_grey=2.0, seed=7) -> np.ndarray:
    """Seeded band-limited periodic texture (40 grey RMS about 128) moved exactly by
    ``shift_px`` = (d_col, d_row) (Fourier shift), plus noise, as uint8."""
    g = np.random.default_rng(seed)
    spec = np.fft.fft2(g.normal(size=(H, W)))
    fy, fx = np.fft.fftfreq(H)[:, None], np.fft.fftfreq(W)[None, :]
    spec *= np.exp(-2 * (np.pi * 1.5) ** 2 * (fx ** 2 + fy ** 2))
    spec *= 40.0 / np.real(np.fft.ifft2(spec)).std()
    img = 128 + np.real(np.fft.ifft2(spec * np.exp(-2j * np.pi * (fx * shift_px[0] + fy * shift_px[1]))))
    return np.clip(np.round(img + rng.normal(0, sigma_grey, img.shape)), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(21)
    f0 = texture_frame((0, 0), rng)
    shifts = rng.uniform(-6, 6, (12, 2))
    return f0, shifts, [texture_frame(d, rng) for d in shifts]


def test_prediction_first_agrees_with_coarse_search_and_skips_it(frames):
    f0, shifts, fs = frames
    fast, plain = SSDTracker(), SSDTracker(lk_first=False)
    fast.select(f0, POINTS)
    plain.select(f0, POINTS)
    rng = np.random.default_rng(3)
    for d, f in zip(shifts, fs):
        pred = POINTS + d + rng.uniform(-0.3, 0.3, 2)  # a servo's prediction: a few tenths of a pixel off
        a, b = fast.track(f, predicted=pred), plain.track(f, predicted=pred)
        assert not a.lost.any() and not b.lost.any()
        # Both are LK on the same SSD surface from starts within a pixel of its minimum; each stops
        # once its update is under tolerance_px = 5e-3 px, so they agree to about that (2x margin).
        np.testing.assert_allclose(a.positions, b.positions, atol=1e-2)
        # the truth within the accuracy goal (4x the ~0.015 px noise error per coordinate)
        np.testing.assert_allclose(a.positions, POINTS + d, atol=0.06)
    assert fast.coarse_searches == 0
    assert plain.coarse_searches == len(shifts) * len(POINTS)


def test_prediction_off_by_pixels_falls_back_to_the_coarse_search(frames):
    f0, shifts, fs = frames
    tr = SSDTracker()
    tr.select(f0, POINTS)
    d = shifts[0]
    pred = POINTS + d + [5.0, -4.0]  # beyond LK's reach, inside the +-8 px search
    res = tr.track(fs[0], predicted=pred)
    assert not res.lost.any()
    assert tr.coarse_searches == len(POINTS)  # every feature went through the coarse search
    np.testing.assert_allclose(res.positions, POINTS + d, atol=0.06)  # as above


def test_prediction_first_reads_only_its_windows(frames):
    f0, shifts, fs = frames
    rng = np.random.default_rng(4)
    for good in (True, False):  # the fast path, and the fall-back
        tr = SSDTracker()
        tr.select(f0, POINTS)
        pred = POINTS + shifts[1] + (rng.uniform(-0.3, 0.3, 2) if good else [4.0, 4.0])
        roi = rng.integers(0, 256, (H, W)).astype(np.uint8)  # garbage outside the windows
        for x0, y0, w, h in tr.windows(pred):
            roi[y0:y0 + h, x0:x0 + w] = fs[1][y0:y0 + h, x0:x0 + w]
        ref = SSDTracker()
        ref.select(f0, POINTS)
        a, b = tr.track(roi, predicted=pred), ref.track(fs[1], predicted=pred)
        np.testing.assert_array_equal(a.positions, b.positions)  # exactly: the same pixels were read
        np.testing.assert_array_equal(a.residuals, b.residuals)
        assert (tr.coarse_searches == 0) == good


def test_lk_first_residual_is_validated():
    with pytest.raises(ValueError, match="lk_first_residual"):
        SSDTracker(lk_first_residual=-1.0)


def test_step_samples_equal_step_calls():
    rng = np.random.default_rng(1)
    with StageFMU() as a, StageFMU() as b:
        for k in range(6):
            v = rng.uniform(-4e-3, 4e-3, 4)
            kw = {"x_target": [0, 0, 20e-6 * k, 0], "mode": (0, 0, 1, 0)} if k >= 3 else {}
            ref = [a.step(1 / 300, v_cmd=v, **kw) for _ in range(10)]
            got = b.step_samples(1 / 300, 10, v_cmd=v, **kw)
            for name in ("x_true", "x_enc", "v", "following_error", "current", "saturated"):
                np.testing.assert_array_equal(getattr(got, name), [getattr(s, name) for s in ref])  # bit for bit
            np.testing.assert_array_equal(got.t_s, [s.time for s in ref])
            assert got.last.ticks == ref[-1].ticks and got.last.time == ref[-1].time == b.time
        assert np.abs(got.x_true[:, 2]).max() > 1e-6  # the Z position move did act
        assert not got.x_true.flags.writeable


def test_step_samples_c_loop_is_the_python_loop_bit_for_bit(monkeypatch):
    from microservo.native import fmi2_samples

    assert fmi2_samples.available()
    rng = np.random.default_rng(4)
    cmds = rng.uniform(-5e-3, 5e-3, (40, 4))
    runs = {}
    for native in (True, False):
        if not native:
            monkeypatch.setattr(fmi2_samples, "_FN", [None])
        with StageFMU({"x.i_max": 0.3}) as st:  # jogs, then position moves, at 7, 1 and 13 points a frame (X saturates)
            runs[native] = [st.step_samples(1 / 30 / n, n, v_cmd=cmds[k], x_target=cmds[k] * 4e-3,
                                            mode=(k // 10) % 2) for k in range(40) for n in (7, 1, 13)]
    for a, b in zip(runs[True], runs[False]):
        for name in ("t_s", "x_true", "x_enc", "v", "following_error", "current", "saturated"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert (a.last.time, a.last.ticks) == (b.last.time, b.last.ticks)
    assert any(r.saturated.any() for r in runs[True]) and np.ptp(runs[True][-1].x_true[:, 0]) > 0


@pytest.mark.parametrize("native", [True, False])
def test_a_failed_step_in_the_loop_names_the_fmus_message_and_keeps_the_time(monkeypatch, native):
    from microservo.errors import FMUError
    from microservo.native import fmi2_samples

    if not native:
        monkeypatch.setattr(fmi2_samples, "_FN", [None])
    with StageFMU() as st:
        st.step_samples(1e-3, 4, v_cmd=[1e-3, 0, 0, 0])
        with pytest.raises(FMUError, match="communicationStepSize = nan is invalid"):
            st.step_samples(float("nan"), 5)
        assert st.time == pytest.approx(4e-3, abs=1e-15)
        assert st.step_samples(1e-3, 2).t_s[-1] == pytest.approx(6e-3, abs=1e-15)  # and it goes on from there


@pytest.mark.parametrize("native", [True, False])
def test_a_failed_tick_read_after_the_steps_names_it_on_both_paths(monkeypatch, native):
    """The frame's closing fmi2GetInteger failing (here an unknown value reference) raises with the FMU's
    message on the C loop and the Python one alike, the steps before it taken."""
    from microservo.errors import FMUError
    from microservo.native import fmi2_samples

    if not native:
        monkeypatch.setattr(fmi2_samples, "_FN", [None])
    with StageFMU() as st:
        st.step_samples(1e-3, 2)
        good = st._vr_int_out[0]
        st._vr_int_out[0] = 9999
        with pytest.raises(FMUError, match="unknown Integer value reference 9999"):
            st.step_samples(1e-3, 3)
        st._vr_int_out[0] = good
        assert st.time == pytest.approx(5e-3, abs=1e-15)


@pytest.mark.parametrize("n", [0, -1, 2.5, True])
def test_step_samples_bad_n_names_it(n):
    with StageFMU() as s, pytest.raises(FMUParameterError, match="n = "):
        s.step_samples(1 / 300, n)


def test_roi_blocks_of_mixed_sizes_equal_the_full_frame():
    cam = Camera(optics.objective("100X"), scene.electrostatic_column(), seed=5)
    px = cam.object_pixel_m[0]
    rng = np.random.default_rng(2)
    for k, theta in enumerate((0.0, 0.0, 0.07)):
        pose = (rng.uniform(-20, 20) * px, rng.uniform(-20, 20) * px, 1e-6 * k, theta)
        # five 40x40 windows (one stack), one clipped at the bottom-right, two of another width
        rois = [(int(x), int(y), 40, 40) for x, y in rng.integers(0, 560, (5, 2)) % [600, 440]]
        rois += [(620, 460, 40, 40), (3, 7, 17, 9), (300, 200, 17, 30)]
        full = cam.render(pose, k)
        part = cam.render(pose, k, rois=rois)
        mask = np.zeros(full.shape, bool)
        for x, y, w, h in rois:
            mask[y:y + h, x:x + w] = True
        np.testing.assert_array_equal(part[mask], full[mask])
        assert not part[~mask].any()


# ---------------------------------------------------------------- the stacked ROI loop


def _windows_of(frame, wins):
    return np.stack([frame[y:y + h, x:x + w] for x, y, w, h in np.asarray(wins).tolist()])


@pytest.mark.parametrize("kw", [{}, {"bit_depth": 12}, {"full_well_e": None, "read_noise_grey": 0.0}])
def test_render_windows_equal_the_frames_windows(kw):
    cam = Camera(optics.objective("100X"), scene.electrostatic_column(), seed=5, **kw)
    px = cam.object_pixel_m[0]
    rng = np.random.default_rng(8)
    for k, theta in enumerate((0.0, 0.0, 0.05, -0.2)):
        pose = (rng.uniform(-30, 30) * px, rng.uniform(-30, 30) * px, 2e-6 * k, theta)
        wins = np.column_stack([rng.integers(0, 600, 5), rng.integers(0, 440, 5), np.full(5, 40), np.full(5, 40)])
        wins[1, :2] = wins[0, :2] + 7  # overlapping windows get the same pixels
        wins[2, :2] = (600, 440)  # touching the frame's edge
        got = cam.render_windows(pose, k + 1, wins)
        assert got.shape == (5, 40, 40) and got.dtype == cam.dtype
        np.testing.assert_array_equal(got, _windows_of(cam.render(pose, k + 1, rois=wins.tolist()), wins))
        np.testing.assert_array_equal(got, _windows_of(cam.render(pose, k + 1), wins))


def test_render_windows_of_a_mounted_camera_a_height_map_and_an_exposure():
    rng = np.random.default_rng(9)
    o = optics.objective("100X")
    mounted = Camera(dataclasses.replace(o, camera_rotation_rad=0.3, camera_flip="vertical"),
                     scene.electrostatic_column(), seed=2)
    tall = Camera(o, scene.FileSerration(seed=1), seed=4)
    moving = Camera(o, scene.electrostatic_column(), seed=3, exposure_s=0.01)
    wins = np.column_stack([rng.integers(0, 600, 4), rng.integers(0, 440, 4), np.full(4, 36), np.full(4, 36)])
    px = o.object_pixel_m[0]
    pose = (3.3 * px, -2.1 * px, 5e-6, 0.01)
    for cam in (mounted, tall):
        np.testing.assert_array_equal(cam.render_windows(pose, 4, wins), _windows_of(cam.render(pose, 4), wins))
    motion = np.array([[0.0, 0.0, 0.0, 0.0], [2 * px, px, 0.0, 0.0], [4 * px, 2 * px, 0.0, 0.0]])
    np.testing.assert_array_equal(moving.render_windows(motion[-1], 2, wins, motion=motion),
                                  _windows_of(moving.render(motion[-1], 2, motion=motion), wins))


@pytest.mark.parametrize("bad", [[[0, 0, 40, 40], [10, 10, 30, 40]], [[-1, 0, 40, 40]], [[610, 0, 40, 40]],
                                 [[0.5, 0, 40, 40]], [], [[0, 0, 0, 5]]])
def test_render_windows_refuses_windows_it_cannot_stack(bad):
    cam = Camera(optics.objective("100X"), scene.electrostatic_column(), seed=5)
    with pytest.raises(InputError, match="windows = "):
        cam.render_windows(np.zeros(4), 1, np.array(bad))


def _old_affine(cam, pose):
    """Camera._affine by its definition: part_from_pixels of three pixels."""
    o = cam.optics
    pts = part_from_pixels(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), pose, o.magnification, o.pixel_pitch_m,
                           o.image_size, **o.mount)
    dx, dy = cam.raster_pixel_m
    (x0, y0), (x1, y1), (x2, y2) = pts.tolist()
    j0, j1, j2, i0, i1, i2 = x0 / dx, x1 / dx, x2 / dx, -y0 / dy, -y1 / dy, -y2 / dy
    return np.array([[j1 - j0, j2 - j0, j0], [i1 - i0, i2 - i0, i0]])


@pytest.mark.parametrize("objective,rotation_deg,flip", [("100X", 0.0, "none"), ("20X", 17.0, "none"),
                                                         ("500X", -33.0, "vertical"), ("100X", 0.0, "horizontal")])
def test_camera_affine_on_floats_is_part_from_pixels_bit_for_bit(objective, rotation_deg, flip):
    sc = scenario.load(None, [f"optics.objective={objective}", f"camera.rotation_deg={rotation_deg}",
                              f"camera.flip={flip}"])
    with Master(sc) as m:
        cam = m.camera
    rng = np.random.default_rng(11)
    for _ in range(2000):
        pose = (rng.normal(0, 1e-4), rng.normal(0, 1e-4), rng.normal(0, 1e-5),
                rng.normal(0, 0.1) if rng.random() < 0.7 else 0.0)
        np.testing.assert_array_equal(cam._affine(pose), _old_affine(cam, pose))


@pytest.mark.parametrize("kw", [{}, {"match": "zncc"}, {"warp": "rigid"}, {"match": "zncc", "warp": "similarity"},
                                {"pyramid_levels": 2}, {"lk_first": False}])
def test_track_windows_equals_track_of_a_frame(frames, kw):
    f0, shifts, fs = frames
    a, b = SSDTracker(**kw), SSDTracker(**kw)
    a.select(f0, POINTS)
    b.select(f0, POINTS)
    rng = np.random.default_rng(12)
    for i, (d, f) in enumerate(zip(shifts, fs)):
        off = rng.uniform(-0.3, 0.3, 2) if i % 3 else rng.uniform(-5, 5, 2)  # near, and beyond LK's reach
        pred = POINTS + d + off
        wins = a.window_array(pred)
        if not all(x >= 0 and y >= 0 and x + w <= W and y + h <= H for x, y, w, h in wins.tolist()):
            continue
        ra = a.track_windows(_windows_of(f, wins), predicted=pred)
        b.windows(pred)
        rb = b.track(f, predicted=pred)
        for name in ("positions", "residuals", "lost", "angles_rad", "scales", "gains"):
            np.testing.assert_array_equal(getattr(ra, name), getattr(rb, name), err_msg=name)
            assert not getattr(ra, name).flags.writeable
        np.testing.assert_array_equal(a.positions, b.positions)
    assert a.coarse_searches == b.coarse_searches > 0


def test_track_windows_of_an_occluded_feature_is_lost_as_in_the_frame(frames):
    f0, shifts, fs = frames
    a, b = SSDTracker(), SSDTracker()
    a.select(f0, POINTS)
    b.select(f0, POINTS)
    pred = POINTS + shifts[2]
    f = fs[2].copy()
    x, y, w, h = a.window_array(pred)[3].tolist()
    f[y:y + h, x:x + w] = 90  # a flat occluder over feature 3
    ra = a.track_windows(_windows_of(f, a.window_array(pred)), predicted=pred)
    rb = b.track(f, predicted=pred)
    assert ra.lost.tolist() == rb.lost.tolist() == [False, False, False, True, False]
    np.testing.assert_array_equal(ra.positions, rb.positions)
    np.testing.assert_array_equal(a.positions, b.positions)
    with pytest.raises(TrackerError, match="stack has shape"):
        a.track_windows(np.zeros((2, 4, 4), np.uint8), predicted=pred)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32, np.float64])
def test_the_compiled_frame_step_is_the_portable_path_bit_for_bit(frames, monkeypatch, dtype):
    """The servo's usual setting (single level, SSD, translation, prediction first) by the compiled frame step
    (native.track_step, from the stack and from the frame) against the portable path (every kernel off):
    near predictions, ones beyond LK's reach (the coarse search), windows leaving the frame, an occluded
    feature (lost), every frame dtype, and the state after. Exact where OpenCV runs its AVX2 filter, whose
    float32 arithmetic the kernel's smoothing follows."""
    from microservo.native import lk_translation, ssd_search, track_step

    if not (cv2.useOptimized() and cv2.checkHardwareSupport(CV_CPU_AVX2)):
        pytest.skip("the kernel's smoothing is OpenCV's AVX2 arithmetic; elsewhere they agree to rounding")
    f0, shifts, fs = frames
    scale = {np.uint16: 16, np.float32: 1.25, np.float64: 0.75}.get(dtype, 1)
    full = 4095.0 if dtype == np.uint16 else 255.0
    a, b, c = (SSDTracker(full_scale_grey=full) for _ in range(3))  # compiled on a stack, portable, on the frame
    for t in (a, b, c):
        t.select((f0 * float(scale)).astype(dtype), POINTS)
    runs = []
    monkeypatch.setattr(track_step.TrackStep, "run", lambda self, *args, _f=track_step.TrackStep.run, **kw:
                        runs.append(1) or _f(self, *args, **kw))

    def portable(tracker, call, *args, **kw):
        with monkeypatch.context() as m:
            for module in (track_step, lk_translation, ssd_search):
                m.setattr(module, "_FN", [None])
            return getattr(tracker, call)(*args, **kw)

    rng = np.random.default_rng(13)
    outside = 0
    for i, (d, f) in enumerate(zip(shifts, fs)):
        pred = POINTS + d + (rng.uniform(-0.3, 0.3, 2) if i % 3 else rng.uniform(-5, 5, 2))
        if i == 7:
            pred[2] = (W - 12.0, 8.5)  # feature 2's window leaves the frame: lost, the general path
        f = (f * float(scale)).astype(dtype)
        if i == 4:
            x, y, w, h = a.window_array(pred)[1].tolist()
            f[y:y + h, x:x + w] = 90 * scale  # a flat occluder: feature 1 lost
        wins = a.window_array(pred)
        rc = c.track(f, predicted=pred)
        if not all(x >= 0 and y >= 0 and x + w <= W and y + h <= H for x, y, w, h in wins.tolist()):
            outside += 1
            rb = portable(b, "track", f, predicted=pred)
            ra = a.track(f, predicted=pred)
        else:
            ra = a.track_windows(_windows_of(f, wins), predicted=pred)
            rb = portable(b, "track_windows", _windows_of(f, b.window_array(pred)), predicted=pred)
        for name in ("positions", "residuals", "lost", "angles_rad", "scales", "gains"):
            np.testing.assert_array_equal(getattr(ra, name), getattr(rb, name), err_msg=name)
            np.testing.assert_array_equal(getattr(rc, name), getattr(rb, name), err_msg=name)
            assert not getattr(ra, name).flags.writeable and not getattr(rc, name).flags.writeable
        for name in ("_positions", "_angles", "_scales", "_lost"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
            np.testing.assert_array_equal(getattr(c, name), getattr(b, name), err_msg=name)
        assert rc.lost.any() == (i in (4, 7))
    assert outside >= 1 and a.coarse_searches == b.coarse_searches == c.coarse_searches > 0
    assert len(runs) >= 20  # the compiled step ran on the compiled side


def reference_refine_translation(patches, templates, gains, centres, iterations, tolerance_px, border_px=0,
                                 first_step_px=None, first_residual=math.inf):
    """lk.refine_translation as it was before its stopping rules went onto floats (the SSD path): the reference."""
    n = len(templates)
    t = math.isqrt(templates.shape[1])
    half = (t - 1) / 2.0
    lo = border_px  # first readable pixel of a patch
    hi_x = patches.shape[2] - 1 - border_px - t  # last top-left floor() whose +1 neighbour is readable
    hi_y = patches.shape[1] - 1 - border_px - t
    c = np.array(centres, dtype=float)  # a copy
    inside = np.ones(n, bool)
    conv = np.zeros(n, bool)
    res = np.full(n, np.nan)
    active = list(range(n))  # features still iterating
    tol2 = tolerance_px ** 2
    warped = np.empty((n, t, t), np.float32)
    flat_w = warped.reshape(n, -1)
    size = (t, t)
    for it in range(iterations):
        cl = c.tolist()
        k = []
        for j in active:
            x, y = cl[j]
            if lo <= math.floor(x - half) <= hi_x and lo <= math.floor(y - half) <= hi_y:
                cv2.getRectSubPix(patches[j], size, (x, y), warped[j], cv2.CV_32F)
                k.append(j)
            else:
                inside[j] = False
        if not k:
            break
        if len(k) == n:
            e = flat_w - templates
            dp = np.matmul(gains, e[:, :, None].astype(np.float64))[:, :, 0]
            res[:] = np.einsum("np,np->n", e, e) / e.shape[1]
            c -= dp
        else:
            ka = np.array(k)
            e = flat_w[ka] - templates[ka]
            dp = np.matmul(gains[ka], e[:, :, None].astype(np.float64))[:, :, 0]
            res[ka] = np.einsum("np,np->n", e, e) / e.shape[1]
            c[ka] -= dp
        moving = (np.einsum("nk,nk->n", dp, dp) >= tol2).tolist()
        for j, mv in zip(k, moving):
            if not mv:
                conv[j] = True
        if it == 0 and first_step_px is not None:
            far = ((np.abs(dp).max(axis=1) > first_step_px) | (res[k] > first_residual)).tolist()
            moving = [mv and not fa for mv, fa in zip(moving, far)]
        active = [j for j, mv in zip(k, moving) if mv]
        if not active:
            break
    res[~inside] = np.nan
    return c, res, inside, conv




@pytest.mark.parametrize("first", [None, (1.0, 400.0), (0.3, 50.0)])
def test_lk_loop_with_float_rules_equals_the_array_rules(first):
    rng = np.random.default_rng(13)
    t, n = 16, 7
    for trial in range(40):
        img = cv2.GaussianBlur(rng.normal(128, 40, (n * 44, 44)).astype(np.float32), (7, 7), 1.2).reshape(n, 44, 44)
        tmpls, gains = [], []
        for j in range(n):
            big = img[j, 13:13 + t + 2, 13:13 + t + 2].astype(np.float64)
            gx, gy = lk.central_gradients(big)
            tmpls.append(big[1:-1, 1:-1].ravel().astype(np.float32).astype(np.float64))
            gains.append(lk.prepare_gain(gx, gy))
        tmpls, gains = np.array(tmpls), np.array(gains)
        starts = 21.5 + rng.uniform(-2.5, 2.5, (n, 2)) * (1 + (trial % 4 == 0) * 6)  # some leave the patch
        kw = {} if first is None else {"first_step_px": first[0], "first_residual": first[1]}
        its = 3 if first else 10
        got = lk.refine_translation(img, tmpls, gains, starts, its, 5e-3, 2, **kw)
        ref = reference_refine_translation(img, tmpls, gains, starts, its, 5e-3, 2, **kw)
        for g, r in zip(got, ref):
            np.testing.assert_array_equal(g, r)


def test_deadband_and_velocity_limit_by_ufuncs_equal_their_numpy_forms():
    rng = np.random.default_rng(14)
    for _ in range(3000):
        e = rng.normal(0, rng.uniform(0.1, 2.0), (int(rng.integers(1, 17)), 2))
        db = float(rng.uniform(0.0, 2.0))
        want = e.copy()
        if np.sqrt(np.mean(np.linalg.norm(e, axis=-1) ** 2)) <= db:
            want[:] = 0.0
        np.testing.assert_array_equal(apply_deadband(e, db, "set"), want)
        want = e.copy()
        want[np.linalg.norm(e, axis=-1) <= db] = 0.0
        np.testing.assert_array_equal(apply_deadband(e, db, "feature"), want)
        u = rng.normal(0, 1e-2, 3)
        ratio = np.max(np.abs(u) / 5e-3)
        np.testing.assert_array_equal(limit_velocity(u, 5e-3), u / ratio if ratio > 1.0 else u)


@pytest.mark.parametrize("name", ["20X", "100X", "500X"])
def test_projection_at_all_poses_at_once_is_pose_by_pose_bit_for_bit(name):
    from microservo.controllers.projection import project_part_points
    from microservo.cosim.loop.record import project_part_points_at_poses

    o = optics.objective(name)
    rng = np.random.default_rng(16)
    for _ in range(50):
        pts = rng.normal(0, 2e-4, (int(rng.integers(1, 9)), 2))
        poses = np.column_stack([rng.normal(0, 1e-4, 31), rng.normal(0, 1e-4, 31), rng.normal(0, 1e-6, 31),
                                 np.where(rng.random(31) < 0.5, 0.0, rng.normal(0, 0.1, 31))])
        want = np.array([project_part_points(pts, q, o.magnification, o.pixel_pitch_m, o.image_size)[0]
                         for q in poses])
        np.testing.assert_array_equal(project_part_points_at_poses(pts, poses, o), want)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["lk_translation", "render_windows"])
def test_a_spoiled_cached_kernel_is_rebuilt_never_loaded(tmp_path, name):
    """A kernel's library is cached with its SHA-256 beside it, as the FMU is: a truncated library (which
    crashes a process that loads it with SIGBUS) or a missing checksum is rebuilt. Each load is a new process
    (a library once loaded stays mapped in its process)."""
    import os
    import subprocess
    import sys

    code = (f"from microservo.native import backend, build; p = backend.library_path({name!r}); backend.load({name!r}); "
            "print(p, build.cache_problem(p))")
    env = {**os.environ, "MICROSERVO_CACHE_DIR": str(tmp_path)}

    def load():
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        path, problem = r.stdout.split()
        assert problem == "None"
        return Path(path)

    path = load()
    assert path.parent == tmp_path / "kernels"
    good = path.read_bytes()
    for spoil in (lambda: path.write_bytes(good[:1000]), lambda: path.with_name(path.name + ".sha256").unlink()):
        spoil()
        assert load() == path and path.read_bytes() == good


@pytest.mark.parametrize("kw", [{}, {"bit_depth": 12}, {"bit_depth": 16, "full_well_e": None},
                                {"full_well_e": None, "read_noise_grey": 0.0}, {"oversample": 3}])
def test_the_compiled_render_gives_the_portable_paths_windows(monkeypatch, kw):
    """Camera.render_windows of a flat scene at a translation: the compiled render's windows are the portable
    path's (cv2.remap and the noise pass), bit for bit where OpenCV runs its AVX2 + FMA code, for 8, 12 and
    16 bits, with and without shot and read noise."""
    from microservo.native import render_windows

    if not (cv2.useOptimized() and cv2.checkHardwareSupport(CV_CPU_AVX2)):
        pytest.skip("the kernel follows OpenCV's AVX2 + FMA interpolation; elsewhere they agree to a grey level")
    cam = Camera(optics.objective("100X"), scene.electrostatic_column(), seed=6, **kw)
    px = cam.object_pixel_m[0]
    rng = np.random.default_rng(17)
    calls = []

    def counted(*a, _run=render_windows.render_stack):
        out = _run(*a)
        calls.append(out is not None)
        return out

    monkeypatch.setattr(render_windows, "render_stack", counted)
    for k in range(6):
        pose = (rng.uniform(-40, 40) * px, rng.uniform(-40, 40) * px, 1e-6 * k, 0.0)
        wins = np.column_stack([rng.integers(0, 600, 5), rng.integers(0, 440, 5), np.full(5, 40), np.full(5, 40)])
        fast = cam.render_windows(pose, k + 1, wins)
        with monkeypatch.context() as m:
            m.setattr(render_windows, "_FN", [None])
            slow = cam.render_windows(pose, k + 1, wins)
        assert fast.dtype == slow.dtype == cam.dtype
        np.testing.assert_array_equal(fast, slow)
    assert calls == [True] * 6  # the compiled render rendered every frame


@pytest.mark.parametrize("kw", [{}, {"bit_depth": 12}, {"bit_depth": 16, "full_well_e": None},
                                {"full_well_e": None, "read_noise_grey": 0.0}, {"oversample": 1}])
def test_whole_frames_by_the_compiled_render_are_the_portable_paths(monkeypatch, kw):
    """Camera.render of a whole frame of a flat scene at a translation: the compiled render's frame (its one
    window the frame) is the portable path's (cv2.warpAffine and the noise pass), every frame."""
    from microservo.native import render_windows

    if not (cv2.useOptimized() and cv2.checkHardwareSupport(CV_CPU_AVX2)):
        pytest.skip("the kernel follows OpenCV's AVX2 + FMA interpolation; elsewhere they agree to a grey level")
    cam = Camera(optics.objective("100X"), scene.electrostatic_column(), seed=8, **kw)
    px = cam.object_pixel_m[0]
    calls = []
    monkeypatch.setattr(render_windows, "render",
                        lambda *a, _run=render_windows.render: calls.append(a[4].tolist()) or _run(*a))
    rng = np.random.default_rng(3)
    for k in range(4):
        pose = (rng.uniform(-30, 30) * px, rng.uniform(-30, 30) * px, 0.0, 0.0)
        fast = cam.render(pose, k)
        with monkeypatch.context() as m:
            m.setattr(render_windows, "_FN", [None])
            slow = cam.render(pose, k)
        assert fast.shape == (480, 640) and fast.dtype == slow.dtype == cam.dtype
        np.testing.assert_array_equal(fast, slow)
        assert fast.std() > 5 * (cam.full_scale_grey / 255)  # a textured frame, not a flat one
    assert calls == [[[0, 0, 640, 480]]] * 4  # the compiled render drew every frame


def test_windows_wider_than_the_kernel_takes_are_rendered_by_the_portable_path():
    """A window wider than the kernel's MAX_WIDTH_PX is declined at once (False, nothing called)."""
    from microservo.native import render_windows

    level = np.zeros((20, 2 * render_windows.MAX_WIDTH_PX + 40), np.float32)
    bank = np.zeros((300, render_windows.MAX_WIDTH_PX + 300), np.float32)
    out = np.empty((1, 8, render_windows.MAX_WIDTH_PX + 1), np.uint8)
    wins = np.array([[0, 0, render_windows.MAX_WIDTH_PX + 1, 8]])
    assert render_windows.render(level, 1, 0.0, 0.0, wins, bank, 0, 0, False, (0, 0.0, 0.0, 0.0, 255), out) is False
