"""microservo.analysis.compare: python-control's prediction beside the seeded co-simulation."""
import dataclasses
import math

import numpy as np
import pytest

from microservo.analysis import compare as cmp
from microservo.analysis.plots import plot_comparisons
from microservo.cosim import scenario as sc_mod
from microservo.errors import InputError

T = 1 / 30


@pytest.fixture(scope="module")
def paper():
    return {c.objective: c for c in cmp.compare_paper()}


@pytest.mark.parametrize("obj", cmp.OBJECTIVES)
def test_paper_prediction_and_cosimulation_settle_within_one_frame(paper, obj):
    # The claim: for the paper's four scenarios the predicted settling time and the
    # co-simulated one (seed 1) agree within one vision period (both are read on the frame grid;
    # 1e-9 s is float rounding of k/30).
    c = paper[obj]
    assert c.status == "ok"
    assert math.isfinite(c.predicted.settling_time_s) and math.isfinite(c.cosim.settling_time_s)
    assert abs(c.cosim.settling_time_s - c.predicted.settling_time_s) <= T + 1e-9
    assert c.settling_agrees()
    # and both near the paper's 0.1 s (+/- a frame)
    assert abs(c.predicted.settling_time_s - 0.1) <= T + 1e-9


def test_paper_prediction_is_critically_damped_and_tracks_the_run(paper):
    for c in paper.values():
        # p = l / (T^2 q + l) is real and positive: no overshoot beyond float noise / the
        # stage model's tiny (< 0.01 %) ripple
        assert c.predicted.overshoot_pct < 0.01
        # the whole trajectory, not just the figures: within half a pixel RMS of the 50 px step
        # (tracker noise ~0.05 px, start jitter 0.5 px, the slew lag at 20X)
        assert c.rms_diff_px < 1.0


def test_20x_first_command_and_its_slew_lag_match_closed_form(paper):
    # First command u0 = (1 - p) * S / T (object units), p = l / (T^2 q + l) = 0.02 / (0.1 + 0.02);
    # S = 50 px * 4.375 um. The a_max slew lags the set-point by u0^2 / (2 a_max), 0.66 m/s^2.
    d = paper["20X"].diagnostics["mechanisms"]["a_max slew"]
    p = 0.02 / (T**2 * 90 + 0.02)
    u0 = (1 - p) * 50 * 4.375e-6 / T
    # 2 %: the seeded start jitter (+/- 0.5 px of 50) changes the first error by up to 1 %
    assert d["largest_command_change_mm_s"] == pytest.approx(u0 * 1e3, rel=0.02)
    assert d["setpoint_lag_px"] == pytest.approx(u0**2 / (2 * 0.66) / 4.375e-6, rel=0.04)  # squared: 2 x 2 %
    assert d["material"]
    q = paper["500X"].diagnostics["mechanisms"]["encoder quantisation"]
    # one count of 1/8000 mm in 500X object pixels of 0.175 um
    assert q["count_px"] == pytest.approx(0.125 / 0.175, rel=1e-9)
    assert paper["20X"].diagnostics["mechanisms"]["encoder quantisation"]["count_px"] == pytest.approx(0.125 / 4.375)


def test_response_figures_closed_form():
    # y(k) = S (1 - p^k): inside the 2 % band from the first k with p^k <= 0.02
    S, p = 50.0, 0.4
    t = np.arange(31) * T
    y = S * (1 - p ** np.arange(31))
    f = cmp.response_figures(t, y, S, deadband_px=0.0)
    assert f.settling_time_s == pytest.approx(math.ceil(math.log(0.02) / math.log(p)) * T, rel=1e-12)
    assert f.overshoot_pct == pytest.approx(0.0, abs=1e-12)
    # a 5 px deadband widens the band to 10 %: p^k <= 0.1
    f = cmp.response_figures(t, y, S, deadband_px=5.0)
    assert f.settling_time_s == pytest.approx(math.ceil(math.log(0.1) / math.log(p)) * T, rel=1e-12)


def test_deadbeat_20x_overshoot_is_the_a_max_slew():
    # l = 0.002 (nearly deadbeat): the first command is ~6.4 mm/s; the linear model predicts
    # ~1 % overshoot, the co-simulation ~10 %. Removing the a_max slew alone (a_max = 1000 m/s^2)
    # brings it back within the band (2 %-points); removing quantisation does not.
    sc = sc_mod.load(None, ["optics.objective=20X", "controller.l=0.002"])
    c = cmp.compare(sc, ablate=True, mechanisms=("a_max slew", "encoder quantisation"))
    assert "overshoot" in c.parted()
    assert c.cosim.overshoot_pct - c.predicted.overshoot_pct > 5.0
    assert abs(c.ablations["a_max slew"]["overshoot_pct"] - c.predicted.overshoot_pct) <= c.overshoot_tolerance_pct
    assert c.reasons()["overshoot"] == ["a_max slew"]
    assert c.ablations["a_max slew"]["rms_diff_px"] < c.rms_diff_px
    row = c.as_dict()
    assert row["seed"] == 1 and row["reasons"]["overshoot"] == ["a_max slew"]


def test_without_removes_only_the_named_mechanism():
    sc = sc_mod.load(None, ["optics.objective=500X"])
    s = cmp.without(sc, "encoder quantisation")
    assert s.stage.params == {"x.counts_per_mm": 8.0e6, "y.counts_per_mm": 8.0e6}
    # (Scenario.replace fills q = None with the objective's Table 1 value: same Q)
    assert dataclasses.replace(s.controller, q=None) == sc.controller and s.q_value == sc.q_value
    assert cmp.without(sc, "deadband").controller.deadband_px == 0.0
    with pytest.raises(InputError, match="mechanism = 'friction'"):
        cmp.without(sc, "friction")
    with pytest.raises(InputError, match="'50X'"):
        cmp.paper_overrides("50X")


def test_table_and_plot(paper, tmp_path):
    cs = list(paper.values())
    text = cmp.format_table(cs)
    assert "paper 20X" in text and "paper 500X" in text
    path = tmp_path / "cmp.png"
    plot_comparisons(cs, path, "paper")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
