"""Robust analysis (analysis/robust.py): the map error, the rig's fractional delay and jitter, disk margins,
checked against closed forms and against seeded co-simulation on both sides of each predicted boundary."""
import math

import numpy as np
import pytest

from microservo.analysis import models, robust
from microservo.analysis.design import design_from_scenario, design_matrices
from microservo.analysis.prediction import figures
from microservo.analysis.preflight_check import run_preflight
from microservo.cosim import components
from microservo.cosim import scenario as sc_mod
from microservo.cosim.loop.master import run_scenario
from microservo.cosim.metrics import step_metrics

T = 1 / 30


def _design(*overrides, **kw):
    return design_from_scenario(sc_mod.load(None, list(overrides)), **kw)


def test_map_error_matrix_composes_flip_rotation_scale():
    E = components.map_error_matrix((2.0, 0.5), math.radians(90.0), "horizontal")
    assert np.allclose(E, np.diag([-1.0, 1.0]) @ np.array([[0.0, -1.0], [1.0, 0.0]]) @ np.diag([2.0, 0.5]))
    assert np.linalg.det(components.map_error_matrix(flip="vertical")) == pytest.approx(-1.0)
    J = np.arange(8.0).reshape(4, 2)
    assert np.allclose(components.apply_map_error(J, E)[2:], E @ J[2:])


@pytest.mark.parametrize("objective", ["20X", "500X"])
def test_ideal_stage_margins_are_closed_form(objective):
    # One feature, pure translation, ideal stage, no delay: T K J = g E^-1 with g = T^2 q/(T^2 q + l), so the loop
    # is stable for scale s > g/2 and rotation |theta| < acos(g/2).
    d = _design(f"optics.objective={objective}", "features.count=1", stage_dynamics=False)
    q, l = design_matrices(d).Q[0, 0], d.l
    g = T**2 * q / (T**2 * q + l)
    m = robust.robust_margins(d, None)
    assert m["scale_min"] == pytest.approx(g / 2, rel=1e-6)
    assert m["scale_max"] is None
    assert m["max_rotation_deg"] == pytest.approx(math.degrees(math.acos(g / 2)), abs=1e-4)
    assert all(not f["stable"] and "reflection" in f["reason"] for f in m["flips"].values())


def test_rotation_and_scale_margins_are_the_phase_and_gain_margins():
    # With the stage's dynamics the map error is a frequency-independent gain/phase change of each eigen-loop.
    d = _design()
    f = figures(d)
    m = robust.robust_margins(d)
    assert m["max_rotation_deg"] == pytest.approx(f["phase_margin_deg"], abs=0.05)
    assert m["scale_min"] == pytest.approx(10 ** (-f["gain_margin_db"] / 20), rel=2e-3)


def test_fractional_delay_of_one_frame_is_one_frame_of_latency():
    whole = figures(_design("controller.latency_frames=1"))
    frac = figures(_design("timing.compute_s=0.0333333333333333"))
    assert frac["spectral_radius"] == pytest.approx(whole["spectral_radius"], abs=1e-6)
    ideal_whole = figures(_design("controller.latency_frames=1", stage_dynamics=False))
    ideal_half = figures(_design("timing.readout_s=0.0166666666666667", stage_dynamics=False))
    # the split hold of the integrator: z^2 - z + g(1 - alpha) z + g alpha = 0 at alpha = 1/2
    g = 1 - ideal_whole["ideal_poles"][0][0]
    roots = np.roots([1.0, -1.0 + g / 2, g / 2])
    assert ideal_half["spectral_radius"] == pytest.approx(np.max(np.abs(roots)), rel=1e-9)


def test_split_hold_of_the_integrator_is_exact():
    sys = models.split_hold(models.ideal_stage(T), 0.25)
    u = np.array([1.0, 0.0, 2.0, -1.0, 0.0])
    y = np.squeeze(__import__("control").forced_response(sys, T=np.arange(5) * T, U=u).outputs)
    held = np.concatenate([[0.0], u[:-1]])  # the previous command held over the first quarter of each period
    assert np.allclose(np.diff(y), T * (0.75 * u[:-1] + 0.25 * held[:-1]))


def test_disk_margin_is_inside_the_classical_margins():
    f = figures(_design())
    for axis in f["margins_per_axis"].values():
        assert 0 < axis["disk_margin"] < 2
        assert axis["disk_gain_margin_db"] <= axis["gain_margin_db"] + 1e-9
        assert axis["disk_phase_margin_deg"] <= axis["phase_margin_deg"] + 1e-9
    # an integrating loop g/(z - 1): its symmetric disk margin from the balanced sensitivity by hand
    g = 0.5
    loop = __import__("control").tf([g], [1, -1], T)
    alpha, _, _ = models.disk_margin(loop)
    w = np.linspace(1e-3, math.pi / T, 20001)
    z = np.exp(1j * w * T)
    L = g / (z - 1)
    assert alpha == pytest.approx(1.0 / np.max(np.abs(0.5 * (1 - L) / (1 + L))), rel=1e-3)


