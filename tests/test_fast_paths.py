"""The closed loop's fast paths compute what the plain paths compute: the tracker's
prediction-first LK (and its fall-back to the coarse search), StageFMU.step_samples
against step() calls, and the camera's grouped ROI blocks against the full frame."""
from __future__ import annotations

import numpy as np
import pytest

from microservo.cosim.microscope import optics, scene
from microservo.cosim.microscope.camera import Camera
from microservo.cosim.vision.tracker import SSDTracker
from microservo.errors import FMUParameterError
from microservo.fmus.stage import StageFMU

H, W = 160, 200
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
