"""Thermal growth: encoder-only positioning drifts by alpha*L*dT; the visual servo holds the part."""
import numpy as np
import pytest

from microservo.cosim import scenario as sc_mod
from microservo.cosim.loop.master import run_scenario
from microservo.cosim.loop.thermal import encoder_only_drift, expected_drift_m, thermal_summary

ALPHA, L_XY = 11.5e-6, 0.15  # the FMU's defaults: steel screws, 150 mm from bearing to nut


@pytest.fixture(scope="module")
def hold():
    sc = sc_mod.load(None, ["optics.objective=500X", "step.px=0", "thermal.dT_K=2.0", "thermal.tau_s=10.0",
                            "run.duration_s=20"])
    run = run_scenario(sc)
    return run, thermal_summary(run, object_pixel_um=87.5 / 500)


def test_encoder_only_drift_is_alpha_L_dT(hold):
    run, th = hold
    t, drift = encoder_only_drift(run.scenario)
    want = expected_drift_m(t, ALPHA, L_XY, 2.0, 10.0)
    # the encoder-holding PID keeps the screw within a count; the growth itself is exact
    np.testing.assert_allclose(drift[:, 0], want, atol=1e-9)
    assert th["encoder_only_drift_xy_um"][0] == pytest.approx(want[-1] * 1e6, rel=1e-6)
    # 2 K on 150 mm of steel screw at 500X: ~ 2.98 um, ~17 px per axis
    assert th["encoder_only_drift_px"] > 15


def test_visual_servo_holds_the_feature_within_the_deadband(hold):
    run, th = hold
    assert run.status == "ok"
    assert th["held_within_deadband"], th
    # the servo undid the growth by moving the screws back: the encoder shift cancels the drift
    # to within the deadband (0.175 um at 500X) plus an encoder count (0.125 um)
    for axis in (0, 1):
        assert th["visual_servo_encoder_correction_um"][axis] == pytest.approx(
            -th["encoder_only_drift_xy_um"][axis], abs=0.175 + 0.125)


def test_expected_drift_closed_form():
    assert expected_drift_m(np.inf, ALPHA, L_XY, 2.0, 10.0) == pytest.approx(ALPHA * L_XY * 2.0)
    assert expected_drift_m(10.0, ALPHA, L_XY, 2.0, 10.0) == pytest.approx(ALPHA * L_XY * 2.0 * (1 - np.exp(-1)))
