"""A prediction that misses does not lose the features: the tracker searches features.reach_px around it before it
reports a feature lost (SSDTracker.reacquire), and the record counts the misses. A camera turned 30 degrees against the
stage with the model map, and a slow position stage, settle instead of losing every feature on the first move."""
from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from native_helpers import texture_frame

from microservo.cosim import scenario as sc_mod
from microservo.cosim.loop.master import run_scenario
from microservo.cosim.vision.tracker import SSDTracker
from microservo.errors import ScenarioError, TrackerError

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
POINTS = np.array([[80.0, 70.0], [150.0, 60.0], [120.0, 110.0]])


def test_reacquire_finds_a_feature_beyond_the_search_radius_within_its_reach():
    f0 = texture_frame((180, 220))
    shift = (17.3, -11.6)  # beyond the 8 px search radius
    f1 = texture_frame((180, 220), shift, noise_seed=3)
    tr = SSDTracker()
    tr.select(f0, POINTS)
    first = tr.track(f1, POINTS)
    assert first.lost.all()
    found = tr.reacquire(f1, POINTS, [0, 1, 2], reach_px=24)
    np.testing.assert_allclose(found, POINTS + shift, atol=0.6)  # the coarse search's whole-pixel answer
    res = tr.track(f1, found)
    assert not res.lost.any()
    np.testing.assert_allclose(res.positions, POINTS + shift, atol=0.05)
    short = tr.reacquire(f1, POINTS, [1], reach_px=10)  # not within 10 px: somewhere else, and lost again
    assert tr.track(f1, short).lost[1]
    with pytest.raises(TrackerError, match="reach_px"):
        tr.reacquire(f1, POINTS, [0], reach_px=4)
    with pytest.raises(TrackerError, match="feature indices 0..2"):
        tr.reacquire(f1, POINTS, [3], reach_px=24)


def test_reach_windows_hold_the_search_and_a_track_from_its_answer():
    tr = SSDTracker()
    tr.select(texture_frame((180, 220)), POINTS)
    (x0, y0, w, h), = tr.reach_windows(POINTS, [2], 24)
    wx0, wy0, ww, wh = tr.windows(POINTS)[2]
    assert w == h == ww + 48 and (x0, y0) == (wx0 - 24, wy0 - 24)


def test_a_camera_turned_30_degrees_settles_with_the_model_map_and_the_misses_are_counted(tmp_path):
    s = sc_mod.load(None, ['optics.objective="100X"', "camera.rotation_deg=30.0"])
    run = run_scenario(s)
    assert run.status == "ok", run.message
    misses = run.vision.prediction_misses
    # the first move: every feature 20 px from its prediction; from then on the prediction has learned the turn
    assert misses[1] == 5 and misses[2:].sum() == 0
    assert (run.vision.missed[1] & ~run.vision.lost[1]).all()
    without = run_scenario(sc_mod.load(None, ['optics.objective="100X"', "camera.rotation_deg=30.0",
                                              "features.reach_px=0"]))
    assert without.status == "lost" and "lost at t = 0.033 s" in without.message


