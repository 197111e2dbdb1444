"""Focal stacks (microservo.cosim.loop.focal_stack): acquisition through the stage FMU and camera, synthetic stacks."""
import numpy as np
import pytest

from microservo.cosim.loop.focal_stack import acquire_focal_stack, default_z_positions, synthetic_focal_stack
from microservo.cosim.vision.depth import depth_errors, depth_from_focus
from microservo.cosim.vision.focus import focus_measure
from microservo.errors import AcquisitionError, InputError


@pytest.fixture(scope="module")
def rig():
    """A 128x96 px 100X camera on the file serration and the stage FMU (built on first use)."""
    fmus_stage = pytest.importorskip("microservo.fmus.stage")
    from microservo.cosim.microscope.camera import Camera
    from microservo.cosim.microscope.optics import Optics
    from microservo.cosim.microscope.scene import file_serration

    optics = Optics.from_magnification("100X", 100, 0.28, image_size=(128, 96))
    scene = file_serration(seed=0)
    camera = Camera(optics, scene, seed=11, read_noise_grey=2.0, full_well_e=None)
    stage = fmus_stage.StageFMU()
    yield optics, scene, camera, stage
    stage.close()


def _truth_stage_z(optics, scene, pose, focus_z_m=0.0):
    """Stage z of best focus per pixel: a point at height h is in focus at Z = focus_z - h."""
    from microservo.controllers.projection import part_from_pixels

    w, h = optics.image_size
    cols, rows = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    pp = part_from_pixels(np.stack([cols, rows], -1), pose, optics.magnification, optics.pixel_pitch_m,
                          optics.image_size)
    return focus_z_m - scene.height_at(pp[..., 0], pp[..., 1])


def test_acquired_stack_records_encoder_z_and_renders_the_true_pose(rig):
    optics, scene, camera, stage = rig
    z_req = default_z_positions(optics, 12, z_start_m=-235e-6)
    assert np.diff(z_req) == pytest.approx(np.full(11, optics.depth_of_field_m))  # default step: Δ = 8.6 µm
    fs = acquire_focal_stack(stage, camera, z_req, settle_tol_m=0.25e-6, frame_index_start=100)
    assert fs.frames.shape == (12, 96, 128) and fs.frames.dtype == np.uint8
    assert fs.seed == 11
    # settled: encoder within the tolerance of each request (0.25 µm = 2 counts of 0.125 µm)
    assert np.abs(fs.z_encoder_m - z_req).max() <= 0.25e-6
    # true and encoder z differ by less than one count plus the friction dead zone
    assert np.abs(fs.z_true_m - fs.z_encoder_m).max() < 0.25e-6
    assert np.all(fs.settle_time_s > 0)
    # each frame is the camera's frame at the recorded TRUE pose (rendering is deterministic)
    for k in (0, 7):
        np.testing.assert_array_equal(fs.frames[k], camera.render(tuple(fs.poses_true[k]), 100 + k))
        assert fs.poses_true[k][2] == fs.z_true_m[k]
    # depth from the encoder z: every measure finds the serration's surface
    truth = _truth_stage_z(optics, scene, fs.poses_true[0])
    for method in ("fft", "tenengrad"):
        dm = depth_from_focus(focus_measure(fs.frames, method, window_px=15, optics=optics), fs.z_encoder_m,
                              method=method, border_px=7)
        err = depth_errors(dm.depth_m, truth, dm.reliable)
        assert dm.coverage > 0.7  # all but the 7 px border (0.74 of 128x96 is inside it)
        # 0.15 Δ: the 3-point Gaussian bias (<= 0.06 Δ), noise, the crest inside the windows
        assert err["rms_m"] < 0.15 * optics.depth_of_field_m, (method, err)


def test_settling_timeout_and_bad_positions(rig):
    optics, _scene, camera, stage = rig
    with pytest.raises(AcquisitionError, match="did not settle"):
        acquire_focal_stack(stage, camera, [5e-3, 5.1e-3, 5.2e-3], timeout_s=2e-3)  # 5 mm in 2 ms
    with pytest.raises(InputError, match="at least 3"):
        acquire_focal_stack(stage, camera, [0.0, 1e-6])
    with pytest.raises(InputError, match="step 1 -> 2"):
        acquire_focal_stack(stage, camera, [0.0, 1e-5, 1e-5, 2e-5])
    with pytest.raises(InputError, match="n_frames=2"):
        default_z_positions(optics, 2)


def test_synthetic_stack_is_seeded_and_sharpest_at_the_true_depth():
    z = np.arange(10) * 8.6e-6
    truth = np.full((40, 60), z[4])
    truth[:, 30:] = z[6]
    a = synthetic_focal_stack(truth, z, seed=5)
    b = synthetic_focal_stack(truth, z, seed=5)
    c = synthetic_focal_stack(truth, z, seed=6)
    np.testing.assert_array_equal(a.frames, b.frames)
    assert not np.array_equal(a.frames, c.frames)
    f = focus_measure(a.frames, "variance", window_px=7)
    best = np.argmax(f, axis=0)
    assert (best[:, :24] == 4).mean() > 0.98 and (best[:, 36:] == 6).mean() > 0.98
