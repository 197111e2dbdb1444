"""StageServo FMU behaviour with numbers that can fail: step envelope, tracking, encoder,
thermal drift, step-size independence, the plant integration against a closed form."""
from __future__ import annotations

import math

import numpy as np
import pytest

from microservo.errors import FMUParameterError
from microservo.fmus.stage import StageFMU
from microservo.fmus.tuning import rigid_axis, screw_ratio

T = 1.0 / 2200.0          # default PID period, s
Q = 1e-3 / 8000.0         # default linear count size, m (0.125 um)
A_MAX = 0.66              # default linear a_max, m/s^2
V_MAX = 0.010             # default linear v_max, m/s


@pytest.fixture
def stage():
    with StageFMU() as s:
        yield s


def run(stage: StageFMU, n: int, h: float = T, **inputs) -> list:
    out = [stage.step(h, **inputs)]
    out += [stage.step(h) for _ in range(n - 1)]
    return out


def test_position_move_inside_envelope(stage):
    # 100 um X move in position mode: a triangle profile of 2 sqrt(d / a_max) = 24.6 ms.
    d = 100e-6
    t_move = 2.0 * math.sqrt(d / A_MAX)
    states = run(stage, 110, x_target=[d, 0, 0, 0], mode=1)   # 50 ms
    t = np.array([s.time for s in states])
    x = np.array([s.x_enc[0] for s in states])
    fe = np.array([s.following_error[0] for s in states])
    # rise 10 % -> 90 %: of the ideal profile 0.5*sqrt(0.8)... computed from the triangle,
    # t(s) = sqrt(2 s / a) for s <= d/2, and t_move - sqrt(2 (d - s) / a) above.
    t10 = math.sqrt(2 * 0.1 * d / A_MAX)
    t90 = t_move - math.sqrt(2 * 0.1 * d / A_MAX)
    rise = t[np.argmax(x >= 0.9 * d)] - t[np.argmax(x >= 0.1 * d)]
    # one PID tick of sampling plus <= 1 count of lag: 1 ms covers both
    assert abs(rise - (t90 - t10)) < 1e-3
    outside = np.nonzero(np.abs(x - d) > 1.0001 * Q)[0]
    settle = t[outside[-1] + 1]
    # settled to 1 count within 5 ms of the profile's end (loop poles at 157 rad/s: 3 time constants ~ 19 ms
    # would be the no-feed-forward figure; with feed-forward the residual is ~1 count)
    assert settle < t_move + 5e-3
    assert (x - d).max() <= 2 * Q + 1e-15          # overshoot <= 2 counts (quantisation + stiction)
    assert np.abs(fe).max() < 3 * Q                 # following error never beyond 3 counts
    assert abs(x[-1] - d) <= Q                      # parked on the target to one count


def test_velocity_step_tracks_and_settles(stage):
    v = 6.6e-3
    states = run(stage, 88, v_cmd=[v, 0, 0, 0])            # 40 ms at 6.6 mm/s
    # ramp: v / a_max = 10 ms; from 15 ms on the velocity error is steady
    steady = [s for s in states if s.time > 0.015]
    v_mean = np.mean([s.v[0] for s in steady])
    fe = np.array([s.following_error[0] for s in steady])
    # the stage's mean velocity equals the command within 1 % (derivative noise of one count
    # per tick modulates v by ~0.5 %, the mean over 25 ms is much closer)
    assert abs(v_mean - v) / v < 0.01
    assert np.abs(fe).max() <= 1.0001 * Q                # within one count while moving
    # mean current = (Coulomb + viscous * v) / k_f, the rigid-body steady state
    ax = rigid_axis(8.0, screw_ratio(1e-3), 2e-5, 0.05, 50.0, 1e-6)
    i_expected = (5.0 + ax.viscous_eq * v) / ax.force_per_amp
    i_mean = np.mean([s.current[0] for s in steady])
    # the derivative term's one-count spikes (0.33 A for one tick) average out only over
    # whole cycles of the count pattern: 25 ms holds ~5 of them -> 20 % of i_expected
    assert abs(i_mean - i_expected) < 0.2 * i_expected
    # stop: the set-point stops 10 ms after the command goes to 0; error < 1 count 3 ms later
    after = run(stage, 66, v_cmd=[0, 0, 0, 0])
    t_stop = states[-1].time + v / A_MAX
    late = [s for s in after if s.time > t_stop + 3e-3]
    assert max(abs(s.following_error[0]) for s in late) < Q
    assert all(s.v[0] == 0.0 for s in late[-20:])      # stuck by Coulomb friction: exactly at rest


