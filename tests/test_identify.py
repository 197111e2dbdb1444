"""microservo.analysis.identify: a stage's closed loop identified through the master's drive (synthetic plants, the FMU)."""
from pathlib import Path

import control
import numpy as np
import pytest

from microservo.analysis import identify as idf
from microservo.analysis import stage_model as sm
from microservo.analysis.design import DesignInputs, design_from_scenario, design_matrices
from microservo.analysis.design_stage import StageModel, held_velocity_response, stage_for
from microservo.analysis.prediction import closed_loop, figures, step_input, step_response
from microservo.cosim import scenario
from microservo.cosim.loop.drive import StageDrive
from microservo.errors import InputError
from microservo.fmus.axes import AXIS_INDEX
from microservo.fmus.interface import Stage, StageSamples, StageState
from microservo.fmus.stage import StageFMU

T = 1.0 / 30.0
#: A second-order increment model: poles 0.75 +- 0.35j (|p| = 0.83), B(1)/A(1) = 1.
A2, B2 = np.array([1.0, -1.5, 0.685]), np.array([0.1, 0.085])


class SyntheticStage:
    """A stand-in :class:`~microservo.fmus.interface.Stage` with a known linear response on X and Y.

    ``kind = "velocity"``: the position increment per step obeys ``A(q) d = h B(q) v(t - 1)``
    (``a``, ``b``: coefficients in ``q^-1``), so the velocity gain is ``B(1) / A(1)``.
    ``kind = "position"``: the continuous ``G(s)`` (m per m of set-point) with the target held
    over each step (exact zero-order hold at the step ``h``). ``noise_m``: white reading noise
    (m) from a generator seeded once, so the two records see different noise.
    """

    name = "synthetic"
    fmu_file = Path("synthetic.fmu")
    axes = ("x", "y")
    has_encoders = False
    has_thermal_growth = False

    def __init__(self, kind: str, a=None, b=None, G=None, noise_m: float = 0.0, seed: int = 0):
        self.kind, self.commands = kind, (kind,)
        self.a, self.b = (np.asarray(a, float), np.asarray(b, float)) if kind == "velocity" else (None, None)
        self.G = control.ss(G) if G is not None else None
        self.noise_m, self.rng = noise_m, np.random.default_rng(seed)
        self._disc = {}
        self.reset()

    def reset(self):
        self._t = 0.0
        self._pos = np.zeros(4)
        self._target = np.zeros(4)
        self._v = np.zeros(4)
        if self.kind == "velocity":
            self._d_hist = np.zeros((2, len(self.a) - 1))
            self._u_hist = np.zeros((2, len(self.b)))
        else:
            self._x = np.zeros((2, self.G.nstates))

    @property
    def time(self):
        return self._t

    def _reading(self):
        p = self._pos.copy()
        p[:2] += self.noise_m * self.rng.standard_normal(2)
        return p

    def state(self):
        p, nan = self._reading(), np.full(4, np.nan)
        return StageState(self._t, p, p, nan, nan, nan, np.zeros(4, bool), 0)

    def _advance(self, h):
        for i in range(2):
            if self.kind == "velocity":
                self._u_hist[i] = np.concatenate([[self._v[i]], self._u_hist[i, :-1]])
                d = h * float(self.b @ self._u_hist[i]) - float(self.a[1:] @ self._d_hist[i])
                if len(self._d_hist[i]):
                    self._d_hist[i] = np.concatenate([[d], self._d_hist[i, :-1]])
                self._pos[i] += d
            else:
                if h not in self._disc:
                    self._disc[h] = control.c2d(self.G, h, "zoh")
                g = self._disc[h]
                self._x[i] = g.A @ self._x[i] + g.B[:, 0] * self._target[i]
                self._pos[i] = float((g.C @ self._x[i])[0])

    def step_samples(self, h, n, v_cmd=None, x_target=None, mode=None):
        if v_cmd is not None:
            self._v = np.array(v_cmd, float)
        if x_target is not None:
            self._target = np.array(x_target, float)
        rows, ts = [], []
        for _ in range(n):
            self._advance(h)
            self._t += h
            ts.append(self._t)
            rows.append(self._reading())
        P, nan = np.array(rows), np.full((n, 4), np.nan)
        last = StageState(self._t, P[-1], P[-1], nan[-1], nan[-1], nan[-1], np.zeros(4, bool), 0)
        return StageSamples(np.array(ts), P, P, nan, nan, nan, np.zeros((n, 4), bool), last)

    def parameters(self):
        return {}

    def close(self):
        pass


