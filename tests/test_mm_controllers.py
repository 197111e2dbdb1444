"""The controllers on a Micro-Manager core (the simulated one): the visual servo against the native master (a
camera turned 90° too, with the model map and with the map `calibrate --mm` fitted), the safety layer,
calibration of the pixel size and of turned and mirrored cameras, the software autofocus, and an MDA focal stack
against the native one. Seeded, so every number is reproducible."""
import json

import numpy as np
import pytest

from microservo.cosim.mm.extra import available  # sets PYMM_LOG_FILE before pymmcore-plus loads

if not available():
    pytest.skip("needs the extra microservo[mm]", allow_module_level=True)

from microservo.analysis.cli import main  # noqa: E402
from microservo.controllers.calibration import describe  # noqa: E402
from microservo.cosim import components  # noqa: E402
from microservo.cosim import scenario as sc_mod  # noqa: E402
from microservo.cosim.experiments.dfd import run_dfd_scenario  # noqa: E402
from microservo.cosim.loop.master import run_scenario  # noqa: E402
from microservo.cosim.metrics import step_metrics  # noqa: E402
from microservo.cosim.mm.autofocus import software_autofocus, use_software_autofocus  # noqa: E402
from microservo.cosim.mm.calibration import calibrate_core  # noqa: E402
from microservo.cosim.mm.core import sim_core  # noqa: E402
from microservo.cosim.mm.experiments import calibrate_mm, model_image_map, run_dfd_mm, run_servo_mm  # noqa: E402
from microservo.cosim.mm.safety import SafeStage, SafetyLimits, SafetyStop  # noqa: E402
from microservo.cosim.mm.servo import servo_core  # noqa: E402

T = 1 / 30
SETTLE_UM = 0.25


# ------------------------------------------------------------------------------ the visual servo


@pytest.mark.parametrize("seed", [1, 2])
def test_the_50px_step_at_100x_settles_within_one_frame_of_the_native_master(seed):
    sc = sc_mod.load(None, [f"run.seed={seed}"])
    native = run_scenario(sc)
    mm = run_servo_mm(sc)
    assert native.status == "ok" and mm.run.status == "ok", mm.run.message
    s_native = step_metrics(native.vision.t_s, native.vision.error_px, native.step_vector_px, 1.0).settling_time_s
    s_mm = mm.summary["settling_time_s"]
    assert abs(s_mm - s_native) <= T + 1e-9, (s_mm, s_native)
    assert s_mm <= 0.1 + T + 1e-9 and mm.summary["overshoot_pct"] <= 5.0
    # the same seeded part placement and features: the same desired positions
    np.testing.assert_allclose(mm.run.desired_px, native.desired_px, atol=1e-9)
    # the stage really moved the 50 px = 43.75 µm, within the deadband (1 px = 0.875 µm)
    moved_um = (mm.run.stage.x_true[-1, 0] - mm.run.stage.x_true[0, 0]) * 1e6
    assert abs(moved_um - 43.75) <= 0.875
    lat = mm.summary["micromanager"]["latency"]
    assert lat["median_frames"] == pytest.approx(1.0) and lat["late_frames"] == 0  # each move ends within T
    assert mm.summary["frames"] == native.vision.t_s.size == 31


@pytest.fixture(scope="module")
def calibration_90(tmp_path_factory):
    """calibration.json of a camera turned 90°, written by `microservo calibrate --mm`."""
    out = tmp_path_factory.mktemp("cal90")
    assert main(["calibrate", "--mm", "--set", "camera.rotation_deg=90", "--out", str(out)]) == 0
    return out / "calibration.json"


