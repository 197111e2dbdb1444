"""analysis.stage_model: the linear StageServo axis against closed forms and the FMU itself."""
import math

import control
import numpy as np
import pytest

from analysis import stage_model as sm

T = 1.0 / 30.0


def test_parameters_come_from_the_model_description():
    import xml.etree.ElementTree as ET
    from importlib import resources

    p = sm.fmu_parameters()
    root = ET.fromstring((resources.files("fmus") / "src" / "modelDescription.xml").read_bytes())
    kp = next(v for v in root.iter("ScalarVariable") if v.get("name") == "x.kp").find("Real").get("start")
    assert p["x.kp"] == float(kp)
    assert sm.fmu_parameters({"x.kp": 1.0})["x.kp"] == 1.0


@pytest.mark.parametrize("bad,needle", [({"x.kpp": 1.0}, "x.kpp"), ({"x.kp": "fast"}, "x.kp")])
def test_bad_overrides_name_the_parameter(bad, needle):
    with pytest.raises(sm.StageModelError, match=needle):
        sm.fmu_parameters(bad)


def test_unknown_axis():
    with pytest.raises(sm.StageModelError, match="axis = 'w'"):
        sm.continuous_stage(None, "w")


@pytest.mark.parametrize("axis", ["x", "y", "z", "theta"])
def test_poles_are_the_pid_loop_characteristic_roots(axis):
    # (s + lam)(M s^2 + b s) s + lam kf (kd s^2 + kp s + ki) = 0, and the set-point integrator at s = 0
    p = sm.fmu_parameters()
    a = sm.axis_model(p, axis)
    char = np.polyadd(np.polymul([1.0, a.lam], [a.M, a.b, 0.0, 0.0]), a.lam * a.kf * np.array([a.kd, a.kp, a.ki]))
    want = np.sort_complex(np.concatenate([np.roots(char), [0.0]]))
    got = np.sort_complex(sm.continuous_stage(p, axis).poles())
    # eig vs roots of a polynomial spanning 1e4 in root size: relative 1e-6 is rounding
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


def test_perfect_feed_forward_makes_an_integrator():
    # with an ideal current loop and fmus.tuning's feed-forward (kvff = kd + b/kf, kaff = M/kf)
    # the set-point is tracked exactly: x/u = 1/s at every frequency (checks the w = i - lam kaff u state)
    p = sm.fmu_parameters({"x.f_current_loop": 1e9})
    a = sm.axis_model(p, "x")
    p = sm.fmu_parameters({"x.f_current_loop": 1e9, "x.kvff": a.kd + a.b / a.kf, "x.kaff": a.M / a.kf})
    sys = sm.continuous_stage(p, "x")
    for w in (0.1, 10.0, 150.0, 1000.0):
        s = 1j * w
        # residual current-loop lag ~ w/lam = 1e-6 at 1000 rad/s
        assert complex(np.squeeze(sys(s))) * s == pytest.approx(1.0, abs=1e-5)


def test_discrete_model_tracks_a_held_velocity():
    d = sm.discrete_stage(T, "x")
    assert d.dt == pytest.approx(T)
    # integrator: unit velocity over k frames moves k T; the PID's lag is < 0.1 % of a frame's travel
    y = np.squeeze(control.step_response(d, T=np.arange(8) * T).outputs)
    np.testing.assert_allclose(y, np.arange(8) * T, atol=1e-3 * T)