def second_order(f_hz: float, zeta: float) -> control.TransferFunction:
    w = 2 * np.pi * f_hz
    return control.tf([w * w], [1.0, 2 * zeta * w, w * w])


def test_the_stand_in_is_a_stage():
    assert isinstance(SyntheticStage("velocity", A2, B2), Stage)


# ----------------------------------------------------------------------------- pure functions

def test_nrmse_definition():
    s = np.array([1.0, 3.0, -2.0, 5.0])
    assert idf.nrmse(s, s) == 1.0
    assert idf.nrmse(s, np.full(4, s.mean())) == pytest.approx(0.0, abs=1e-15)
    assert idf.nrmse(s, 0.9 * s) == pytest.approx(1 - 0.1 * np.linalg.norm(s) / np.linalg.norm(s - s.mean()))
    # per segment: the mean of each contiguous run of the mask
    m = np.array([True, True, False, True])
    ref = np.array([2.0, 2.0, 0.0, 5.0])
    want = 1 - np.linalg.norm((s - 0.5 * s)[m]) / np.linalg.norm((s - ref)[m])
    assert idf.nrmse(s, 0.5 * s, m, per_segment=True) == pytest.approx(want)
    assert idf.nrmse(s, np.array([np.nan, 0, 0, 0])) == -np.inf
    with pytest.raises(InputError, match="did not move"):
        idf.nrmse(np.ones(4), np.ones(4))


def test_transfer_function_is_the_difference_equation_with_an_exact_integrator():
    rng = np.random.default_rng(5)
    a, b, nk, h = np.array([1.0, -0.6, 0.08]), np.array([0.3, -0.1, 0.05]), 2, 0.01
    u = rng.standard_normal(50)
    G = idf.transfer_function(a, b, nk, h)
    assert G.dt == h
    den = np.squeeze(G.den[0][0])
    assert abs(np.polyval(den, 1.0)) <= 1e-15 * np.sum(np.abs(den))  # the factor (z - 1): rounding only
    # array convention: y[k] is read at the end of sample k, the response at time k + 1
    got = np.squeeze(control.forced_response(G, T=np.arange(51) * h, U=np.append(u, 0.0)).outputs)[1:]
    np.testing.assert_allclose(got, np.cumsum(idf.simulate_increments(a, b, nk, u)), atol=1e-12)


def test_excitation_keeps_its_sign_between_reversals_and_stays_in_travel():
    e = idf.design_excitation(10e-3, 1e-3, T, 600, seed=3)
    assert e.bias == pytest.approx(0.03 * 10e-3) and e.level == pytest.approx(e.bias / 3)
    assert np.all(e.u[:2] == 0.0) and not e.fit_mask[:2].any()
    assert np.max(np.abs(e.nominal_position)) <= 0.8e-3
    # between reversals the speed never crosses zero: |u| within [B - L, B + L]
    moving = e.u[2:]
    assert np.all((np.abs(moving) >= e.bias - e.level - 1e-15) & (np.abs(moving) <= e.bias + e.level + 1e-15))
    flips = np.flatnonzero(np.diff(np.sign(moving)) != 0)
    assert len(flips) >= 2
    for f in flips:  # SETTLE_S (6 frames) after each reversal are out of the fit
        assert not e.fit_mask[2 + f + 1: 2 + f + 7].any()
    # the random part is the seeded generator's: same seed same commands, another seed others
    np.testing.assert_array_equal(e.u, idf.design_excitation(10e-3, 1e-3, T, 600, seed=3).u)
    assert not np.array_equal(e.u, idf.design_excitation(10e-3, 1e-3, T, 600, seed=4).u)
    # a short travel lowers the bias: a pass across +-0.8 travel takes MIN_PASS_S
    short = idf.design_excitation(10e-3, 50e-6, T, 600, seed=3)
    assert short.bias == pytest.approx(2 * 0.8 * 50e-6 / idf.MIN_PASS_S)