def test_sign_error_and_reflection_are_refused_with_their_reason():
    sign = run_preflight(sc_mod.load(None, ["controller.map_scale=[-1.0,-1.0]"]))
    assert any("positive feedback" in p and "sign error" in p for p in sign)
    refl = run_preflight(sc_mod.load(None, ["controller.map_error=[[0.0,1.0],[1.0,0.0]]"]))
    assert any("reflection" in p for p in refl)
    assert run_preflight(sc_mod.load(None, ["controller.map_rotation_deg=30"])) == []


def test_map_error_keys_are_checked():
    with pytest.raises(sc_mod.ScenarioError, match="controller.map_error"):
        sc_mod.load(None, ["controller.map_error=[[1.0,0.0],[2.0,0.0]]"])
    with pytest.raises(sc_mod.ScenarioError, match="replaces"):
        sc_mod.load(None, ["controller.map_error=[[1.0,0.0],[0.0,1.0]]", "controller.map_flip=vertical"])
    with pytest.raises(sc_mod.ScenarioError, match="timing.jitter_s"):
        sc_mod.load(None, ["timing.jitter_s=0.04"])


@pytest.mark.slow
def test_jitter_monte_carlo_brackets_the_no_jitter_and_worst_case():
    d = _design("timing.compute_s=0.010", "timing.jitter_s=0.020")
    mc = robust.jitter_monte_carlo(d, samples=20)
    assert mc["settled_fraction"] == 1.0
    assert mc["no_jitter"]["settling_time_s"] <= mc["p50_s"] <= mc["max_s"] <= mc["worst_case"]["settling_time_s"]


# --- prediction against seeded co-simulation on both sides of each boundary --------------------------------
# A diagonal step (a reflection must be excited across its mirror) and a search radius wide enough that
# near the scale boundary the tracker's own prediction (the controller's wrong map) does not lose the features
# first; the linear model predicts that miss too (max_prediction_error_px).
BASE = ["run.duration_s=2.0", "step.direction_deg=30", "features.search_radius_px=48"]
POINTS = [  # (overrides, settle within one frame when both settle)
    (["controller.map_scale=[2.0,2.0]"], True),
    (["controller.map_scale=[0.33,0.33]"], False),
    (["controller.map_rotation_deg=55"], True),
    (["controller.map_rotation_deg=75"], False),
    (["timing.compute_s=0.040"], False),
    (["timing.compute_s=0.060"], False),
    (["timing.compute_s=0.040", "timing.jitter_s=0.025", "timing.jitter_distribution='late'",
      "timing.late_probability=0.7"], False),
    (["controller.map_flip='horizontal'"], False),
]


@pytest.mark.parametrize("overrides, settle_check", POINTS, ids=[" ".join(p[0]) for p in POINTS])
def test_prediction_agrees_with_cosimulation(overrides, settle_check):
    sc = sc_mod.load(None, BASE + overrides)
    d = design_from_scenario(sc)
    a = math.radians(sc.step.direction_deg)
    pred = robust.predicted_status(d, step_vec_px=(sc.step.px * math.cos(a), sc.step.px * math.sin(a)),
                                   search_radius_px=max(sc.features.search_radius_px, sc.features.reach_px),
                                   frames=60, seed=sc.run.seed,
                                   deadband_px=sc.controller.deadband_px)
    run = run_scenario(sc)
    m = step_metrics(run.vision.t_s, run.vision.error_px, run.step_vector_px, sc.controller.deadband_px)
    # whether the step settles within the run: a loop predicted unstable may stay bounded in the co-simulation
    # (the velocity limit makes a limit cycle that the wider search keeps tracking), so settling is compared
    predicted_settles = pred["status"] == "ok" and pred["settling_time_s"] is not None
    assert predicted_settles == (run.status == "ok" and m.settled), (pred, run.status, run.message, m)
    if settle_check:
        assert abs(m.settling_time_s - pred["settling_time_s"]) <= T + 1e-9