def test_the_prediction_misses_are_in_the_run_files(tmp_path):
    from microservo.analysis.cli import main

    out = tmp_path / "run"
    assert main(["run", "--out", str(out), "--set", "camera.rotation_deg=30.0"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["prediction_misses"] == 5
    with open(out / "vision.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert sum(int(r["prediction_missed"]) for r in rows if r["frame"] == "1") == 5
    assert "u_x_mm_s" in rows[0]


@pytest.mark.slow
def test_a_slow_position_stage_at_100x_settles(piezo_fmu, tmp_path):
    """The piezo stage at omega_n = 8 Hz (its first frame moves a fraction of what the command predicts) at 100X."""
    text = (EXAMPLES / "custom_rig.toml").read_text()
    body = text[text.index("[stage]"):].replace("omega_n_hz = 80.0", "omega_n_hz = 8.0")
    (tmp_path / "slow.toml").write_text('[optics]\nobjective = "100X"\n\n' + body)
    shutil.copyfile(piezo_fmu, tmp_path / "PiezoXY.fmu")
    run = run_scenario(sc_mod.load(tmp_path / "slow.toml"))
    assert run.status == "ok", run.message
    assert run.vision.prediction_misses.sum() > 0
    from microservo.cosim.metrics import step_metrics

    m = step_metrics(run.vision.t_s, run.vision.error_px, run.step_vector_px, 1.0)
    assert m.settled


def test_a_reach_below_the_search_radius_is_refused():
    with pytest.raises(ScenarioError, match="features.reach_px = 4: less than features.search_radius_px = 8"):
        sc_mod.load(None, ["features.reach_px=4"])
    assert sc_mod.load(None, ["features.reach_px=0"]).features.reach_px == 0


def _capture(overrides):
    import math

    from microservo.analysis import robust
    from microservo.analysis.design import design_from_scenario

    s = sc_mod.load(None, overrides)
    a = math.radians(s.step.direction_deg)
    return robust.capture(design_from_scenario(s), None, (s.step.px * math.cos(a), s.step.px * math.sin(a)),
                          s.features.search_radius_px, s.features.reach_px), s


@pytest.mark.parametrize("reach, verdict", [(16, "lost"), (32, "reacquired")])
def test_the_capture_verdict_on_each_side_of_the_reach_is_what_the_run_does(reach, verdict):
    """A camera turned 30 degrees at 100X: the first move's prediction misses by about 20 px (2 sin 15 deg of a
    40 px move). With features.reach_px = 16 the analysis says lost at frame 1, and the run loses the features
    there; with 32 it says the wider search finds them, and the run settles."""
    c, s = _capture(['optics.objective="100X"', "camera.rotation_deg=30.0", f"features.reach_px={reach}"])
    assert 16 < c["first_prediction_error_px"] < 32
    assert c["verdict"] == verdict
    run = run_scenario(s)
    if verdict == "lost":
        assert c["lost_frame"] == 1 and run.status == "lost" and "lost at t = 0.033 s" in run.message
    else:
        assert c["wide_search_frames"][0] == 1 and run.status == "ok", run.message
        assert run.vision.prediction_misses[1] == 5


def test_the_paper_step_is_tracked_without_a_wider_search():
    """The controller's map is right: the prediction misses only by the stage's lag behind the commanded
    displacement (the FMU's PID, about a pixel), well inside the search radius."""
    c, s = _capture(['optics.objective="100X"'])
    assert c["verdict"] == "tracked" and 0.2 < c["max_prediction_error_px"] < s.features.search_radius_px / 4
    assert run_scenario(s).vision.prediction_misses.sum() == 0


@pytest.mark.slow
def test_analyze_and_run_say_the_capture_verdict(tmp_path, capsys):
    from microservo.analysis.cli import main

    assert main(["analyze", "--out", str(tmp_path / "a"), "--objectives", "100X", "--set", "camera.rotation_deg=30.0",
                 "--set", "features.reach_px=16"]) == 0
    out = capsys.readouterr().out
    assert "warning: 100X: features will be lost at frame 1" in out and "features.reach_px = 16" in out
    rob = json.loads((tmp_path / "a" / "robust.json").read_text())["objectives"]["100X"]
    assert rob["capture"]["verdict"] == "lost" and rob["figures"]["stable"] is True  # two separate verdicts
    assert main(["run", "--out", str(tmp_path / "r"), "--set", "camera.rotation_deg=30.0"]) == 0
    err = capsys.readouterr().err
    assert "note: 100X: the tracker's prediction misses by up to" in err and "features.reach_px = 96" in err


def test_the_prediction_learns_a_turned_map_from_one_miss_and_ignores_a_stages_lag():
    from microservo.cosim.loop.predictor import MotionPredictor

    p = MotionPredictor(8.0)
    x = np.array([[100.0, 100.0], [200.0, 120.0], [150.0, 200.0]])
    expected = np.tile([40.0, 0.0], (3, 1))
    turn = np.array([[np.cos(0.5), -np.sin(0.5)], [np.sin(0.5), np.cos(0.5)]])
    p.predict(x, expected)
    x1 = x + expected @ turn.T  # the camera turned 0.5 rad against the controller's map
    p.observe(x1, np.zeros(3, bool))
    assert p.updates == 1
    np.testing.assert_allclose(p.predict(x1, expected), x1 + expected @ turn.T, atol=1e-9)  # along that move
    lag = MotionPredictor(8.0)
    lag.predict(x, expected)
    lag.observe(x + 0.85 * expected, np.zeros(3, bool))  # the stage lags its command by 6 px: within the search
    assert lag.identity and np.array_equal(lag.predict(x, expected), x + expected)


def test_features_are_chosen_where_a_turned_cameras_first_moves_keep_them():
    """A camera turned 48 deg, the model map: the controller's first moves take the image 48 deg off the step (about
    30 px across it) and past the step's end; features are chosen clear of both, with the search window's room, so
    none leaves the frame and the step settles."""
    s = sc_mod.load(None, ['optics.objective="100X"', "camera.rotation_deg=48.0", "run.duration_s=2.0"])
    run = run_scenario(s)
    assert run.status == "ok", run.message
    w, h = s.camera.width_px, s.camera.height_px
    pos = run.vision.true_features_px
    assert pos[..., 0].max() < w - 16 and pos[..., 1].max() < h - 16 and pos.min() > 16