@pytest.mark.parametrize("bad,needle", [({"speed": 0.0}, "speed"), ({"travel": -1.0}, "travel"),
                                        ({"n": 20}, "n = 20"), ({"level_ratio": 1.5}, "level_ratio")])
def test_excitation_errors_name_the_argument(bad, needle):
    kw = {"speed": 10e-3, "travel": 1e-3, **bad}
    with pytest.raises(InputError, match=needle):
        idf.design_excitation(**kw)


def test_steiglitz_mcbride_removes_the_arx_bias():
    # output noise at SNR ~ 14 on the increment: ARX's equation error biases the poles, SM does not
    errs = {"arx": [], "sm": []}
    for seed in range(4):
        rng = np.random.default_rng(seed)
        u = np.concatenate([[0.0], rng.choice([-1.0, 1.0], 599)])
        d = idf.simulate_increments(A2, B2, 1, u)
        d_noisy = d + 0.07 * np.std(d) * rng.standard_normal(len(d))
        for name, fit in (("arx", idf.fit_arx), ("sm", idf.fit_sm)):
            a, _ = fit(u, d_noisy, 2, 2)
            errs[name].append(np.max(np.abs(np.sort_complex(np.roots(a)) - np.sort_complex(np.roots(A2)))))
    assert np.mean(errs["sm"]) < 0.5 * np.mean(errs["arx"])


# ----------------------------------------------------------------------------- known plants through the drive

@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_known_discrete_plant_is_recovered(seed):
    # velocity stage, reading noise 0.1 um against 3 um perturbations per frame: SNR ~ 20 on the increment
    stage = SyntheticStage("velocity", A2, B2, noise_m=0.1e-6, seed=seed)
    r = idf.identify_stage(stage, ("x",), "velocity", T, seed=seed, travel=1e-3)
    f = r.axes["x"]
    assert (f.na, f.nb, f.nk) == (2, 2, 1)  # the order rule picks the true order
    poles = np.sort_complex(f.sys.poles())
    want = np.sort_complex(np.concatenate([np.roots(A2), [1.0]]))
    np.testing.assert_allclose(poles, want, atol=5e-3)
    assert f.velocity_gain == pytest.approx(1.0, abs=2e-3)
    assert f.nrmse["validation"]["increment"] > 0.9 and f.nrmse["validation"]["position"] > 0.999
    assert (f.estimation.seed, f.validation.seed) == (seed, seed + 1)


@pytest.mark.parametrize("a,b,orders", [
    ([1.0, -0.9], [0.1], (1, 1)),                   # first order
    ([1.0], [0.5, 0.3, 0.2], (0, 3)),               # FIR: settles in three samples
    ([1.0, -1.2, 0.5], [0.0, 0.2, 0.1], (2, 3)),    # one sample of extra dead time
])
def test_the_order_rule_picks_the_true_order(a, b, orders):
    gain = sum(b) / sum(a)
    stage = SyntheticStage("velocity", a, np.asarray(b) / gain, noise_m=1e-9, seed=7)
    f = idf.identify_stage(stage, ("x",), "velocity", T).axes["x"]
    assert (f.na, f.nb) == orders
    assert f.tolerance == 0.005
    assert next(c for c in f.candidates if (c.na, c.nb) == orders).fit_validation >= f.best_fit - 0.005
    # nothing with fewer parameters qualifies
    assert all(c.fit_validation < f.best_fit - 0.005 for c in f.candidates if c.na + c.nb < sum(orders))


