"""The sweep's pace over a moving window: runs/s from the runs finished in the last WINDOW_S seconds."""
import pytest

from microservo.cosim.batch.rate import RateWindow, clock_text


def test_the_rate_follows_the_last_window_not_the_mean_since_the_start():
    w = RateWindow(1000, window_s=30.0, now=0.0)
    assert w.rate() is None and w.text() == "-- runs/s"
    for t in range(1, 61):  # 10 runs/s for a minute
        w.update(10 * t, now=float(t))
    assert w.rate() == pytest.approx(10.0) and w.left_s() == pytest.approx(40.0)
    for t in range(61, 91):  # then 2 runs/s for half a minute: the window holds only those
        w.update(600 + 2 * (t - 60), now=float(t))
    assert w.rate() == pytest.approx(2.0)  # the mean since the start would be 660 / 90 = 7.3
    assert w.left_s() == pytest.approx((1000 - 660) / 2.0)
    assert w.text() == "2 runs/s, 2:50 left"


def test_a_slow_run_keeps_the_sample_before_the_window():
    w = RateWindow(10, window_s=30.0, now=0.0)
    w.update(1, now=100.0)  # one run in 100 s: the window's start is the sample before it
    assert w.rate() == pytest.approx(0.01) and w.left_s() == pytest.approx(900.0)
    assert clock_text(900.0) == "15:00" and clock_text(3725.4) == "1:02:05"
