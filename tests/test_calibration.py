"""Calibration: the image-to-stage map fitted from known stage moves (closed forms), the routine on rotated and
flipped cameras, and the calibrated servo that works where the model map fails."""
import json

import numpy as np
import pytest

from microservo.analysis.cli import main
from microservo.controllers.calibration import calibrated_jacobian, describe, fit_image_map
from microservo.cosim import scenario as sc_mod
from microservo.cosim.experiments.calibration import calibrate, move_pattern
from microservo.cosim.loop.master import run_scenario
from microservo.errors import InputError

PX_100X_UM = 0.875  # 87.5 µm effective pitch / 100


def rotation(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def test_the_fit_recovers_a_known_map_and_describes_it():
    model = np.diag([1e6, -1e6]) / PX_100X_UM               # px/m: +X right, +Y up (rows down)
    true = rotation(30.0) @ model * 1.01
    moves = move_pattern(2, 3.5e-6)
    rng = np.random.default_rng(3)
    D = (moves @ true.T)[:, None, :] + rng.normal(0, 0.01, (len(moves), 4, 2))   # 4 features, 0.01 px noise
    A, resid = fit_image_map(moves, D)
    np.testing.assert_allclose(A, true, rtol=2e-3)
    assert np.sqrt(np.mean(resid ** 2)) < 0.015
    d = describe(A, model)
    assert d["rotation_deg"] == pytest.approx(30.0, abs=0.2) and not d["flipped"]
    assert d["pixel_size_um"] == pytest.approx([PX_100X_UM / 1.01] * 2, rel=2e-3)
    assert abs(d["shear_deg"]) < 0.2
    flipped = describe(np.diag([-1.0, 1.0]) @ model, model)
    assert flipped["flipped"]


def test_the_calibrated_jacobian_tiles_the_map_for_the_servoed_dofs():
    A = np.array([[1.0, 2.0], [3.0, 4.0]])
    J = calibrated_jacobian(A, ("x", "y"), 3, ("y", "x"))
    assert J.shape == (6, 2) and np.array_equal(J[2:4], [[2.0, 1.0], [4.0, 3.0]])
    with pytest.raises(InputError, match="theta"):
        calibrated_jacobian(A, ("x", "y"), 1, ("x", "theta"))


@pytest.mark.parametrize("overrides, rot, flipped", [([], 0.0, False),
                                                      (["camera.rotation_deg=90"], 90.0, False),
                                                      (["camera.flip=horizontal"], 0.0, True)])
def test_the_routine_recovers_the_pixel_size_and_the_mounting(overrides, rot, flipped):
    rec = calibrate(sc_mod.load(None, overrides))
    assert rec["pixel_size_um"] == pytest.approx([PX_100X_UM, PX_100X_UM], rel=0.01)
    assert rec["flipped"] is flipped
    if not flipped:
        assert rec["rotation_deg"] == pytest.approx(rot, abs=0.5)
    assert rec["residual_rms_px"] < 0.3   # encoder counts are 0.14 px at 100X


@pytest.mark.parametrize("mount", ["camera.rotation_deg=90", "camera.flip=vertical"])
def test_a_mounted_camera_servos_with_the_calibrated_map_and_fails_with_the_model_map(tmp_path, mount, capsys):
    cal = tmp_path / "cal"
    assert main(["calibrate", "--out", str(cal), "--set", mount]) == 0
    data = json.loads((cal / "calibration.json").read_text())
    assert data["format"] == 1 and (cal / "calibration.png").stat().st_size > 10_000
    good = sc_mod.load(None, [mount, "controller.jacobian=calibrated",
                              f"controller.calibration={cal / 'calibration.json'}", "step.direction_deg=90"])
    run = run_scenario(good)
    assert run.status == "ok"
    err = np.abs(run.vision.true_features_px[-1] - run.desired_px).max()
    assert err < 1.0                                            # held within the 1 px deadband
    # the model map: the preflight predicts it and refuses, the run (forced) fails and says why
    capsys.readouterr()
    assert main(["run", "--out", str(tmp_path / "m"), "--set", mount, "--set", "step.direction_deg=90"]) == 2
    err_text = capsys.readouterr().err
    assert "predicted unstable" in err_text and "microservo calibrate" in err_text
    bad = run_scenario(sc_mod.load(None, [mount, "step.direction_deg=90"]))
    assert bad.status in ("lost", "diverged") and "controller.jacobian = 'model'" in bad.message


def test_a_bad_calibration_file_is_named(tmp_path):
    f = tmp_path / "calibration.json"
    f.write_text('{"format": 1, "dofs": ["x"], "matrix_px_per_um": [[1.0], [0.0]]}')
    with pytest.raises(InputError, match="controller.dofs"):
        run_scenario(sc_mod.load(None, ["controller.jacobian=calibrated", f"controller.calibration={f}"]))
    f.write_text("not json")
    with pytest.raises(InputError, match="controller.calibration"):
        run_scenario(sc_mod.load(None, ["controller.jacobian=calibrated", f"controller.calibration={f}"]))