def test_encoder_output_is_quantised(stage):
    states = run(stage, 60, v_cmd=[3e-3, -2e-3, 1e-3, 0.05])
    theta_q = 2 * math.pi / (8000 * 100)
    counts = np.array([[s.x_enc[a] / q for a, q in enumerate((Q, Q, Q, theta_q))] for s in states])
    # multiples of the count size to floating-point rounding of count * q / q
    assert np.allclose(counts, np.round(counts), atol=1e-6, rtol=0)
    x_true = np.array([s.x_true[:3] for s in states])
    x_enc = np.array([s.x_enc[:3] for s in states])
    # floor quantisation: 0 <= x_true - x_enc < q (thermal growth is off by default)
    assert (x_true - x_enc >= -1e-18).all() and (x_true - x_enc < Q).all()
    assert np.unique(counts[:, 0]).size > 30     # it does move through many counts


def test_thermal_drift_reaches_alpha_L_dT():
    alpha, dT, tau = 11.5e-6, 2.0, 0.05
    with StageFMU({"dT_amp": dT, "tau_thermal": tau}) as st:
        s = st.step(20 * tau)                       # 1 s = 20 tau: exp(-20) = 2e-9 of dT left
        # encoder and set-point unchanged: the growth is invisible to the servo
        assert s.x_enc[0] == 0.0 and s.following_error[0] == 0.0
        for a, L in enumerate((0.15, 0.15, 0.05)):
            expected = alpha * L * dT                     # 3.45 um on X/Y, 1.15 um on Z
            # relative 1e-6: the exp(-20) remainder (2e-9) and float rounding only
            assert s.x_true[a] == pytest.approx(expected, rel=1e-6)
        assert s.x_true[3] == 0.0                         # no screw on theta
        # mid-rise: dT(t) = dT_amp (1 - exp(-t / tau)) at t = tau, from the tick grid time
        st.reset()
        s = st.step(tau)
        t_grid = math.floor(tau * 2200 + 1e-6) / 2200
        assert s.x_true[0] == pytest.approx(alpha * 0.15 * dT * (1 - math.exp(-t_grid / tau)), rel=1e-9)


