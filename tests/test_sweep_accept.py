"""Acceptance: statistics checked by hand on tiny tables, criteria, verdicts, and sweep-report on a table written by hand."""
import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from microservo.analysis.cli import main
from microservo.cosim.batch import accept, summary
from microservo.cosim.batch.results import RESULTS_FILE, Results

INF, NAN = math.inf, math.nan


def test_percentiles_by_hand_with_an_unsettled_run():
    x = [0.4, 0.1, INF, 0.2]  # sorted 0.1, 0.2, 0.4, inf; h = 3 p / 100
    assert accept.percentile(x, 0) == 0.1
    assert accept.percentile(x, 25) == pytest.approx(0.1 + 0.75 * 0.1)  # h = 0.75
    assert accept.percentile(x, 50) == pytest.approx(0.3)  # h = 1.5
    assert accept.percentile(x, 200 / 3) == pytest.approx(0.4)  # h = 2 exactly: no weight on inf
    assert accept.percentile(x, 70) == INF and accept.percentile(x, 100) == INF
    assert accept.percentile([INF, INF], 50) == INF  # numpy gives NaN here
    assert accept.statistic(x, "min") == 0.1 and accept.statistic(x, "max") == INF
    assert accept.statistic(x, "mean") == INF and math.isnan(accept.statistic(x, "std"))
    assert accept.statistic(x, "median") == pytest.approx(0.3)
    assert math.isnan(accept.statistic([0.1, NAN], "min")) and math.isnan(accept.statistic([], "p50"))


def test_percentiles_of_finite_values_are_numpys_linear_ones():
    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 64):
        x = rng.normal(size=n)
        for p in (0, 5, 12.5, 50, 95, 99.9, 100):
            assert accept.percentile(x, p) == pytest.approx(np.percentile(x, p), rel=1e-12, abs=1e-15)
        assert accept.statistic(x, "std") == pytest.approx(np.std(x))  # population (ddof = 0)
        assert accept.statistic(x, "p95") == pytest.approx(np.percentile(x, 95))


def test_criteria_parse_and_hold():
    c = accept.parse_criterion("settling_time_s.p95 <= 0.133")
    assert (c.metric, c.statistic, c.op, c.threshold) == ("settling_time_s", "p95", "<=", 0.133)
    assert c.holds(0.133) and not c.holds(0.1334) and not c.holds(NAN) and not c.holds(INF)
    assert accept.parse_criterion("status.ok_fraction>=1").holds(1.0)
    assert accept.parse_criterion("overshoot_pct.p99.5 < 5").statistic == "p99.5"
    for bad, why in (("settling_time_s.p95 = 1", "must read"), ("settling.p95 <= 1", "unknown metric"),
                     ("overshoot_pct.p101 <= 1", "unknown statistic"), ("status.max <= 1", "one statistic"),
                     ("overshoot_pct.max <= five", "is not a number"), (5, "must be a string")):
        assert why in accept.parse_criterion(bad), bad


def _rows(point, settle, overshoot, statuses=None):
    statuses = statuses or ["ok"] * len(settle)
    return [{"status": s, "settling_time_s": t, "rise_time_s": 0.03, "overshoot_pct": o, "steady_state_error_um": 0.1,
             "final_error_px": 0.2, "point": point, "error": "boom" if s == "error" else None}
            for t, o, s in zip(settle, overshoot, statuses)]


def test_a_point_fails_by_a_criterion_a_run_that_raised_or_a_missing_run():
    crit = [accept.parse_criterion(t) for t in ("settling_time_s.p50 <= 0.3", "overshoot_pct.max <= 5",
                                                "status.ok_fraction >= 0.75")]
    good = accept.judge(0, _rows(0, [0.1, 0.2, 0.3, INF], [1, 2, 3, 4], ["ok", "ok", "ok", "lost"]), crit, 4)
    assert good.passed
    assert good.values[crit[0].text] == pytest.approx(0.25)  # median of 0.1, 0.2, 0.3, inf
    assert good.values[crit[1].text] == 4 and good.values[crit[2].text] == 0.75
    # p50 = 0.25 fails a tighter bound
    tight = accept.judge(0, _rows(0, [0.1, 0.2, 0.3, INF], [1, 2, 3, 4]), [accept.parse_criterion(
        "settling_time_s.p50 <= 0.2")], 4)
    assert tight.failed == ("settling_time_s.p50 <= 0.2",) and not tight.passed
    # one run raised: its NaN metrics fail every criterion of the point, even those the others would pass
    raised = accept.judge(0, _rows(0, [0.1, 0.1, 0.1, NAN], [1, 1, 1, NAN], ["ok", "ok", "ok", "error"]), crit, 4)
    assert raised.errors == 1 and raised.failed == tuple(c.text for c in crit)
    # a run missing from the table fails the point too
    missing = accept.judge(0, _rows(0, [0.1, 0.1, 0.1], [1, 1, 1]), crit, 4)
    assert not missing.complete and not missing.passed