@pytest.mark.parametrize("gain", [1.0, 0.98])
def test_the_integrator_of_a_velocity_stage_is_exact(gain):
    # a lagging servo D = h g 0.6 z^-1 / (1 - 0.4 z^-1) whose speed is g times the command
    f = idf.identify_stage(SyntheticStage("velocity", [1.0, -0.4], [0.6 * gain], noise_m=1e-9), ("x",)).axes["x"]
    den = np.squeeze(f.sys.den[0][0])
    assert abs(np.polyval(den, 1.0)) <= 1e-15 * np.sum(np.abs(den))
    assert np.sum(np.isclose(f.sys.poles(), 1.0, rtol=0, atol=1e-9)) == 1
    assert (f.na, f.nb) == (1, 1) and f.velocity_gain == pytest.approx(gain, abs=2e-4)
    # a held command moves exactly gain * v * T a frame once the lag has died out: no drift
    y = held_velocity_response(f.sys, T, 1e-3, 400, 400)
    np.testing.assert_allclose(np.diff(y[-50:]), f.velocity_gain * 1e-3 * T, rtol=1e-9)


def simulate_loop(stage, design, frames=40):
    """The loop closed around ``stage`` itself, as the master closes it (no camera): feature 1's x, px."""
    mats = design_matrices(design)
    stage.reset()
    drive = StageDrive(stage, design.dofs, stage.commands[0])
    idx = [AXIS_INDEX[d] for d in design.dofs]
    state = stage.state()
    p0 = np.array(state.x_true)[idx]
    r = step_input(mats.J) * design.step_px
    out = []
    for _ in range(frames + 1):
        x = mats.J @ (np.array(state.x_true)[idx] - p0)
        out.append(x[0])
        state = drive.step_frame(design.T_s, 1, mats.K @ (r - x)).last
    return np.array(out)


@pytest.mark.parametrize("f_hz,zeta,frames", [(60.0, 0.7, 3), (10.0, 0.5, 5)])
def test_a_position_commanded_stage_through_the_drive(f_hz, zeta, frames):
    # set-points integrated per frame by the drive; 5 nm of reading noise
    stage = SyntheticStage("position", G=second_order(f_hz, zeta), noise_m=5e-9, seed=1)
    r = idf.identify_stage(stage, ("x", "y"), "position", T, travel=0.5e-3)
    for f in r.axes.values():
        for rec in ("estimation", "validation"):
            assert f.nrmse[rec]["increment"] > 0.99 and f.nrmse[rec]["position"] > 0.99
        assert f.velocity_gain == pytest.approx(1.0, abs=2e-3)  # unit DC gain times the drive's integrator
    model = StageModel("identified", r.dofs, r.systems, r)
    design = DesignInputs(objective="100X")
    fig = figures(design, model)
    y = simulate_loop(stage, design)
    info = control.step_info(y / design.step_px, T=np.arange(len(y)) * T, yfinal=1.0, SettlingTimeThreshold=0.02)
    # the prediction settles in the same frame as the loop around the plant itself (60 Hz: like the
    # ideal stage, 3 frames; 10 Hz: two frames later, with 12 % overshoot)
    assert round(fig["settling_time_s"] / T) == round(info["SettlingTime"] / T) == frames
    _, y_pred = step_response(closed_loop(design, model), design_matrices(design).J, T, design.step_px, 40)
    assert np.max(np.abs(y_pred - y)) < 0.1  # px; the 60 Hz plant's unmodelled lag within a frame: 0.05 px


def test_a_finer_sample_period_recovers_the_continuous_plant():
    # h = T/10: the 60 Hz plant's poles are visible; they are the exact ZOH poles at h
    G = second_order(60.0, 0.7)
    r = idf.identify_stage(SyntheticStage("position", G=G), ("x",), "position", T, samples_per_frame=10,
                           travel=0.5e-3)
    f = r.axes["x"]
    assert r.h == pytest.approx(T / 10) and f.sys.dt == pytest.approx(T / 10)
    assert (f.na, f.nb) == (2, 2) and f.nrmse["validation"]["increment"] > 0.999
    want = np.sort_complex(np.concatenate([control.c2d(G, T / 10, "zoh").poles(), [1.0]]))
    np.testing.assert_allclose(np.sort_complex(f.sys.poles()), want, atol=5e-3)


