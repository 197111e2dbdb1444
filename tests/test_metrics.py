"""Step metrics against closed forms of first- and second-order discrete responses."""
import numpy as np
import pytest

from microservo.cosim import metrics
from microservo.cosim.metrics import repeatability, settling_band_px, step_metrics

T = 1 / 30


def first_order(p, n=40, step=50.0):
    k = np.arange(n)
    e = -step * p ** k  # error x - x_D decays geometrically from -step
    return k * T, np.stack([e, 0 * e], 1)


@pytest.mark.parametrize("p", [0.1, 0.2, 0.5, 0.8])
def test_settling_of_a_geometric_decay_matches_closed_form(p):
    t, e = first_order(p)
    m = step_metrics(t, e, (50.0, 0.0), deadband_px=0.0)
    # first sample k with p^k <= 0.02 (2 % band): k = ceil(ln 0.02 / ln p)
    k = int(np.ceil(np.log(0.02) / np.log(p)))
    assert m.settling_time_s == pytest.approx(k * T)
    assert m.overshoot_pct == pytest.approx(0.0, abs=1e-9)
    assert m.settled


def test_overshoot_of_an_underdamped_response():
    k = np.arange(60)
    r, th = 0.7, 0.6  # poles r e^{+-j th}
    y = 1 - r ** k * (np.cos(th * k) + (1 - r * np.cos(th)) / (r * np.sin(th)) * np.sin(th * k))
    e = np.stack([(y - 1) * 50, 0 * y], 1)
    m = step_metrics(k * T, e, (50.0, 0.0))
    assert m.overshoot_pct == pytest.approx((y.max() - 1) * 100, rel=1e-9)


def test_deadband_widens_the_band_and_direction_is_used():
    assert settling_band_px(50, 1.0) == 1.0
    assert settling_band_px(50, 3.0) == 3.0
    # a step along -y: error along y only
    t, e = first_order(0.2)
    e = e[:, ::-1] * -1  # error +50 along +y means x - x_D = +50: step vector (0, -50)
    m = step_metrics(t, e, (0.0, -50.0), deadband_px=2.5)
    assert m.settling_band_px == 2.5
    # 50 * 0.2^k <= 2.5 -> k = 2
    assert m.settling_time_s == pytest.approx(2 * T)


def test_unsettled_run_has_no_settling_time():
    t = np.arange(10) * T
    e = np.stack([np.full(10, -20.0), np.zeros(10)], 1)
    m = step_metrics(t, e, (50.0, 0.0))
    assert not m.settled and np.isnan(m.settling_time_s)


def test_repeatability_is_the_diameter_of_final_positions():
    pts = [[0, 0], [3, 4], [1, 1]]
    assert repeatability(pts) == pytest.approx(5.0)
    assert np.isnan(repeatability([[1, 2]]))  # one run has no spread, not a perfect one


def test_step_info_is_python_controls_on_seeded_responses():
    """metrics.step_info (numpy only, so a run need not import python-control) gives control.step_info's
    RiseTime, SettlingTime and Overshoot to the bit on seeded responses: underdamped, overdamped, noisy,
    with NaN samples, starting above 10 %, and never rising (both raise IndexError)."""
    import control

    rng = np.random.default_rng(20261220)
    t = np.arange(40) / 30.0
    cases = []
    for _ in range(300):
        zeta, wn = rng.uniform(0.05, 2.0), rng.uniform(5, 60)
        y = 1 - np.exp(-zeta * wn * t) * np.cos(wn * np.sqrt(abs(1 - zeta ** 2)) * t)
        y = y + rng.normal(0, rng.choice([0.0, 0.01, 0.05]), t.size)
        if rng.random() < 0.2:
            y[rng.integers(0, t.size, 3)] = np.nan
        if rng.random() < 0.1:
            y = y * 0.05  # never reaches 10 %
        cases.append(y)
    checked = 0
    for y in cases:
        thr = float(rng.choice([0.02, 0.05, 0.2]))
        try:
            ref = control.step_info(y, timepts=t, final_output=1.0, SettlingTimeThreshold=thr)
        except IndexError:
            with pytest.raises(IndexError):
                metrics.step_info(y, t, thr)
            continue
        got = metrics.step_info(y, t, thr)
        for k in ("RiseTime", "SettlingTime", "Overshoot"):
            assert got[k] == ref[k] or (np.isnan(got[k]) and np.isnan(ref[k])), (k, got[k], ref[k])
        checked += 1
    assert checked > 200