def _hand_table(tmp_path, overshoot_of_point_3):
    """A 2 x 2 grid (Q x latency) of 3 runs each, written by hand."""
    out = tmp_path / "sweep"
    out.mkdir()
    grid = {"controller.q": [50, 75], "controller.latency_frames": [0, 1]}
    points = [{"controller.q": q, "controller.latency_frames": lat} for q in grid["controller.q"]
              for lat in grid["controller.latency_frames"]]
    meta = {"sweep_file": "hand.toml", "sweep_text": "", "version": "test", "base_scenario": {},
            "sweep": {"repeats": 3, "combine": "product", "grid": grid,
                      "accept": ["settling_time_s.p95 <= 0.2", "overshoot_pct.max <= 5"]},
            "parameter_columns": list(grid), "json_columns": [], "grid_keys": list(grid), "points": points,
            "runs_per_point": 3, "total_runs": 12, "fingerprint": "x"}
    settle = {0: [0.1, 0.1, 0.133], 1: [0.1, 0.2, INF], 2: [0.1, 0.1, 0.1], 3: [0.133, 0.133, 0.166]}
    with Results.create(out / RESULTS_FILE, meta) as db:
        for p, values in enumerate(points):
            for r in range(3):
                db.insert({"id": f"{p}{r}", "point": p, "sample": 0, "repeat": r, **values, "seed": 1 + r,
                           "status": "ok", "settling_time_s": settle[p][r], "rise_time_s": 0.03,
                           "overshoot_pct": overshoot_of_point_3 if p == 3 else 1.0, "steady_state_error_um": 0.1,
                           "final_error_px": 0.2, "wall_s": 0.05, "error": None})
    return out


def test_sweep_report_names_the_failing_point_and_exits_1(tmp_path, capsys):
    out = _hand_table(tmp_path, overshoot_of_point_3=7.5)
    assert main(["sweep-report", str(out)]) == 1
    text = capsys.readouterr().out
    # point 1: p95 of (0.1, 0.2, inf) is inf; point 3: overshoot 7.5 % > 5
    assert "point 1 (controller.q=50, controller.latency_frames=1) fails: settling_time_s.p95 <= 0.2 (inf)" in text
    assert "point 3 (controller.q=75, controller.latency_frames=1) fails: overshoot_pct.max <= 5 (7.5)" in text
    assert "2 of 4 point(s) pass" in text
    s = json.loads((out / "sweep_summary.json").read_text())
    assert s["failed_points"] == [1, 3] and not s["passed"]
    p0 = s["points"][0]["statistics"]["settling_time_s"]
    assert p0["p95"] == pytest.approx(0.1 + 0.9 * 0.033)  # sorted 0.1, 0.1, 0.133; h = 1.9
    assert s["points"][3]["criteria"]["settling_time_s.p95 <= 0.2"] == pytest.approx(0.133 + 0.9 * 0.033)
    assert (out / "heatmap_settling_time_s_median.png").stat().st_size > 1000  # Q x latency by default
    t = pq.read_table(out / "results.parquet")
    assert t.num_rows == 12 and t.column("controller.q").type.id == t.column("point").type.id  # int64
    assert json.loads(t.schema.metadata[b"microservo.sweep"])["total_runs"] == 12
    settle = t.column("settling_time_s").to_pylist()
    assert settle.count(INF) == 1


def test_sweep_report_exits_0_when_every_point_passes_and_2_on_bad_options(tmp_path, capsys):
    out = _hand_table(tmp_path, overshoot_of_point_3=2.0)
    with Results.open(out / RESULTS_FILE) as db:
        db.set_meta({"sweep": {**db.meta()["sweep"], "accept": ["settling_time_s.median <= 0.2"]}})
    assert main(["sweep-report", str(out), "--metric", "overshoot_pct.max", "--x", "controller.latency_frames"]) == 0
    assert "4 of 4 point(s) pass: the sweep passes" in capsys.readouterr().out
    assert (out / "heatmap_overshoot_pct_max.png").is_file()
    assert main(["sweep-report", str(out), "--x", "optics.objective"]) == 2
    assert "--x 'optics.objective': not a grid key of this sweep" in capsys.readouterr().err
    assert main(["sweep-report", str(out), "--metric", "settling_time_s.p200"]) == 2
    assert main(["sweep-report", str(tmp_path)]) == 2
    assert "no sweep results here" in capsys.readouterr().err


def test_default_heatmap_axes():
    assert summary.heatmap_choice(["optics.objective", "controller.latency_frames", "controller.q"]).x == "controller.q"
    c = summary.heatmap_choice(["optics.objective", "controller.latency_frames", "controller.q"])
    assert (c.x, c.y, c.quantity) == ("controller.q", "controller.latency_frames", "settling_time_s.median")
    c = summary.heatmap_choice(["optics.objective", "camera.read_noise_grey"], metric="overshoot_pct")
    assert (c.x, c.y, c.quantity) == ("optics.objective", "camera.read_noise_grey", "overshoot_pct.median")
    assert summary.heatmap_choice(["optics.objective"]).x is None


def test_report_with_a_folder_without_sweep_results_fails_before_any_run(tmp_path, capsys):
    assert main(["report", "--out", str(tmp_path / "r"), "--quick", "--sweep", str(tmp_path)]) == 2
    assert "no sweep results here" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
