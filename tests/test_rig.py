"""Your own rig end to end: a custom objective, a 1024x768 12-bit camera, exposure, a mounted camera,
deeper frames in files, in the tracker and in depth from focus (seeded runs)."""
import csv

import numpy as np
import pytest

from microservo.cosim import scenario
from microservo.cosim.experiments.dfd import run_dfd_scenario
from microservo.cosim.loop.master import run_scenario
from microservo.cosim.metrics import step_metrics
from microservo.cosim.output import images
from microservo.errors import InputError, ScenarioError

CUSTOM_LENS = ["optics.numerical_aperture=0.3", "optics.tube_length_mm=160", "optics.eyepiece_image_distance_mm=50",
               "optics.objective_focal_mm=1.6", "optics.eyepiece_focal_mm=25", "controller.q=75"]
BIG_12_BIT = ["camera.width_px=1024", "camera.height_px=768", "camera.bit_depth=12"]


def _run(*overrides):
    sc = scenario.load(None, list(overrides))
    run = run_scenario(sc)
    v = run.vision
    return run, step_metrics(v.t_s, v.error_px, run.step_vector_px, sc.controller.deadband_px)


def test_custom_objective_on_a_1024x768_12_bit_camera_settles_the_step():
    run, m = _run(*CUSTOM_LENS, *BIG_12_BIT)
    o = run.optics
    assert (o.name, o.image_size) == ("custom", (1024, 768))
    assert o.magnification == pytest.approx(0.160 * 0.050 / (0.0016 * 0.025), rel=1e-12)  # eq. 4: 200
    assert run.status == "ok", run.message
    assert m.settled and m.settling_time_s <= 4 / 30  # within four frames (the paper's ~0.1 s)
    true_err = run.vision.true_features_px[-1] - run.desired_px
    assert np.abs(true_err).max() < 1.0  # inside the 1 px deadband, in truth as measured


@pytest.mark.slow
def test_a_wider_frame_takes_a_step_the_paper_frame_cannot():
    # reach 1.2 * 500 px plus the template and search margins (16 + 2 * 10 + 8 px): 644 px
    step = ["step.px=500", "controller.diverge_px=600", "controller.v_max_mm_s=2", "features.search_radius_px=10"]
    with pytest.raises(ScenarioError, match="640 px frame"):
        scenario.load(None, step)
    run, m = _run(*step, "camera.width_px=1024", "camera.height_px=768")
    assert run.status == "ok", run.message
    assert m.settled and m.settling_time_s < 0.4
    x0 = run.vision.features_px[0]
    assert x0[:, 0].max() <= 1024 - 1.2 * 500  # features placed where the step keeps them in this frame
    final = run.vision.true_features_px[-1]
    assert final[:, 0].max() > 640  # and they end beyond the paper's 640 columns


def test_exposure_blurs_what_the_tracker_sees_and_the_step_still_settles():
    still, _ = _run()
    blurred, m = _run("camera.exposure_s=0.002")
    assert blurred.status == "ok", blurred.message
    assert m.settled and m.settling_time_s <= 4 / 30
    # frame 0 is at rest (identical); at frame 1 the stage moves at about 1000 px/s, a 2 px streak
    np.testing.assert_array_equal(blurred.vision.features_px[0], still.vision.features_px[0])
    assert np.nanmax(blurred.vision.residual[1]) > 3 * np.nanmax(still.vision.residual[1])


@pytest.mark.filterwarnings("ignore:Mean of empty slice")  # the metrics of a run stopped with NaN rows
@pytest.mark.parametrize("mount", ["camera.rotation_deg=90", "camera.flip=horizontal"])
def test_a_mounted_camera_defeats_the_model_jacobian(mount):
    """The controller's model Jacobian ignores the mount: turned 90 deg or mirrored along the step,
    the loop runs away (the calibrated Jacobian is what fixes this)."""
    run, m = _run(mount)
    assert run.status != "ok" and not m.settled


def _camera_frames(bits, n=4):
    from microservo.cosim import components

    sc = scenario.load(None, [f"camera.bit_depth={bits}", f"camera.read_noise_grey={2.0 * 2 ** (bits - 8)}"])
    optics = components.build_optics(sc)
    cam = components.build_camera(sc, optics, components.build_scene(sc))
    px = optics.object_pixel_m[0]
    poses = [(0.7 * k * px, -0.4 * k * px, 0.0, 0.0) for k in range(n)]
    return [cam.render(p, k) for k, p in enumerate(poses)], poses


@pytest.mark.parametrize("name", ["seq.tif", "seq"])
def test_12_bit_frames_keep_their_depth_in_files(tmp_path, name):
    frames, _ = _camera_frames(12, n=2)
    assert frames[0].dtype == np.uint16 and int(frames[0].max()) <= 4095
    path = images.write_frames(tmp_path / name, frames, bit_depth=12)
    back = images.read_frames(path)
    assert all(np.array_equal(a, b) and b.dtype == np.uint16 for a, b in zip(frames, back))
    assert images.read_bit_depth(path) == 12
    np.testing.assert_allclose(images.to_unit_float(back[0], 12), frames[0] / 4095.0, rtol=1e-6)
    with pytest.raises(InputError, match="bit_depth = 10"):
        images.write_frames(tmp_path / "x.tif", frames, bit_depth=10)  # 12-bit values do not fit 10 bits
    # 8 bits: nothing recorded beyond the sample size, as before
    images.write_image(tmp_path / "g.png", np.zeros((4, 4), np.uint8), bit_depth=8)
    assert images.read_bit_depth(tmp_path / "g.png") == 8


def test_microservo_track_on_12_bit_frames_matches_8_bit(tmp_path):
    from microservo.analysis.cli import main

    tracks = {}
    for bits in (8, 12):
        frames, _ = _camera_frames(bits)
        path = images.write_frames(tmp_path / f"rec{bits}.tif", frames, bit_depth=bits)
        out = tmp_path / f"tracks{bits}.csv"
        assert main(["track", str(path), "--features", "300,220;350,260", "--out", str(out)]) == 0
        with open(out, newline="") as fh:
            rows = list(csv.DictReader(fh))
        assert all(r["lost"] == "0" for r in rows)
        tracks[bits] = np.array([[float(r["x_px"]), float(r["y_px"]), float(r["residual"])] for r in rows])
    # the image moves by (0.7, 0.4) px per frame: both depths follow it alike
    np.testing.assert_allclose(tracks[12][:, :2], tracks[8][:, :2], atol=0.02)
    np.testing.assert_allclose(tracks[8][-2:, :2] - tracks[8][:2, :2], [[2.1, 1.2]] * 2, atol=0.05)


@pytest.mark.slow
def test_depth_from_focus_on_a_12_bit_stack(tmp_path):
    out = {}
    for bits in (8, 12):
        sc = scenario.load("examples/dfd_serration_100x.toml",
                           ["camera.width_px=320", "camera.height_px=240", f"camera.bit_depth={bits}",
                            f"camera.read_noise_grey={2.0 * 2 ** (bits - 8)}"])
        d = tmp_path / f"dfd{bits}"
        out[bits] = run_dfd_scenario(sc, d, save_stack=True)["truth"]
        assert images.read_bit_depth(d / "stack.tif") == bits
    assert out[12]["coverage"] == pytest.approx(out[8]["coverage"], abs=0.01)
    # the focus measures are ratios of one stack: the depth does not change the map beyond rounding
    assert out[12]["rms_error_um"] == pytest.approx(out[8]["rms_error_um"], rel=0.05)
    assert out[12]["rms_error_um"] < 0.15 * 8.61  # well inside Δ, as at 8 bits
