"""The co-simulation master end to end: the paper's claims, determinism, ROI = full frames,
safe stops, and the run command's files. Seeded, so every number here is reproducible."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from microservo.cosim import scenario as sc_mod
from microservo.cosim.loop.master import run_scenario
from microservo.cosim.metrics import repeatability, step_metrics
from microservo.cosim.paper_table import PAPER_SETTLING_TIME_S, TABLE1

T = 1 / 30
SEEDS = (1, 2, 3)


def _run(*overrides):
    return run_scenario(sc_mod.load(None, list(overrides)))


@pytest.fixture(scope="module")
def paper_runs():
    return {obj: [_run(f"optics.objective={obj}", f"run.seed={s}") for s in SEEDS] for obj in TABLE1}


@pytest.mark.parametrize("obj", list(TABLE1))
def test_paper_step_settles_in_a_tenth_of_a_second(paper_runs, obj):
    # The paper: ~0.1 s settling at all four objectives, critically damped. Claim checked:
    # 0.1 s +/- one vision frame, overshoot <= 5 %, with Table 1's Q and one l for all.
    for run in paper_runs[obj]:
        assert run.status == "ok", run.message
        m = step_metrics(run.vision.t_s, run.vision.error_px, run.step_vector_px, 1.0)
        assert PAPER_SETTLING_TIME_S - T - 1e-9 <= m.settling_time_s <= PAPER_SETTLING_TIME_S + T + 1e-9
        assert m.overshoot_pct <= 5.0


@pytest.mark.parametrize("obj", list(TABLE1))
def test_repeatability_no_worse_than_table1(paper_runs, obj):
    finals_um = [run.stage.x_true[-1, :2] * 1e6 for run in paper_runs[obj]]
    assert repeatability(finals_um) <= TABLE1[obj]["repeatability_um"]


def test_final_position_is_the_step_in_micrometres(paper_runs):
    # 50 px at 100X is 43.75 um of stage travel (4.375 um / 5 per px); the deadband (1 px)
    # bounds how far from it the stage may stop.
    for run in paper_runs["100X"]:
        moved_um = (run.stage.x_true[-1, 0] - run.stage.x_true[0, 0]) * 1e6
        assert abs(moved_um - 43.75) <= 0.875 + 1e-6


def test_same_seed_same_numbers_other_seed_other_noise():
    a = _run("optics.objective=200X", "run.seed=7", "run.duration_s=0.3")
    b = _run("optics.objective=200X", "run.seed=7", "run.duration_s=0.3")
    c = _run("optics.objective=200X", "run.seed=8", "run.duration_s=0.3")
    np.testing.assert_array_equal(a.vision.features_px, b.vision.features_px)
    np.testing.assert_array_equal(a.stage.x_true, b.stage.x_true)
    assert not np.array_equal(a.vision.features_px, c.vision.features_px)


def test_roi_rendering_gives_the_same_run_as_full_frames():
    # ROI mode renders exactly the full frame's pixels inside the tracker's windows,
    # so the whole closed loop must come out bit-identical.
    roi = _run("optics.objective=500X", "run.duration_s=0.3", "run.render=roi")
    full = _run("optics.objective=500X", "run.duration_s=0.3", "run.render=full")
    np.testing.assert_array_equal(roi.vision.features_px, full.vision.features_px)
    np.testing.assert_array_equal(roi.stage.x_true, full.stage.x_true)


def test_latency_is_whole_frames_of_command_delay():
    run = _run("optics.objective=100X", "controller.latency_frames=2", "run.duration_s=0.2",
               "controller.diverge_px=1000")
    u = run.vision.command[:, 0]
    assert u[0] == 0.0 and u[1] == 0.0 and u[2] > 0.0
    # the stage has not moved before the first command reaches it
    assert np.all(np.abs(run.stage.x_true[:2 * 10 + 1, 0]) < 1e-9)


def test_a_lost_feature_stops_the_stage_and_keeps_the_record():
    # a 500 px step at 500X outruns the search window (the stage's speed limit lags the command's prediction by
    # far more than 8 px) and no wider search is allowed: the run must stop safely
    run = _run("optics.objective=500X", "step.px=500", "controller.diverge_px=1000", "run.duration_s=1.0",
               "features.reach_px=0")
    assert run.status == "lost"
    k_stop = int(np.argmax(np.isnan(run.vision.features_px[:, 0, 0])))
    assert k_stop > 0
    assert np.all(run.vision.command[k_stop:] == 0.0)
    # with zero command the stage comes to rest: the last 10 stage samples barely move
    assert np.ptp(run.stage.x_true[-10:, 0]) < 1e-7
    assert len(run.vision.t_s) == 31  # the whole second is recorded


def test_a_500px_step_at_500x_is_tracked_through_its_prediction_misses():
    # the same step with the default reach: the misses of the first frames are searched again, the step settles
    run = _run("optics.objective=500X", "step.px=500", "controller.diverge_px=1000", "run.duration_s=1.0")
    assert run.status == "ok" and min(run.vision.prediction_misses[1:3].tolist()) >= 4
    np.testing.assert_allclose(run.vision.features_px[-1], run.vision.true_features_px[-1], atol=0.2)


def test_error_beyond_the_divergence_limit_stops_the_run():
    run = _run("optics.objective=100X", "controller.latency_frames=3", "controller.diverge_px=60")  # unstable: grows past 60 px
    assert run.status == "diverged" and "diverge_px" in run.message


@pytest.mark.slow
def test_run_command_writes_its_files(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "microservo", "run", "--out", str(out),
                           "--set", "optics.objective=200X", "--set", "run.duration_s=0.5"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    for name in ("summary.json", "vision.csv", "stage.csv", "scenario.toml", "step_response.png"):
        assert (out / name).stat().st_size > 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("settling_time_s", "rise_time_s", "overshoot_pct", "steady_state_error_um", "final_error_px", "status"):
        assert key in summary
    assert summary["seed"] == 1
    lines = (out / "vision.csv").read_text().splitlines()
    assert len(lines) == 1 + 16 * 5  # header + frames x features
    # the resolved scenario reproduces the run
    again = sc_mod.load(out / "scenario.toml")
    assert again.optics.objective == "200X" and again.run.duration_s == 0.5


def test_run_command_bad_scenario_is_one_clear_error(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[controller]\nlatency_frames = -1\n[optics]\nobjective = 'x'\n")
    proc = subprocess.run([sys.executable, "-m", "microservo", "run", str(f), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "controller.latency_frames = -1" in proc.stderr and "optics.objective = 'x'" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_automatic_features_leave_room_for_the_step():
    run = _run("optics.objective=100X", "step.px=200", "controller.diverge_px=300", "run.duration_s=0.3")
    x0 = run.vision.features_px[0]
    assert np.all(x0[:, 0] + 200 * 1.2 <= 640)  # every feature can make the whole step (+20 %) in frame


def test_given_feature_that_the_step_would_carry_out_is_refused():
    with pytest.raises(ValueError, match=r"features.points_px: feature\(s\) \[1\] would leave the frame"):
        _run("optics.objective=100X", "features.points_px=[[300, 240], [620, 240]]")


def test_a_users_own_texture_runs_and_its_resolved_scenario_reruns(tmp_path):
    import cv2

    from microservo.cosim.output.run import run_and_write

    rng = np.random.default_rng(5)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (600, 800)).astype(np.float32), (0, 0), 2.0)
    cv2.imwrite(str(tmp_path / "part.png"), np.clip(tex, 0, 255).astype(np.uint8))
    f = tmp_path / "own.toml"
    f.write_text('[scene]\nname = "image"\nimage = "part.png"\npixel_size_um = 0.5\n[run]\nduration_s = 0.3\n')
    s = sc_mod.load(f)
    summary = run_and_write(s, tmp_path / "out").summary
    assert summary["status"] == "ok"
    # the resolved scenario names the texture by an absolute path and runs again, elsewhere
    again = sc_mod.load(tmp_path / "out" / "scenario.toml")
    assert Path(again.scene.image).is_absolute()
    assert run_and_write(again, tmp_path / "out2").summary["settling_time_s"] == summary["settling_time_s"]


def test_a_missing_texture_is_named():
    with pytest.raises(ValueError, match=r"scene.image = 'nope.png': no such file"):
        _run("scene.name=image", "scene.image=nope.png")


def test_timed_drive_without_changes_is_the_plain_step():
    from microservo.cosim.loop.drive import StageDrive
    from microservo.fmus.stage import StageFMU

    u = np.array([1e-3, -5e-4])
    out = []
    for timed in (False, True):
        with StageFMU() as st:
            drive = StageDrive(st, ("x", "y"))
            s = drive.step_frame_timed(T, 10, u) if timed else drive.step_frame(T, 10, u)
            out.append(np.array(s.x_true))
    assert np.array_equal(out[0], out[1])


def test_a_command_one_period_late_is_one_frame_of_latency():
    # compute_s = T applies u(k) at (k + 1) T, split inside the PID's tick grid: the loop of latency_frames = 1
    a = _run("timing.compute_s=0.0333333333333333", "run.duration_s=0.5")
    b = _run("controller.latency_frames=1", "run.duration_s=0.5")
    assert np.max(np.abs(a.vision.error_px - b.vision.error_px)) < 0.2


def test_a_command_inside_the_period_moves_the_stage_from_that_instant():
    from microservo.cosim.loop.drive import StageDrive
    from microservo.fmus.stage import StageFMU

    v = 2e-3
    with StageFMU() as st:
        drive = StageDrive(st, ("x", "y"))
        s = drive.step_frame_timed(T, 10, np.zeros(2), [(T / 2, np.array([v, 0.0]))])
        for _ in range(9):
            s = drive.step_frame_timed(T, 10, np.array([v, 0.0]))
        late = s.last.x_true[0]
    with StageFMU() as st:
        drive = StageDrive(st, ("x", "y"))
        for _ in range(10):
            s = drive.step_frame(T, 10, np.array([v, 0.0]))
        on_time = s.last.x_true[0]
    # half a period later: v T / 2 behind once the stage follows its set-point
    assert on_time - late == pytest.approx(v * T / 2, rel=0.05)


def test_jitter_draws_are_seeded_and_in_range():
    from microservo.cosim.loop.master import jitter_draws

    tm = sc_mod.load(None, ["timing.jitter_s=0.01"]).timing
    a, b = jitter_draws(tm, 500, 3), jitter_draws(tm, 500, 3)
    assert np.array_equal(a, b) and 0 <= a.min() and a.max() <= 0.01 and a.std() > 0.002
    late = sc_mod.load(None, ["timing.jitter_s=0.01", "timing.jitter_distribution='late'",
                              "timing.late_probability=0.25"]).timing
    d = jitter_draws(late, 4000, 1)
    assert set(np.unique(d)) == {0.0, 0.01} and np.mean(d > 0) == pytest.approx(0.25, abs=0.03)