def test_a_90_degree_camera_on_the_calibrated_map_settles_within_one_frame_of_the_native_master(calibration_90):
    sc = sc_mod.load(None, ["camera.rotation_deg=90", "controller.jacobian=calibrated",
                            f"controller.calibration={calibration_90}"])
    native = run_scenario(sc)
    mm = run_servo_mm(sc)
    assert native.status == "ok" and mm.run.status == "ok", mm.run.message
    s_native = step_metrics(native.vision.t_s, native.vision.error_px, native.step_vector_px, 1.0).settling_time_s
    s_mm = mm.summary["settling_time_s"]
    assert abs(s_mm - s_native) <= T + 1e-9, (s_mm, s_native)
    assert s_mm <= 0.1 + T + 1e-9 and mm.summary["overshoot_pct"] <= 5.0
    np.testing.assert_allclose(mm.run.desired_px, native.desired_px, atol=1e-9)
    # the map the servo used is the calibration's (90° off the model), not the core's true affine
    J = np.array(mm.summary["micromanager"]["image_map_px_per_um"])
    np.testing.assert_allclose(J, json.loads(calibration_90.read_text())["matrix_px_per_um"], rtol=1e-12)
    # the ground truth is the projection with the mount: the tracker measures it (within 0.2 px) ...
    v = mm.run.vision
    assert np.max(np.abs(v.features_px - v.true_features_px)) <= 0.2
    # ... and the features really ended within the deadband (1 px) of x_D
    assert np.max(np.abs(v.true_features_px[-1] - mm.run.desired_px)) <= 1.0
    # this camera sees +Y as +column: the 50 px step is 43.75 µm along the stage's +Y
    moved_um = (mm.run.stage.x_true[-1, :2] - mm.run.stage.x_true[0, :2]) * 1e6
    assert moved_um == pytest.approx([0.0, 43.75], abs=0.875)


def test_servo_core_on_any_core_servos_on_the_scenarios_calibration_not_the_cores_affine(calibration_90):
    sc = sc_mod.load(None, ["camera.rotation_deg=90", "controller.jacobian=calibrated",
                            f"controller.calibration={calibration_90}"])
    with sim_core(sc) as core:
        # a rig's preset still saying "unturned camera": the servo must not believe it
        core.setPixelSizeAffine(core.getCurrentPixelSizeConfig(), [-0.875, 0.0, 0.0, 0.0, 0.875, 0.0])
        rec = servo_core(core, sc)
    assert rec.status == "ok", rec.message
    np.testing.assert_allclose(rec.image_map_px_per_m * 1e-6, json.loads(calibration_90.read_text())["matrix_px_per_um"],
                               rtol=1e-12)
    assert np.max(np.abs(rec.error_px[-1])) <= 1.0  # within the deadband of x_D


def test_a_90_degree_camera_on_the_model_map_fails_as_natively_and_says_why():
    sc = sc_mod.load(None, ["camera.rotation_deg=90"])
    native = run_scenario(sc)
    mm = run_servo_mm(sc)
    assert mm.run.status in ("lost", "diverged") and mm.run.status == native.status, mm.run.message
    sentence = components.mount_sentence(mm.run.optics)
    assert "rotated 90 deg" in sentence and mm.run.message.endswith(sentence) and native.message.endswith(sentence)
    assert mm.summary["status"] == mm.run.status and mm.summary["message"] == mm.run.message
    assert len(mm.run.vision.t_s) <= 3  # the wrong map moves the features away at once


def test_servo_mm_writes_what_run_writes(tmp_path):
    out = tmp_path / "mm"
    assert main(["servo-mm", "--out", str(out), "--set", "run.duration_s=0.3"]) == 0
    for name in ("summary.json", "vision.csv", "stage.csv", "scenario.toml", "step_response.png", "commands.csv"):
        assert (out / name).stat().st_size > 0, name
    assert main(["run", "--out", str(tmp_path / "n"), "--set", "run.duration_s=0.3"]) == 0
    s = json.loads((out / "summary.json").read_text())
    native = json.loads((tmp_path / "n" / "summary.json").read_text())
    assert set(native) <= set(s)  # every key of `microservo run`'s summary, and the micromanager block
    assert s["status"] == "ok" and s["micromanager"]["commands_sent"] >= 2


def test_the_servo_stops_on_a_lost_feature():
    sc = sc_mod.load(None)
    with sim_core(sc) as core:
        scope = core.microscope
        knocks = []

        def knock(label, x, y):  # after the servo's second move the sample is knocked 60 µm (69 px) aside
            if len(knocks) == 1:
                scope.move_xy_um(x + 60.0, y)
            knocks.append((x, y))

        core.events.XYStagePositionChanged.connect(knock)
        rec = servo_core(core, sc)
        moves = scope.moves
    assert rec.status == "lost" and "lost" in rec.message, rec.message
    assert len(rec.t_s) == 3 and rec.lost[-1].sum() >= 4 and not rec.lost[:-1].any()  # lost in the frame after it
    assert np.all(rec.move_um[-1] == 0.0) and len(rec.commands) == 2 == len(knocks)  # nothing sent after the loss
    assert moves == 3  # the servo's two and the knock


