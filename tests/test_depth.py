"""Depth from focus (microservo.cosim.vision.depth): closed-form peaks, reliability mask, writers, bad input, CLI."""
import json

import numpy as np
import pytest

from microservo.cosim.loop.focal_stack import synthetic_focal_stack
from microservo.cosim.output.depth_map import write_depth_outputs
from microservo.cosim.vision.depth import (
    INTERPOLATIONS,
    check_z_positions,
    depth_errors,
    depth_from_focus,
    height_from_depth,
    uniform_z_positions,
)
from microservo.cosim.vision.focus import focus_measure
from microservo.errors import InputError

STEP = 8.6e-6  # the 100X depth of field, m


def _curves(fn, z, z0):
    """(K, H, W) curves fn(z - z0) for a map of peak positions z0 (H, W)."""
    return fn(z[:, None, None] - z0[None])


def test_gaussian_interpolation_is_exact_on_gaussian_curves():
    z = uniform_z_positions(12, STEP)
    rng = np.random.default_rng(0)
    z0 = rng.uniform(z[1], z[-2], (7, 9))  # sub-step positions, interior peaks
    f = _curves(lambda d: 300.0 * np.exp(-d ** 2 / (2 * (6e-6) ** 2)) + 0.0, z, z0)
    dm = depth_from_focus(f, z, "gaussian", min_contrast=1.0)
    assert dm.reliable.all()
    # exact up to float32 storage of F (relative 6e-8 in ln F -> ~1e-12 m)
    np.testing.assert_allclose(dm.depth_m, z0, atol=1e-11)


def test_gaussian_is_exact_on_non_uniform_spacing_and_parabolic_on_parabolas():
    z = np.cumsum(np.r_[0.0, np.random.default_rng(1).uniform(6e-6, 11e-6, 10)])
    z0 = np.array([[z[3] + 1.3e-6, z[5] - 2.9e-6, z[8] + 0.2e-6]])
    g = _curves(lambda d: np.exp(-d ** 2 / (2 * (7e-6) ** 2)), z, z0)
    np.testing.assert_allclose(depth_from_focus(g, z, "gaussian").depth_m, z0, atol=1e-11)
    # a parabola (clipped positive far away) has its vertex found exactly by "parabolic"
    p = _curves(lambda d: np.maximum(1e4 - 20 * (d / 1e-6) ** 2, 1.0), z, z0)  # zero at 22 µm
    np.testing.assert_allclose(depth_from_focus(p, z, "parabolic").depth_m, z0, atol=1e-10)


def test_argmax_is_within_half_a_step_and_interpolations_beat_it():
    z = uniform_z_positions(15, STEP)
    z0 = np.linspace(z[2], z[12], 200)[None]
    f = _curves(lambda d: np.exp(-d ** 2 / (2 * (8e-6) ** 2)), z, z0)
    arg = depth_from_focus(f, z, "argmax").depth_m
    assert np.abs(arg - z0).max() <= STEP / 2 + 1e-12
    par = depth_from_focus(f, z, "parabolic").depth_m
    # parabola through a Gaussian's top three samples: error well under a tenth of a step here
    assert np.abs(par - z0).max() < 0.1 * STEP
    assert np.abs(par - z0).max() < np.abs(arg - z0).max()


