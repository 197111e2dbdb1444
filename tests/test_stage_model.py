"""microservo.analysis.stage_model: the linear StageServo axis against closed forms and the FMU itself."""

import control
import numpy as np
import pytest

from microservo.analysis import stage_model as sm
from microservo.errors import InputError

T = 1.0 / 30.0


def test_parameters_come_from_the_model_description():
    import xml.etree.ElementTree as ET
    from importlib import resources

    p = sm.fmu_parameters()
    root = ET.fromstring((resources.files("microservo.fmus") / "src" / "modelDescription.xml").read_bytes())
    kp = next(v for v in root.iter("ScalarVariable") if v.get("name") == "x.kp").find("Real").get("start")
    assert p["x.kp"] == float(kp)
    assert sm.fmu_parameters({"x.kp": 1.0})["x.kp"] == 1.0


@pytest.mark.parametrize("bad,needle", [({"x.kpp": 1.0}, "x.kpp"), ({"x.kp": "fast"}, "x.kp")])
def test_bad_overrides_name_the_parameter(bad, needle):
    with pytest.raises(InputError, match=needle):
        sm.fmu_parameters(bad)


def test_unknown_axis():
    with pytest.raises(InputError, match="axis = 'w'"):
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
    # with an ideal current loop and microservo.fmus.tuning's feed-forward (kvff = kd + b/kf, kaff = M/kf)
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
    for ticks in (0.0, 1.0):
        d = sm.discrete_stage(T, "x", input_delay_ticks=ticks)
        assert d.dt == pytest.approx(T)
        # integrator: unit velocity held from t = tau moves k T - tau by frame k; the PID's own lag
        # (feed-forward cancels the rigid body) is < 0.1 % of a frame's travel
        tau = ticks / sm.fmu_parameters()["pid_rate_hz"]
        y = np.squeeze(control.step_response(d, T=np.arange(8) * T).outputs)
        np.testing.assert_allclose(y[1:], np.arange(1, 8) * T - tau, atol=1e-3 * T)


def test_delayed_hold_is_the_undelayed_model_shifted():
    # closed form check of the modified z-transform: a delay tau of the held input equals
    # the continuous model driven by the shifted staircase (fine-grid simulation as oracle)
    p = sm.fmu_parameters()
    u = np.array([1e-3, 1e-3, -5e-4, 0.0, 2e-4, 2e-4])
    d = sm.discrete_stage(T, "x", p, input_delay_ticks=10)
    y = np.squeeze(control.forced_response(d, T=np.arange(7) * T, U=np.append(u, 0.0)).outputs)
    tau = 10 / p["pid_rate_hz"]
    tf = np.linspace(0.0, 6 * T, 6 * 4000 + 1)
    k = np.floor((tf - tau) / T + 1e-9).astype(int)
    U = np.where(tf >= tau, u[np.clip(k, 0, 5)], 0.0)
    yc = np.squeeze(control.forced_response(sm.continuous_stage(p, "x"), T=tf, U=U).outputs)[::4000]
    # the fine grid's linear interpolation of the staircase edges: ~dt * du = 8e-9 s * 1e-3 m/s
    np.testing.assert_allclose(y, yc, atol=2e-9)


def velocity_sequence(n=45, seed=7):
    """Seeded held velocity commands: random walk in 0.3 mm/s steps within +/- 1 mm/s."""
    rng = np.random.default_rng(seed)
    return np.clip(np.cumsum(rng.uniform(-0.3e-3, 0.3e-3, n)), -1e-3, 1e-3)


@pytest.mark.parametrize("axis,index", [("x", 0), ("y", 1)])
def test_linear_model_matches_the_fmu(axis, index):
    stage = pytest.importorskip("microservo.fmus.stage")
    u = velocity_sequence()
    n = len(u)
    with stage.StageFMU() as fmu:
        # the model reads the same parameters the FMU carries
        fmu_params = {k: float(v.start) for k, v in fmu.parameters().items()}
        assert fmu_params == sm.fmu_parameters()
        x0 = fmu.state().x_true[index]
        xs = [0.0]
        for k in range(n):
            v = np.zeros(4)
            v[index] = u[k]
            xs.append(fmu.step(T, v_cmd=v).x_true[index] - x0)
    xs = np.array(xs)
    t = np.arange(n + 1) * T
    y = np.squeeze(control.forced_response(sm.discrete_stage(T, axis), T=t, U=np.append(u, 0.0)).outputs)
    ideal = np.concatenate([[0.0], np.cumsum(u) * T])
    assert np.abs(xs).max() > 300e-6  # the sequence travels ~0.35 mm: large against friction and counts
    # Tolerance 0.5 um = 4 encoder counts (0.125 um each): the PID holds the position to a few
    # counts against 5 N of Coulomb friction, the tick grid drifts +/- 1/3 tick (0.15 ms) against
    # the frames (0.15 um at 1 mm/s), and the set-point slew at a_max lags a 0.3 mm/s change by
    # dv^2/(2 a_max) = 0.07 um. Measured: 0.32 um.
    assert np.abs(xs - y).max() < 0.5e-6
    # and it beats the ideal integrator T/(z-1) of eq. 15 (measured 0.74 um), mostly by the tick delay
    assert np.abs(xs - y).max() < 0.7 * np.abs(xs - ideal).max()