def test_communication_step_independence():
    # same command history applied at 1/30 s points; compare at every 3rd frame (0.1 s = 220 ticks)
    rng = np.random.default_rng(7)
    frames = 15
    cmds = rng.uniform(-8e-3, 8e-3, size=(frames, 4))
    cmds[:, 3] *= 30.0                               # theta in rad/s
    coarse, fine = StageFMU(), StageFMU()
    try:
        got_c = {}
        for k in range(frames):
            s = coarse.step(1 / 30, v_cmd=cmds[k])
            got_c[k + 1] = s
        # fine: 1/2200 steps; a command set at k/30 acts from the first tick at or after k/30,
        # which is the fine communication point ceil(k * 2200 / 30)
        n_total = math.floor(frames * 2200 / 30 + 1e-6)
        tick_of_frame = {k: math.ceil(k * 2200 / 30 - 1e-6) for k in range(frames)}
        frame_at_tick = {v: k for k, v in tick_of_frame.items()}
        last_tick_of = {k: math.floor(k * 2200 / 30 + 1e-6) for k in range(1, frames + 1)}
        states_f = {}
        for j in range(n_total):
            cmd = cmds[frame_at_tick[j]] if j in frame_at_tick else None
            states_f[j + 1] = fine.step(1 / 2200, v_cmd=cmd)
        for k in range(1, frames + 1):
            sc, sf = got_c[k], states_f[last_tick_of[k]]
            assert sc.ticks >= sf.ticks
            # 1e-12 m: the brief's figure; the two runs do identical arithmetic on the tick grid
            np.testing.assert_allclose(sc.x_true, sf.x_true, rtol=0, atol=1e-12)
            np.testing.assert_allclose(sc.v, sf.v, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(sc.x_enc, sf.x_enc)
    finally:
        coarse.close()
        fine.close()


def _feedforward_only_error(substeps: int) -> tuple[float, float]:
    """Largest |x - closed form| (m) over the first 30 ticks, and the final current error (A)."""
    # Feed-forward only (no feedback, no Coulomb): the current command is kaff * a_max from
    # t = 0; the current loop gives i = I (1 - exp(-lam t)); M v' + b v = k_f i has the closed form
    # v = F/b (1 - e^{-beta t}) + A (e^{-lam t} - e^{-beta t}), A = -F / (M (beta - lam)).
    kaff = 2.0
    p = {"x.kp": 0.0, "x.ki": 0.0, "x.kd": 0.0, "x.kvff": 0.0, "x.kaff": kaff, "x.F_coulomb": 0.0,
         "substeps": substeps}
    ax = rigid_axis(8.0, screw_ratio(1e-3), 2e-5, 0.05, 50.0, 1e-6)
    M, b, kf = ax.mass_eq, ax.viscous_eq, ax.force_per_amp
    lam = 2 * math.pi * 2000.0
    F = kf * kaff * A_MAX
    beta = b / M
    A = -F / (M * (beta - lam))

    def x_closed(t):
        return (F / b * (t - (1 - math.exp(-beta * t)) / beta)
                + A * ((1 - math.exp(-lam * t)) / lam - (1 - math.exp(-beta * t)) / beta))

    worst = 0.0
    with StageFMU(p) as st:
        st.step(0.0, v_cmd=[V_MAX, 0, 0, 0])
        for j in range(1, 31):                     # the ramp lasts V_MAX / A_MAX = 33.3 ticks
            s = st.step(T)
            worst = max(worst, abs(s.x_true[0] - x_closed(j * T)))
        di = s.current[0] - kaff * A_MAX * (1 - math.exp(-lam * 30 * T))
    return worst, di


def test_plant_integration_matches_closed_form():
    err4, di = _feedforward_only_error(4)
    # default 4 sub-steps: within 0.01 count (1.25 nm) of the closed form over a 66 um ramp
    # (measured 0.54 nm, from the trapezoidal position rule while the current rises)
    assert err4 < 0.01 * Q
    assert abs(di) < 1e-12            # the current loop is integrated exactly (exponential)
    err16, _ = _feedforward_only_error(16)
    # second order: 4x finer sub-steps cut the error ~16x; demand at least 10x
    assert err16 < err4 / 10


def test_standstill_does_not_chatter():
    # Z holds its gravity load from t = 0 and never moves; X sticks after a short jog.
    with StageFMU() as st:
        states = run(st, 50, v_cmd=[2e-3, 0, 0, 0])
        states = run(st, 2200, v_cmd=[0, 0, 0, 0])[200:]
        assert all(s.x_true[2] == 0.0 and s.v[2] == 0.0 for s in states)
        z_current = 3.0 * 9.80665 * screw_ratio(1e-3) / 0.05      # m g r / Kt
        assert states[-1].current[2] == pytest.approx(z_current, rel=1e-9)
        # X parks with its set-point between two counts (363.6 counts): integral action plus
        # quantisation make the PMAC-like +-1-count dither; the friction law keeps it from
        # chattering, so the true motion stays below one count and the slide sticks often.
        last = states[-1000:]
        x_true = np.array([s.x_true[0] for s in last])
        assert x_true.max() - x_true.min() < Q                  # measured 0.48 count
        assert max(abs(s.following_error[0]) for s in last) <= 1.0001 * Q
        assert np.mean([s.v[0] == 0.0 for s in last]) > 0.2     # stuck in a third of the ticks


@pytest.mark.parametrize("name,value", [
    ("x.mass", -1.0), ("pid_rate_hz", 0.0), ("theta.inertia", 0.0), ("z.counts_per_mm", -5.0),
    ("y.kp", float("nan")), ("tau_thermal", 0.0), ("substeps", 0),
])
def test_invalid_parameter_rejected_naming_it(name, value):
    with pytest.raises(FMUParameterError) as info:
        StageFMU({name: value})
    assert info.value.parameter == name
    assert name in str(info.value) and "allowed" in str(info.value)


def test_unknown_parameter_lists_close_matches():
    with pytest.raises(FMUParameterError, match="x.mass"):
        StageFMU({"x.mas": 3.0})


def test_bad_mode_rejected(stage):
    with pytest.raises(FMUParameterError) as info:
        stage.step(T, mode=[2, 0, 0, 0])
    assert info.value.parameter == "x.mode"


def test_reset_reproduces_the_run(stage):
    a = run(stage, 30, v_cmd=[5e-3, 1e-3, 0, 0.1])[-1]
    stage.reset()
    b = run(stage, 30, v_cmd=[5e-3, 1e-3, 0, 0.1])[-1]
    np.testing.assert_array_equal(a.x_true, b.x_true)
    assert a.ticks == b.ticks == 30


def test_parameters_have_units(stage):
    params = stage.parameters()
    assert params["x.mass"].unit == "kg" and params["x.mass"].start == 8.0
    assert params["theta.counts_per_rev"].start == 8000.0
    assert params["substeps"].type == "Integer"
    assert all(p.unit for p in params.values() if p.type == "Real")


def test_fmu_state_round_trip(stage):
    run(stage, 20, v_cmd=[4e-3, 0, 1e-3, 0])
    slave = stage._slave
    snap = slave.getFMUstate()
    blob = slave.serializeFMUstate(snap)
    t0 = stage.time
    a = run(stage, 40, v_cmd=[-3e-3, 2e-3, 0, 0.2])[-1]
    slave.setFMUstate(slave.deSerializeFMUstate(blob))
    stage._time = t0
    b = run(stage, 40, v_cmd=[-3e-3, 2e-3, 0, 0.2])[-1]
    slave.freeFMUstate(snap)
    # restoring the serialized state replays the same arithmetic: bit-equal
    np.testing.assert_array_equal(a.x_true, b.x_true)
    assert a.ticks == b.ticks


def test_nan_input_rejected(stage):
    with pytest.raises(FMUParameterError) as info:
        stage.step(T, v_cmd=[float("nan"), 0, 0, 0])
    assert info.value.parameter == "x.v_cmd"