def test_mask_flat_end_and_zero_curves():
    z = uniform_z_positions(10, STEP)
    k = z.size
    f = np.ones((k, 1, 5), np.float32)
    d = z - z[4]
    f[:, 0, 0] = np.exp(-d ** 2 / (2 * (8e-6) ** 2)) * 10 + 1   # good: contrast ~ 11
    f[:, 0, 1] = 1.0 + 0.01 * np.exp(-d ** 2 / 1e-10)           # too flat: contrast 1.01
    f[:, 0, 2] = np.exp(-(z - z[-1]) ** 2 / (2 * (8e-6) ** 2)) * 10 + 1  # peak at the last frame
    f[:, 0, 3] = 0.0                                              # no texture at all
    f[:, 0, 4] = np.exp(-(z - z[0]) ** 2 / (2 * (8e-6) ** 2)) * 10 + 1   # peak at the first frame
    for interp in INTERPOLATIONS:
        dm = depth_from_focus(f, z, interp)
        assert dm.reliable.tolist() == [[True, False, False, False, False]]
        assert np.isnan(dm.depth_m[0, 1:]).all()
        assert dm.depth_m[0, 0] == pytest.approx(z[4], abs=1e-12)
    assert depth_from_focus(f, z, min_contrast=1.005).reliable[0, 1]  # the threshold is what masks it
    # read noise alone (no texture) never passes the default threshold
    noise = np.random.default_rng(9).normal(128, 2.0, (30, 120, 120))
    for method in ("fft", "tenengrad", "variance", "normalized_variance", "sml"):
        dm = depth_from_focus(focus_measure(noise, method, window_px=15), uniform_z_positions(30, STEP),
                              method=method)
        assert not dm.reliable.any(), method


def test_textureless_patch_is_masked_on_a_synthetic_stack():
    # left half: textured plane at a sub-step depth; right half: uniform grey (noise only)
    h, w = 64, 128
    z = uniform_z_positions(16, STEP)
    truth = np.full((h, w), z[7] + 3.1e-6)
    tex = np.full((h, w), 128.0, np.float32)
    tex[:, :64] = synthetic_focal_stack(truth[:, :64], [truth[0, 0]], seed=3, noise_grey=0).frames[0]
    st = synthetic_focal_stack(truth, z, seed=3, texture=tex, noise_grey=2.0)
    for method in ("fft", "tenengrad", "variance", "sml"):
        dm = depth_from_focus(focus_measure(st.frames, method, window_px=15), z, "gaussian", method=method)
        assert not dm.reliable[:, 72:].any(), method  # every noise-only window masked (8 px from the seam)
        assert dm.reliable[:, :56].mean() > 0.99, method
        err = depth_errors(dm.depth_m, truth, dm.reliable)
        # a plane 0.36 step past a frame, the worst sub-step position for the bias of a
        # 3-point Gaussian fit to a focus curve that is not exactly Gaussian: 0.05-0.07
        # step for the energy measures, 0.13 step for the L1 measure sml
        limit = 0.16 if method == "sml" else 0.1
        assert err["rms_m"] < limit * STEP, (method, err)


@pytest.mark.parametrize("method", ["fft", "tenengrad", "variance", "normalized_variance", "sml"])
def test_each_measure_recovers_a_sloped_surface(method):
    h, w = 48, 160
    z = uniform_z_positions(20, STEP)
    xx = np.arange(w)[None, :].repeat(h, 0)
    truth = z[2] + (z[-3] - z[2]) * xx / (w - 1)  # a ramp across 14 steps
    st = synthetic_focal_stack(truth, z, seed=4, noise_grey=2.0)
    f = focus_measure(st.frames, method, window_px=15)
    inner = np.zeros((h, w), bool)
    inner[8:-8, 8:-8] = True
    errs = {}
    for interp in INTERPOLATIONS:
        dm = depth_from_focus(f, z, interp, method=method)
        assert dm.reliable[inner].mean() > 0.99, (method, interp, dm.coverage)
        errs[interp] = depth_errors(dm.depth_m, truth, dm.reliable & inner)["rms_m"]
    assert errs["argmax"] < 0.35 * STEP   # uniform rounding error is step/sqrt(12) = 0.29 step
    assert errs["gaussian"] < 0.2 * STEP  # sub-step (noise, window over the slope, non-Gaussian curve)
    assert errs["gaussian"] < errs["argmax"]


def test_height_convention():
    # camera convention: a point at height h is in focus at stage Z = focus_z - h
    assert height_from_depth(np.array([-50e-6]), focus_z_m=10e-6)[0] == pytest.approx(60e-6)