@pytest.mark.slow
@pytest.mark.parametrize("objective", ["20X", "200X"])
def test_analyze_predicts_the_run_settling_of_a_turned_camera(objective):
    """A camera turned 30 deg, the model map: the linear model's settling (python-control) is a frame or two
    short of the run's, as the FMU's ticks, friction and slew are left out; the analysis' run prediction
    (the loop on the stage FMU) lands within one frame."""
    from microservo.cosim.metrics import step_metrics

    sc = sc_mod.load(None, ["camera.rotation_deg=30.0", f'optics.objective="{objective}"'])
    rob = robust.robustness(sc, [objective])[objective]
    run = run_scenario(sc)
    m = step_metrics(run.vision.t_s, run.vision.error_px, run.step_vector_px, sc.controller.deadband_px)
    assert run.status == "ok" and m.settled
    assert rob["run"]["status"] == "ok"
    assert abs(rob["run"]["settling_time_s"] - m.settling_time_s) <= T + 1e-9
    assert rob["figures"]["settling_time_s"] < m.settling_time_s - T  # what the linear figure misses


# --- the tracker's measurement noise in the simulated loop ---------------------------------------------------

def test_noise_enters_the_measured_error_linearly_on_the_integrator():
    """Ideal integrator, no deadband: the loop is linear, so the noisy response minus the ideal one scales with
    the noise's sigma (the same seeded draws), and frame 0's measured mean error is the step plus the draws' mean."""
    d = _design()
    delays = np.zeros(41)
    ideal = robust.simulate_step(d, None, delays, 40, (50.0, 0.0))
    a = robust.simulate_step(d, None, delays, 40, (50.0, 0.0), noise_px=0.05, rng=np.random.default_rng(5))
    b = robust.simulate_step(d, None, delays, 40, (50.0, 0.0), noise_px=0.10, rng=np.random.default_rng(5))
    m = design_matrices(d).J.shape[0] // 2
    draw0 = np.random.default_rng(5).normal(0.0, 0.05, (m, 2)).mean(axis=0)
    np.testing.assert_allclose(a["mean_error_px"][0], np.array([-50.0, 0.0]) + draw0, rtol=0, atol=1e-12)
    da, db = a["mean_error_px"] - ideal["mean_error_px"], b["mean_error_px"] - ideal["mean_error_px"]
    assert np.abs(da).max() > 0.005
    np.testing.assert_allclose(db, 2.0 * da, rtol=0, atol=1e-9)
    with pytest.raises(robust.InputError, match="noise_px = 0.05: a seeded rng"):
        robust.simulate_step(d, None, delays, 40, (50.0, 0.0), noise_px=0.05)


def test_noise_spread_of_settling_draws():
    s = robust.noise_spread([0.2, None, 0.1, 0.3], 0.02)
    assert s["settled_fraction"] == 0.75 and s["settling_range_s"] == [0.1, 0.3] and s["draws"] == 4
    assert s["settling_median_s"] == 0.2  # 0.1, 0.2, 0.3, unsettled: the lower middle one
    assert robust.noise_spread([0.4, None, None], 0.02)["settling_median_s"] is None
    assert robust.noise_spread([None], 0.02)["settling_range_s"] is None


def test_a_well_damped_step_settles_at_the_same_frame_through_the_noise():
    d = _design()
    p = robust.predicted_status(d, frames=40, seed=1, deadband_px=1.0, noise_px=0.02, noise_draws=4)
    assert p["status"] == "ok" and p["noise"]["settled_fraction"] == 1.0 and p["noise"]["seed"] == 1
    assert p["noise"]["settling_range_s"] == [p["ideal_settling_s"], p["ideal_settling_s"]]
    assert p["settling_time_s"] == p["ideal_settling_s"]


@pytest.mark.slow
def test_a_turned_camera_at_500x_settles_inside_the_noisy_range_not_at_the_ideal_frame():
    """500X, a camera turned 42 deg, the model map: the loop comes to rest at the band's edge and stick-slip of a
    count decides when it settles; the ideal tracker's figure misses the run by many frames, the range of the
    draws with the tracker's measured noise holds it (and spans many frames: no one figure is within one frame of
    every seed's run)."""
    sc = sc_mod.load(None, ['optics.objective="500X"', "camera.rotation_deg=42", "run.duration_s=2.0"])
    p = robust.robustness(sc, ["500X"])["500X"]["run"]
    run = run_scenario(sc)
    m = step_metrics(run.vision.t_s, run.vision.error_px, run.step_vector_px, sc.controller.deadband_px)
    assert run.status == "ok" and m.settled and p["status"] == "ok"
    lo, hi = p["noise"]["settling_range_s"]
    assert 0.005 < p["noise"]["noise_px"] < 0.05
    assert hi - lo > 3 * T
    assert lo - T - 1e-9 <= m.settling_time_s <= hi + T + 1e-9
    assert abs(m.settling_time_s - p["ideal_settling_s"]) > T
    assert lo <= p["settling_time_s"] <= hi  # the median