def test_the_servo_refuses_a_step_beyond_the_travel_limit():
    sc = sc_mod.load(None)
    with sim_core(sc) as core:
        rec = servo_core(core, sc, limits=SafetyLimits(travel_x_um=(-10.0, 10.0), travel_y_um=(-10.0, 10.0)))
        scope = core.microscope
        assert scope.moves == 0 and core.getXYPosition() == (0.0, 0.0)  # refused before anything moved
    assert rec.status == "travel" and "travel limit x -10 .. 10" in rec.message
    assert len(rec.t_s) == 1 and rec.commands == []


def test_the_servo_refuses_a_step_longer_than_the_maximum():
    sc = sc_mod.load(None)
    with sim_core(sc) as core:
        rec = servo_core(core, sc, limits=SafetyLimits(max_step_um=20.0))
        assert core.microscope.moves == 0
    assert rec.status == "step" and "maximum step 20" in rec.message


def test_a_dry_run_logs_the_commands_and_moves_nothing():
    sc = sc_mod.load(None)
    with sim_core(sc) as core:
        rec = servo_core(core, sc, limits=SafetyLimits(dry_run=True, diverge_px=200.0), n_frames=4)
        assert core.microscope.moves == 0 and core.getXYPosition() == (0.0, 0.0)
    assert rec.status == "ok" and len(rec.commands) == 4 and not any(c.sent for c in rec.commands)
    # the image does not change (but for its noise), so each frame commands the same move; the targets add up
    dx = [c.delta_um[0] for c in rec.commands]
    assert dx == pytest.approx([dx[0]] * 4, rel=1e-3) and dx[0] == pytest.approx(0.8 * 43.75, rel=0.05)
    assert [c.target_um[0] for c in rec.commands] == pytest.approx(np.cumsum(dx))


def test_the_safety_layer_on_its_own():
    sc = sc_mod.load(None)
    with sim_core(sc) as core:
        safe = SafeStage(core, SafetyLimits(travel_x_um=(-50, 50), travel_z_um=(-5, 5), max_z_step_um=3.0,
                                            diverge_px=10.0))
        safe.move_xy_relative(40.0, 0.0)
        with pytest.raises(SafetyStop, match="travel limit x -50 .. 50") as exc:
            safe.move_xy_relative(20.0, 0.0)
        assert exc.value.reason == "travel" and core.getXYPosition()[0] == pytest.approx(40.0, abs=SETTLE_UM)
        with pytest.raises(SafetyStop, match="maximum step 3"):
            safe.move_z_relative(4.0)
        with pytest.raises(SafetyStop) as exc:
            safe.check_features([False, True], 0.5)
        assert exc.value.reason == "lost"
        with pytest.raises(SafetyStop) as exc:
            safe.check_features([False, False], 10.5)
        assert exc.value.reason == "diverged"
        safe.check_features([False, False], 9.5)
        assert [c.sent for c in safe.log] == [True]


# ------------------------------------------------------------------------------ calibration


@pytest.mark.parametrize("rotation_deg, flip, turned_deg", [(0, "none", 0.0), (90, "none", 90.0), (30, "none", 30.0),
                                                        (30, "vertical", -30.0)])
def test_calibration_through_the_core_recovers_the_pixel_size_and_the_camera_mount(rotation_deg, flip, turned_deg):
    """The camera model renders the mount (any angle, a flip); the fit finds it from the frames."""
    sc = sc_mod.load(None, [f"camera.rotation_deg={rotation_deg}", f"camera.flip={flip}"])
    rec = calibrate_mm(sc)
    with sim_core(sc, start_jitter=False) as core:
        scope = core.microscope
        truth = describe(scope.image_map_px_per_m, model_image_map(scope.optics))
    # the true map is the model's turned by the mount (a vertical flip and +30° read as flipped at -30°)
    assert truth["rotation_deg"] == pytest.approx(turned_deg, abs=1e-9) and truth["flipped"] is (flip != "none")
    assert rec["pixel_size_um"] == pytest.approx([0.875, 0.875], rel=0.01)  # 100X: 87.5 µm / 100
    assert rec["rotation_deg"] == pytest.approx(turned_deg, abs=0.5)
    assert rec["flipped"] is truth["flipped"] and abs(rec["shear_deg"]) < 0.1
    np.testing.assert_allclose(rec["affine_um_per_px"], rec["true_affine_um_per_px"], atol=0.01 * 0.875)