def test_a_stage_that_leaves_its_travel_is_refused():
    with pytest.raises(InputError, match="travel"):
        idf.identify_stage(SyntheticStage("velocity", [1.0], [3.0]), ("x",), travel=1e-3)  # moves 3x as commanded


def test_a_dof_or_command_the_stage_lacks_is_refused():
    with pytest.raises(InputError, match="controller.dofs"):
        idf.identify_stage(SyntheticStage("velocity", A2, B2), ("x", "z"))
    with pytest.raises(InputError, match="stage.command"):
        idf.identify_stage(SyntheticStage("velocity", A2, B2), ("x",), "position")


# ----------------------------------------------------------------------------- the built-in StageServo

@pytest.fixture(scope="module")
def servo():
    """The default scenario's design with the physical and the identified model of the built-in stage."""
    base = design_from_scenario(scenario.load(None), "100X")
    return base, stage_for(base.replace(stage_model="physical")), stage_for(base.replace(stage_model="identified"))


def test_stageservo_identified_against_its_physical_model(servo):
    base, phys, ident = servo
    assert phys.kind == "physical" and ident.kind == "identified"
    for axis, gp, gi in zip(base.dofs, phys, ident):
        f = ident.identification.axes[axis]
        assert gi.dt == pytest.approx(T)
        assert (f.na, f.nb, f.nk) == (0, 2, 1)  # the increment is b0 u(k) + b1 u(k-1): a fractional delay
        # the share of b1 is the command's delay behind the frame: one PID tick (30 / 2200 of a frame) +- 15 %
        assert f.b[1] / np.sum(f.b) == pytest.approx(30.0 / sm.fmu_parameters()["pid_rate_hz"], rel=0.15)
        assert f.velocity_gain == pytest.approx(1.0, abs=5e-4)
        assert f.nrmse["validation"]["position"] > 0.999
        assert f.nrmse["validation"]["increment"] > 0.95  # the PID's tick grid (73.3 ticks a frame), not the model
        # 1 mm/s held for 10 frames, frame times 0..30: within 0.15 um (1.2 encoder counts)
        d = np.abs(held_velocity_response(gi, T) - held_velocity_response(gp, T)).max()
        assert d < 0.15e-6


def test_stageservo_models_predict_the_same_loop_at_100x(servo):
    base, phys, ident = servo
    fp, fi = figures(base, phys), figures(base, ident)
    # the 50 px step with the eq. 17 controller settles in the same frame, the third
    assert fp["settling_time_s"] == fi["settling_time_s"] == pytest.approx(3 * T)
    # every closed-loop pole of both is dead within a frame or two; the largest agree within 0.01
    assert fp["spectral_radius"] < 0.12 and fi["spectral_radius"] < 0.12
    assert abs(fp["spectral_radius"] - fi["spectral_radius"]) < 0.01
    J = design_matrices(base).J
    yp, yi = (step_response(closed_loop(base, g), J, T, 50.0, 15)[1] for g in (phys, ident))
    assert np.max(np.abs(yp - yi)) < 0.1  # px at every frame


def test_identification_is_deterministic():
    r1, r2 = (idf.identify_stage(StageFMU, ("x",), seed=1) for _ in range(2))
    np.testing.assert_array_equal(r1.axes["x"].a, r2.axes["x"].a)
    np.testing.assert_array_equal(r1.axes["x"].b, r2.axes["x"].b)
    other = idf.identify_stage(StageFMU, ("x",), seed=4).axes["x"]
    assert not np.array_equal(other.b, r1.axes["x"].b)
    # and another seed gives the same model to a fraction of an encoder count
    d = np.abs(held_velocity_response(other.sys, T) - held_velocity_response(r1.axes["x"].sys, T)).max()
    assert d < 0.15e-6


def test_a_stage_instance_is_reset_and_left_open():
    with StageFMU() as stage:
        r = idf.identify_stage(stage, ("y",))
        assert stage.time == 0.0  # reset after the records
        assert r.speed["y"] == pytest.approx(0.01)  # its own y.v_max
        assert r.axes["y"].validation.u.shape == (idf.N_SAMPLES,)