def test_bad_input_names_the_problem():
    f = np.ones((5, 4, 4))
    z = uniform_z_positions(5, STEP)
    with pytest.raises(InputError, match="has 1 image"):
        depth_from_focus(f[:1], z[:1])
    with pytest.raises(InputError, match="has 4 z values but the stack has 5 frames"):
        depth_from_focus(f, z[:4])
    with pytest.raises(InputError, match="step 1 -> 2 is 0"):
        depth_from_focus(f, np.array([0, 1, 1, 2, 3]) * STEP)
    with pytest.raises(InputError, match="step 0 -> 1 is -8.6e-06"):
        check_z_positions([0, -STEP, STEP], 3)
    with pytest.raises(InputError, match="z step = 0"):
        uniform_z_positions(5, 0.0)
    with pytest.raises(InputError, match="z step = -1e-06"):
        uniform_z_positions(5, -1e-6)
    with pytest.raises(InputError, match="interpolation='cubic'"):
        depth_from_focus(f, z, "cubic")


def test_writers_round_trip(tmp_path):
    z = uniform_z_positions(8, STEP, start_m=-40e-6)
    z0 = np.full((6, 7), z[3] + 2e-6)
    f = _curves(lambda d: np.exp(-d ** 2 / (2 * (7e-6) ** 2)), z, z0)  # exactly Gaussian
    f[:, 0, 0] = 1.0  # one flat pixel -> masked
    dm = depth_from_focus(f, z)
    summary = write_depth_outputs(dm, tmp_path / "out", method="fft", window_px=15, step_m=STEP, seed=5)
    d = np.load(tmp_path / "out" / "depth_um.npy")
    assert d.shape == (6, 7) and np.isnan(d[0, 0])
    # relative to the first frame, in µm
    np.testing.assert_allclose(d[1:, 1:], (z0[1:, 1:] - z[0]) * 1e6, atol=1e-4)
    js = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert js["seed"] == 5 and js["step_um"] == pytest.approx(8.6)
    assert js["coverage"] == pytest.approx(41 / 42)
    assert js["z_first_frame_um"] == pytest.approx(-40.0)
    assert js["depth_um"]["median"] == pytest.approx((z0[0, 1] - z[0]) * 1e6, abs=1e-4)
    assert summary["interpolation"] == "gaussian"
    assert (tmp_path / "out" / "depth.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]  # no temp files left


# --------------------------------------------------------------------------- microservo dfd

def _write_stack(tmp_path, frames, kind="tiff"):
    import tifffile

    if kind == "tiff":
        path = tmp_path / "stack.tif"
        tifffile.imwrite(path, np.asarray(frames))
        return path
    import cv2

    folder = tmp_path / "frames"
    folder.mkdir()
    for k, f in enumerate(frames):
        cv2.imwrite(str(folder / f"z{k}.png"), f)  # z2 before z10: natural file-name order
    return folder


def _cli(argv):
    from microservo.analysis.cli import main

    return main(argv)


def _ramp_stack(n=14, seed=7):
    z = uniform_z_positions(n, STEP)
    xx = np.arange(96)[None, :].repeat(64, 0)
    truth = z[2] + (z[-3] - z[2]) * xx / 95
    return z, truth, synthetic_focal_stack(truth, z, seed=seed).frames


@pytest.mark.parametrize("kind", ["tiff", "folder"])
def test_cli_round_trip(tmp_path, capsys, kind):
    z, truth, frames = _ramp_stack()
    src = _write_stack(tmp_path, frames, kind)
    out = tmp_path / "out"
    rc = _cli(["dfd", "--stack", str(src), "--z-step-um", "8.6", "--objective", "100X", "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "coverage" in text and str(out) in text
    d = np.load(out / "depth_um.npy")
    js = json.loads((out / "summary.json").read_text())
    assert d.shape == (64, 96) and js["n_frames"] == 14 and js["method"] == "fft"
    assert np.isnan(d[:7]).all() and np.isnan(d[:, -7:]).all()  # the half-window border is masked
    rel = (truth - z[0]) * 1e6
    ok = np.isfinite(d)
    assert ok[7:-7, 7:-7].all()  # every textured window inside the border is reliable
    # sub-step accuracy on the synthetic ramp: RMS under 0.15 step (1.3 µm)
    assert np.sqrt(np.mean((d[ok] - rel[ok]) ** 2)) < 0.15 * 8.6


def test_cli_z_list_orders_frames_and_errors_are_user_errors(tmp_path, capsys):
    z, truth, frames = _ramp_stack()
    order = np.random.default_rng(0).permutation(len(frames))
    src = _write_stack(tmp_path, frames[order], "tiff")
    zl = tmp_path / "z.txt"
    zl.write_text("# z of each page, µm\n" + "\n".join(f"{z[i] * 1e6 + 100:.4f}" for i in order) + "\n")
    out = tmp_path / "out"
    assert _cli(["dfd", "--stack", str(src), "--z-list", str(zl), "--out", str(out),
                 "--measure", "tenengrad", "--interpolation", "parabolic", "--window", "11"]) == 0
    d = np.load(out / "depth_um.npy")
    ok = np.isfinite(d)
    assert np.sqrt(np.mean((d[ok] - (truth - z[0])[ok] * 1e6) ** 2)) < 0.2 * 8.6  # parabolic: 0.2 step
    js = json.loads((out / "summary.json").read_text())
    assert js["z_first_frame_um"] == pytest.approx(100.0) and js["window_px"] == 11
    capsys.readouterr()

    def err(argv, match):
        assert _cli(argv) == 2
        msg = capsys.readouterr().err
        assert match in msg and "Traceback" not in msg, msg

    base = ["dfd", "--stack", str(src), "--out", str(tmp_path / "bad")]
    err(base + ["--z-step-um", "0"], "--z-step-um 0: the step must be a positive")
    err(base + ["--z-step-um", "-8.6"], "--z-step-um -8.6")
    err(base, "either as --z-step-um S or as --z-list FILE")
    short = tmp_path / "short.txt"
    short.write_text("0 8.6 17.2\n")
    err(base + ["--z-list", str(short)], "has 3 z values but the stack has 14 frames")
    dup = tmp_path / "dup.txt"
    dup.write_text(" ".join(["0"] * 2 + [str(8.6 * k) for k in range(1, 13)]))
    err(base + ["--z-list", str(dup)], "appears twice")
    import tifffile

    tifffile.imwrite(tmp_path / "one.tif", frames[0])
    err(["dfd", "--stack", str(tmp_path / "one.tif"), "--z-step-um", "8.6", "--out", str(tmp_path / "b")],
        "has 1 image; at least 3 are needed")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    import cv2

    cv2.imwrite(str(mixed / "a0.png"), frames[0])
    cv2.imwrite(str(mixed / "a1.png"), frames[1][:, :90])
    cv2.imwrite(str(mixed / "a2.png"), frames[2])
    err(["dfd", "--stack", str(mixed), "--z-step-um", "8.6", "--out", str(tmp_path / "b")], "one size")
    err(base + ["--z-step-um", "8.6", "--window", "8"], "--window 8")
    err(base + ["--z-step-um", "8.6", "--objective", "42X"], "42X")
    err(["dfd", "--stack", str(tmp_path / "nope"), "--z-step-um", "8.6", "--out", str(tmp_path / "b")],
        "no such file")


# --------------------------------------------------------------------------- reliability from the stack's noise

from microservo.cosim.vision.depth import DEFAULT_MIN_CONFIDENCE, depth_from_stack  # noqa: E402
from microservo.cosim.vision.focus import FocusNoise, focus_noise, image_noise_sigma  # noqa: E402


def test_image_noise_is_estimated_from_the_frames():
    rng = np.random.default_rng(31)
    assert image_noise_sigma(rng.normal(100, 2.0, (6, 120, 120))) == pytest.approx(2.0, rel=0.03)
    z = uniform_z_positions(12, STEP)
    st = synthetic_focal_stack(np.full((80, 80), z[5]), z, seed=2, noise_grey=2.0)
    # texture leaks into the estimate only in the sharpest frames; the least textured frame sets it
    assert image_noise_sigma(st.frames) == pytest.approx(2.0, rel=0.08)
    clean = synthetic_focal_stack(np.full((80, 80), z[5]), z, seed=2, noise_grey=0.0).frames
    assert image_noise_sigma(clean) >= 1 / np.sqrt(12) - 1e-9  # integer frames: at least their rounding


def test_noise_model_predicts_the_spread_of_the_measure_over_noise_draws():
    h, w = 64, 96
    z = uniform_z_positions(12, STEP)
    xx = np.arange(w)[None, :].repeat(h, 0)
    truth = z[2] + (z[-3] - z[2]) * xx / (w - 1)
    tex = synthetic_focal_stack(truth, [0.0], seed=6, noise_grey=0).frames[0].astype(np.float32)
    stacks = [synthetic_focal_stack(truth, z, seed=s, texture=tex, noise_grey=2.0).frames for s in range(8)]
    f = np.stack([focus_measure(st, "fft", window_px=15) for st in stacks])  # (8, K, H, W)
    model = focus_noise(stacks[0], "fft", window_px=15)
    assert model.image_sigma_grey == pytest.approx(2.0, rel=0.1)
    mean, var = f.mean(axis=0).ravel(), f.var(axis=0, ddof=1).ravel()
    pred = model.sigma(mean) ** 2
    # near the floor (most of a stack), in the middle, and at the peaks: within 35 %
    for lo, hi in ((0, 50), (50, 90), (90, 99), (99, 100)):
        sel = (mean >= np.percentile(mean, lo)) & (mean <= np.percentile(mean, hi))
        assert np.mean(var[sel]) == pytest.approx(np.mean(pred[sel]), rel=0.35), (lo, hi)


def test_noise_rule_keeps_textured_peaks_and_masks_noise_alone():
    h, w = 64, 128
    z = uniform_z_positions(16, STEP)
    truth = np.full((h, w), z[7] + 3.1e-6)
    tex = np.full((h, w), 128.0, np.float32)
    tex[:, :64] = synthetic_focal_stack(truth[:, :64], [truth[0, 0]], seed=3, noise_grey=0).frames[0]
    st = synthetic_focal_stack(truth, z, seed=3, texture=tex, noise_grey=2.0)
    for method in ("fft", "tenengrad", "variance", "sml"):
        dm = depth_from_stack(st.frames, z, optics=None, method=method, interpolation="gaussian", window_px=15)
        assert dm.min_confidence == DEFAULT_MIN_CONFIDENCE and np.isnan(dm.min_contrast)
        # every noise-only window masked: 9 px from the seam (half a window and the Sobel's pixel)
        assert not dm.reliable[:, 73:].any(), method
        assert dm.reliable[8:-8, 8:56].mean() > 0.99, method  # inside the 7 px border
        assert np.isfinite(dm.sigma_m[dm.reliable]).all() and np.isnan(dm.sigma_m[~dm.reliable]).all()
    # a stack of noise alone: false peaks at the stated significance are rare (here none of 60 000)
    noise = np.random.default_rng(9).normal(128, 2.0, (30, 200, 300))
    for method in ("fft", "tenengrad", "variance", "normalized_variance", "sml"):
        dm = depth_from_stack(noise, uniform_z_positions(30, STEP), optics=None, method=method,
                              interpolation="gaussian", window_px=15)
        assert dm.reliable.sum() == 0, (method, dm.reliable.sum())


def _noisy_curves(z, z0, model, rng, amp=400.0, width=7e-6, floor=5.0):
    f = _curves(lambda d: amp * np.exp(-d ** 2 / (2 * width ** 2)) + floor, z, z0)
    return (f + rng.standard_normal(f.shape) * model.sigma(f)).astype(np.float32)


def test_expected_error_is_the_noise_propagated_through_the_peak():
    rng = np.random.default_rng(12)
    z = uniform_z_positions(14, STEP)
    z0 = rng.uniform(z[3], z[-4], (60, 80))
    model = FocusNoise(2.0, 4.0, 0.5, "fft")
    f = _noisy_curves(z, z0, model, rng)
    for interp in ("gaussian", "parabolic"):
        dm = depth_from_focus(f, z, interp, noise=model)
        assert dm.coverage > 0.99
        err = (dm.depth_m - z0)[dm.reliable]
        sig = dm.sigma_m[dm.reliable]
        if interp == "gaussian":  # exact on Gaussian curves: what is left is the noise, and σ is its size
            assert np.sqrt(np.mean(err ** 2)) == pytest.approx(np.sqrt(np.mean(sig ** 2)), rel=0.1)
            assert np.median(np.abs(err) / sig) == pytest.approx(0.6745, rel=0.1)  # a normal's median |z|
    # a stronger texture (higher curve) is measured better
    strong = depth_from_focus(_noisy_curves(z, z0, model, rng, amp=4000.0), z, noise=model)
    assert np.nanmean(strong.sigma_m) < 0.5 * np.nanmean(dm.sigma_m)


def test_a_second_peak_and_a_peak_outside_the_stack_are_not_kept():
    z = uniform_z_positions(16, STEP)
    d = z - z[6]
    model = FocusNoise(2.0, 1.0, 0.0, "fft")
    f = np.full((16, 1, 4), 5.0, np.float32)
    f[:, 0, 0] = 100 * np.exp(-d ** 2 / (2 * 8e-6 ** 2)) + 5  # one clean peak
    f[:, 0, 1] = f[:, 0, 0] + 80 * np.exp(-(z - z[11]) ** 2 / (2 * 8e-6 ** 2))  # and a second, lower one
    f[:, 0, 2] = 100 * np.exp(-(z - z[15] - 10e-6) ** 2 / (2 * 12e-6 ** 2)) + 5  # focus beyond the last frame
    f[:, 0, 3] = f[:, 0, 0] + 10 * np.exp(-(z - z[12]) ** 2 / (2 * 5e-6 ** 2))  # a bump 10 % of the peak
    dm = depth_from_focus(f, z, noise=model)
    assert dm.reliable.tolist() == [[True, False, False, True]]
    assert dm.confidence[0, 1] == 0.0 and dm.confidence[0, 2] == 0.0
    assert dm.confidence[0, 0] > 30


def test_uneven_asymmetric_16_bit_and_float_stacks_give_the_same_map():
    h, w = 48, 140
    steps = np.random.default_rng(3).uniform(5e-6, 12e-6, 17)
    z = np.cumsum(np.r_[0.0, steps])  # uneven
    xx = np.arange(w)[None, :].repeat(h, 0)
    # the surface in the lower third of the stack: far from symmetric about it
    truth = z[2] + (z[7] - z[2]) * xx / (w - 1)
    st = synthetic_focal_stack(truth, z, seed=5, noise_grey=2.0)
    maps = {}
    for kind, frames in (("8 bit", st.frames), ("16 bit", st.frames.astype(np.uint16) * 257),
                         ("float", st.frames.astype(np.float32) / 255.0)):
        maps[kind] = depth_from_stack(frames, z, optics=None, method="fft", interpolation="gaussian", window_px=15)
    inner = np.zeros((h, w), bool)
    inner[8:-8, 8:-8] = True
    base = maps["8 bit"]
    assert base.reliable[inner].mean() > 0.97
    err = depth_errors(base.depth_m, truth, base.reliable)
    assert err["rms_m"] < 0.1 * np.median(steps)
    for kind in ("16 bit", "float"):  # the grey scale does not matter: the noise is measured in it
        m = maps[kind]
        assert (m.reliable == base.reliable).mean() > 0.995, kind
        both = m.reliable & base.reliable
        np.testing.assert_allclose(m.depth_m[both], base.depth_m[both], atol=1e-3 * STEP)
        np.testing.assert_allclose(m.sigma_m[both], base.sigma_m[both], rtol=0.05)


def test_centroid_correction_takes_the_slope_times_the_offset_off():
    # a plane seen by windows whose texture sits off their centres by a known o: each curve peaks at
    # the plane's depth at the texture's centroid, truth + grad . o; the correction removes it
    h, w = 50, 70
    z = uniform_z_positions(24, STEP)
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    g = np.array([0.5e-6, -0.3e-6])  # m per px: 13 steps across the map
    truth = z[5] + g[0] * xx + g[1] * (yy - h)
    rng = np.random.default_rng(4)
    ox, oy = rng.uniform(-4, 4, (h, w)), rng.uniform(-4, 4, (h, w))
    seen = truth + g[0] * ox + g[1] * oy
    f = _curves(lambda d: 500.0 * np.exp(-d ** 2 / (2 * (7e-6) ** 2)) + 5.0, z, seen)
    model = FocusNoise(2.0, 1e-6, 1e-9, "fft")
    raw = depth_from_focus(f, z, noise=model, border_px=7)
    corr = depth_from_focus(f, z, noise=model, border_px=7, centroid_offset_px=(ox, oy))
    inner = raw.reliable & corr.reliable
    assert inner.sum() > 0.9 * (h - 14) * (w - 14)
    assert depth_errors(raw.depth_m, truth, inner)["rms_m"] > 0.1 * STEP
    # the slope is fitted from the (biased) map itself: it is the plane's, so the bias goes
    assert depth_errors(corr.depth_m, truth, inner)["rms_m"] < 0.01 * STEP
    # and each pixel's expected error carries the correction's size, |grad| |o|, and the window's share
    # k |grad| w of the slope (the noise is negligible here)
    from microservo.cosim.vision.depth import WINDOW_SLOPE_COEFFICIENT

    slope = np.hypot(*g)
    want = np.hypot(slope * np.hypot(ox, oy), WINDOW_SLOPE_COEFFICIENT * slope * 15)
    np.testing.assert_allclose(corr.sigma_m[inner], want[inner], rtol=0.1, atol=0.01 * STEP)


def test_writers_add_the_uncertainty_and_the_coverage_curve(tmp_path):
    z, truth, frames = _ramp_stack()
    dm = depth_from_stack(frames, z, optics=None, method="fft", interpolation="gaussian", window_px=15)
    summary = write_depth_outputs(dm, tmp_path / "out", method="fft", window_px=15, step_m=STEP, truth_m=truth)
    d = np.load(tmp_path / "out" / "depth_um.npy")
    s = np.load(tmp_path / "out" / "depth_sigma_um.npy")
    np.testing.assert_array_equal(np.isnan(d), np.isnan(s))
    np.testing.assert_allclose(s[np.isfinite(s)], dm.sigma_m[dm.reliable] * 1e6)
    js = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert js["files"]["depth_sigma_um"] == "depth_sigma_um.npy" and js["min_confidence"] == DEFAULT_MIN_CONFIDENCE
    curve = js["coverage_curve"]
    cov = [c["coverage"] for c in curve]
    assert cov == sorted(cov, reverse=True)  # a stricter threshold keeps fewer pixels
    here = next(c for c in curve if c["min_confidence"] == DEFAULT_MIN_CONFIDENCE)
    assert here["coverage"] == pytest.approx(js["coverage"])
    assert here["expected_rms_um"] == pytest.approx(js["expected_error_um"]["rms_sigma"])
    assert all("rms_error_um" in c for c in curve)
    assert summary["noise_model"]["image_sigma_grey"] == pytest.approx(2.0, rel=0.15)
    assert (tmp_path / "out" / "depth.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_cli_min_confidence_picks_the_operating_point(tmp_path, capsys):
    z, truth, frames = _ramp_stack()
    src = _write_stack(tmp_path, frames, "tiff")
    cov = {}
    for c in ("8", "400"):
        out = tmp_path / f"out{c}"
        assert _cli(["dfd", "--stack", str(src), "--z-step-um", "8.6", "--out", str(out), "--min-confidence", c]) == 0
        js = json.loads((out / "summary.json").read_text())
        assert js["min_confidence"] == float(c) and (out / "depth_sigma_um.npy").is_file()
        cov[c] = js["coverage"]
    assert cov["400"] < cov["8"]
    capsys.readouterr()
    assert _cli(["dfd", "--stack", str(src), "--z-step-um", "8.6", "--out", str(tmp_path / "b"),
                 "--min-confidence", "-1"]) == 2
    assert "--min-confidence -1" in capsys.readouterr().err
    assert _cli(["dfd", "examples/dfd_serration_100x.toml", "--out", str(tmp_path / "c"),
                 "--min-confidence", "3"]) == 2
    assert "dfd.min_confidence" in capsys.readouterr().err