def test_calibration_applies_the_fitted_affine_to_the_core():
    sc = sc_mod.load(None)
    with sim_core(sc, start_jitter=False) as core:
        core.setPixelSizeAffine(core.getCurrentPixelSizeConfig(), [1.0, 0, 0, 0, 1.0, 0])  # a wrong affine
        rec = calibrate_core(core, sc, apply=True)
        assert core.getPixelSizeAffine() == pytest.approx(rec["affine_um_per_px"])
        assert core.getPixelSizeAffine() == pytest.approx((-0.875, 0, 0, 0, 0.875, 0), abs=0.01)
        assert core.getXYPosition() == pytest.approx((0.0, 0.0), abs=SETTLE_UM)  # the moves end at the start


def test_calibrate_command_through_the_core_writes_calibration_json(calibration_90):
    rec = json.loads(calibration_90.read_text())
    assert rec["rotation_deg"] == pytest.approx(90.0, abs=0.5) and rec["format"] == 1
    assert rec["true_affine_um_per_px"] == [0.0, -0.875, 0.0, -0.875, 0.0, 0.0]  # +X moves features to +row, +Y to +column
    assert (calibration_90.parent / "calibration.png").stat().st_size > 0


# ------------------------------------------------------------------------------ focus


def test_the_software_autofocus_finds_focus_and_returns_its_curve():
    sc = sc_mod.load(None)
    with sim_core(sc, start_jitter=False) as core:
        o = core.microscope.optics
        delta_um = o.depth_of_field_m * 1e6  # 8.6 µm
        core.setPosition(12.0)  # the part is in focus at z = 0
        res = software_autofocus(core, step_um=delta_um / 2, optics=o)
    assert res.success and res.phase == "hold" and res.z_start_um == pytest.approx(12.0, abs=SETTLE_UM)
    assert abs(res.z_um) <= delta_um / 4 and abs(res.z_peak_um) <= delta_um / 4
    assert len(res.curve_z_um) == len(res.curve_measure) >= 3
    best = int(np.argmax(res.curve_measure))
    assert abs(res.curve_z_um[best] - res.z_peak_um) <= delta_um / 2  # the peak lies by the best sample


def test_the_software_autofocus_inside_an_mda_centres_the_z_stack_on_focus():
    import useq

    sc = sc_mod.load(None)
    with sim_core(sc, start_jitter=False) as core:
        o = core.microscope.optics
        engine = use_software_autofocus(core, step_um=o.depth_of_field_m * 1e6 / 2, optics=o)
        zs = []
        core.mda.events.frameReady.connect(lambda img, ev, md: zs.append(md["position"]["z"]))
        seq = useq.MDASequence(stage_positions=[useq.Position(x=0.0, y=0.0, z=-10.0)],
                               z_plan=useq.ZRangeAround(range=4, step=2),
                               autofocus_plan=useq.AxesBasedAF(autofocus_device_name="Z", axes=("p",)))
        core.mda.run(seq)
    (_, af), = engine.results
    assert af.success and abs(af.z_um) <= o.depth_of_field_m * 1e6 / 4
    assert zs == pytest.approx([af.z_um - 2.0, af.z_um, af.z_um + 2.0], abs=SETTLE_UM)


@pytest.mark.slow
def test_an_mda_z_stack_gives_the_native_depth_map_within_a_tenth_of_delta(tmp_path):
    sc = sc_mod.load("examples/dfd_serration_100x.toml")
    native = run_dfd_scenario(sc, tmp_path / "native")
    mm = run_dfd_mm(sc, tmp_path / "mm")
    assert mm["source"].startswith("Micro-Manager") and (tmp_path / "mm" / "mda.ome.tiff").stat().st_size > 0
    # the MDA's own OME-TIFF and the encoder z it recorded, through `microservo dfd --stack`
    out = tmp_path / "stack"
    assert main(["dfd", "--stack", str(tmp_path / "mm" / "mda.ome.tiff"), "--z-list", str(tmp_path / "mm" / "z_um.txt"),
                 "--objective", "100X", "--out", str(out)]) == 0
    a = np.load(tmp_path / "native" / "depth_um.npy")
    b = np.load(out / "depth_um.npy")
    both = np.isfinite(a) & np.isfinite(b)
    assert both.sum() >= 0.99 * np.isfinite(a).sum()
    delta_um = native["depth_of_field_um"]
    rms = float(np.sqrt(np.mean((a[both] - b[both]) ** 2)))
    assert rms <= 0.1 * delta_um, (rms, delta_um)
    assert mm["truth"]["rms_error_um"] == pytest.approx(native["truth"]["rms_error_um"], abs=0.1 * delta_um)
