"""Microassembly tasks end to end: the ManipulatorXYZ FMU holds the chip, the StageServo FMU the target."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from microservo.analysis.task_prediction import with_prediction
from microservo.cosim import scenario as sc_mod
from microservo.cosim.output.task_files import run_task_and_write
from microservo.errors import ScenarioError

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "assembly_place_chip.toml"


def task(phases, **sections):
    """The example's rig (its manipulator, turret and part) with ``phases`` and sections replaced by key."""
    return sc_mod.load(EXAMPLE).replace(task=phases, **sections)


FINE = [{"kind": "acquire"}, {"kind": "servo", "name": "fine"}, {"kind": "release", "retract_um": 10.0},
        {"kind": "verify", "tolerance_um": 0.3}]


def test_a_chip_placed_at_500x_ends_within_a_fifth_of_a_micrometre_and_its_record_says_so(tmp_path):
    sc = task(FINE, optics__objective="500X", part__start_um=[18.0, -12.0, 0.0], mechanics__adhesion_retract_um=0.0)
    rec = run_task_and_write(sc, tmp_path)
    d = json.loads((tmp_path / "task.json").read_text())
    assert d["status"] == "ok" and d["seed"] == 1
    assert [p["kind"] for p in d["phases"]] == ["acquire", "servo", "release", "verify"]
    assert all(p["settled"] for p in d["phases"])
    # the fine servo ends within 1.5 deadbands (0.26 µm at 500X) and usually well inside; the chip rests on the target
    assert d["final_error_um"]["lateral"] < 0.2 and abs(d["final_error_um"]["z"]) < 1e-9
    fine = d["phases"][1]
    assert fine["duration_s"] < 0.5 and np.hypot(*fine["error_um"]) < 0.3  # a few frames; its end tolerance 0.26 µm
    # the verify phase measured what is true: 0.06 µm is a third of a 500X pixel (the tracker's error is ~0.02 px)
    att = d["phases"][3]["info"]["attempts"][0]
    assert np.allclose(att["measured_um"], att["true_um"], atol=0.06)
    assert sum(d["phase_share"].values()) == pytest.approx(1.0)
    for name in ("task.png", "vision.csv", "stage.csv", "scenario.toml"):
        assert (tmp_path / name).stat().st_size > 0
    assert len((tmp_path / "stage.csv").read_text().splitlines()) == len(rec.rows) + 1


def test_the_same_seed_gives_the_same_task_record():
    sc = task(FINE, optics__objective="500X", part__start_um=[18.0, -12.0, 0.0])
    a, b = run_task_and_write(sc, None), run_task_and_write(sc, None)
    assert json.dumps(a.to_dict(), default=str) == json.dumps(b.to_dict(), default=str)
    assert np.array_equal(np.array([r[3:14] for r in a.rows], float), np.array([r[3:14] for r in b.rows], float),
                          equal_nan=True)


def test_a_failed_phase_stops_the_task_keeps_what_was_done_and_names_why(tmp_path):
    phases = [{"kind": "acquire"}, {"kind": "servo", "name": "short", "tolerance_um": 0.01, "timeout_s": 0.2}]
    sc = task(phases, optics__objective="500X", part__start_um=[18.0, -12.0, 0.0])
    run_task_and_write(sc, tmp_path)
    d = json.loads((tmp_path / "task.json").read_text())
    assert d["status"] == "failed" and "phase 'short' (servo): not within 0.01 µm after 0.2 s" in d["message"]
    assert d["phases"][0]["settled"] and not d["phases"][1]["settled"]
    assert (tmp_path / "task.png").exists()


def test_a_task_without_a_manipulator_or_with_the_step_runs_timing_is_refused_by_key():
    data = {"task": [{"kind": "acquire"}], "timing": {"jitter_s": 0.001}, "controller": {"jacobian": "online"}}
    with pytest.raises(ScenarioError) as exc:
        sc_mod.from_dict(data)
    text = str(exc.value)
    assert "manipulator.fmu = '': a task moves the part with the manipulator" in text
    assert "timing.jitter_s = 0.001: a task applies commands at frame boundaries" in text
    assert "controller.jacobian = 'online'" in text


def test_depth_from_focus_measures_the_chips_height_at_100x_to_a_tenth_of_the_depth_of_field():
    phases = [{"kind": "measure_height"}]
    sc = task(phases, optics__objective="100X", part__start_um=[60.0, -40.0, 23.0])
    d = run_task_and_write(sc, None).to_dict()
    info = d["phases"][0]["info"]
    assert info["true_gap_um"] == pytest.approx(23.0, abs=0.1)  # the manipulator's drift on z
    assert abs(info["measured_gap_um"] - info["true_gap_um"]) < 0.86  # Δ = 8.6 µm at 100X


def test_an_unknown_parcentric_offset_beyond_the_reach_loses_the_features_and_the_record_says_why():
    phases = [{"kind": "acquire"}, {"kind": "servo", "tolerance_um": 1.0},
              {"kind": "objective", "to": "200X", "reacquire": False}, {"kind": "servo"}]
    base = dict(optics__objective="100X", part__start_um=[40.0, -30.0, 0.0], turret__parfocal_um={},
                turret__parcentric_um={"200X": [15.0, -12.0]}, features__reach_px=24)  # 34 and 27 px at 200X
    known = run_task_and_write(task(phases, **base), None).to_dict()
    assert known["status"] == "ok"
    assert max(known["phases"][2]["info"]["prediction_miss_px"].values()) < 2.0
    blind = run_task_and_write(task(phases, **base, turret__offsets_known=False), None).to_dict()
    assert blind["status"] == "failed"
    assert "lost" in blind["message"] and "not known to the controller (turret.offsets_known = false)" in blind["message"]
    # a smaller offset is found by the wider search: the record shows how far the prediction missed
    small = dict(base, turret__parcentric_um={"200X": [4.0, -3.0]})
    found = run_task_and_write(task(phases, **small, turret__offsets_known=False), None).to_dict()
    assert found["status"] == "ok"
    assert max(found["phases"][2]["info"]["prediction_miss_px"].values()) == pytest.approx(11.4, abs=1.0)  # 5 µm
    assert "beyond features.search_radius_px" in found["phases"][2]["message"]


@pytest.mark.parametrize("seed", [3, 4])
def test_adhesion_moves_the_released_chip_and_verify_sees_it(seed):
    phases = FINE[:3] + [{"kind": "verify", "tolerance_um": 0.3, "regrasp": 0}]
    sc = task(phases, optics__objective="500X", part__start_um=[18.0, -12.0, 0.0], run__seed=seed,
              mechanics__adhesion_retract_um=5.0, mechanics__adhesion_jump_um=2.0)
    d = run_task_and_write(sc, None).to_dict()
    jump = d["phases"][2]["info"]["jump_um"]
    att = d["phases"][3]["info"]["attempts"][0]
    assert np.allclose(att["measured_um"], att["true_um"], atol=0.06)
    true = np.hypot(*att["true_um"])
    assert true == pytest.approx(np.hypot(*jump), abs=0.3)  # the jump, plus the fine servo's residual (<= 0.26 µm)
    assert d["status"] == ("ok" if np.hypot(*att["measured_um"]) <= 0.3 else "failed")
    assert any(e["kind"] == "adhesion" for e in d["events"])


@pytest.mark.slow
def test_the_regrasp_loop_ends_within_tolerance_or_says_it_could_not():
    phases = FINE[:3] + [{"kind": "verify", "tolerance_um": 0.3, "regrasp": 4}]
    for seed in (1, 2, 3):
        sc = task(phases, optics__objective="500X", part__start_um=[18.0, -12.0, 0.0], run__seed=seed,
                  mechanics__adhesion_retract_um=5.0, mechanics__adhesion_jump_um=0.8)
        d = run_task_and_write(sc, None).to_dict()
        attempts = d["phases"][-1]["info"]["attempts"]
        final = np.hypot(*attempts[-1]["measured_um"])
        if d["status"] == "ok":
            assert final <= 0.3 and d["final_error_um"]["lateral"] < 0.36  # the measure's 0.06 µm beside it
        else:
            assert len(attempts) == 5 and "after 4 re-grasp(s)" in d["message"]


def within_a_frame_of_the_prediction(scenario, d: dict) -> None:
    """Every servo (and zoom) phase of the run ``d`` ends within one frame of the analysis' prediction from the
    error it started with; the task's time within a frame per phase."""
    pred = with_prediction(scenario, d)["prediction"]
    by_name = {p["name"]: p for p in pred["phases"]}
    T = 1.0 / scenario.run.frame_rate_hz
    servo = [p for p in d["phases"] if p["kind"] in ("servo", "zoom")]
    assert servo
    for p in servo:
        assert abs(p["duration_s"] - by_name[p["name"]]["predicted_s"]) <= T + 1e-9, (p["name"], p["duration_s"])
    assert abs(d["total_time_s"] - pred["total_s"]) <= T * len(d["phases"])


@pytest.mark.slow
def test_the_example_places_the_chip_within_half_a_micrometre_and_a_quarter_in_height(tmp_path):
    sc = sc_mod.load(EXAMPLE)
    d = run_task_and_write(sc, tmp_path).to_dict()
    within_a_frame_of_the_prediction(sc, d)
    assert d["status"] == "ok"
    assert d["final_error_um"]["lateral"] < 0.5
    assert abs(d["placement_gap_error_um"]) < 0.25
    objectives = [p["objective_end"] for p in d["phases"]]
    assert objectives[0] == "20X" and "100X" in objectives and objectives[-1] == "500X"
    heights = [p["info"] for p in d["phases"] if p["kind"] == "measure_height"]
    # each height within 0.1 of its objective's depth of field (8.6 µm at 100X, 2.2 µm at 500X)
    assert abs(heights[0]["measured_gap_um"] - 40.0) < 0.86 and abs(heights[1]["measured_gap_um"] - 5.0) < 0.22


@pytest.mark.slow
def test_a_zoom_servoes_the_chip_while_the_magnification_changes_and_is_predicted():
    sc = sc_mod.load(EXAMPLE.parent / "assembly_zoom.toml")
    d = run_task_and_write(sc, None).to_dict()
    assert d["status"] == "ok" and d["final_error_um"]["lateral"] < 0.2
    zoom = next(p for p in d["phases"] if p["kind"] == "zoom")
    assert zoom["info"]["magnification"] == [100.0, 250.0] and zoom["objective_end"].startswith("zoom:24")
    within_a_frame_of_the_prediction(sc, d)


def test_an_electrostatic_snap_closes_the_gap_and_moves_the_part_which_the_servo_then_corrects():
    phases = [{"kind": "measure_height"}, {"kind": "move_z", "gap_um": 0.0}, {"kind": "acquire"},
              {"kind": "servo", "name": "fine"}, {"kind": "release", "retract_um": 10.0}]
    sc = task(phases, optics__objective="500X", part__start_um=[10.0, -8.0, 5.0], mechanics__adhesion_retract_um=0.0,
              mechanics__snap_gap_um=2.0, mechanics__snap_jump_um=1.0)
    rec = run_task_and_write(sc, None)
    d = rec.to_dict()
    assert d["status"] == "ok"
    snap = [e for e in d["events"] if e["kind"] == "snap"]
    assert len(snap) == 1 and "across" in snap[0]["message"]
    t_snap = snap[0]["t_s"]
    true = {round(r[0], 6): (r[4], r[5], r[6]) for r in rec.rows}
    before = true[round(t_snap, 6)]  # the frame the snap came in (recorded before it)
    after = true[round(t_snap + 1 / 30, 6)]
    across = float(snap[0]["message"].split("across ")[1].split(" ")[0])
    assert 0.0 < across <= 2.0 and before[2] == pytest.approx(across, abs=1e-3)
    assert abs(after[2]) < 1e-3  # the gap closed at once (the manipulator's drift aside)
    jump = np.hypot(after[0] - before[0], after[1] - before[1])
    assert 0.0 < jump <= 1.0 + 0.05
    assert d["final_error_um"]["lateral"] < 0.2


def test_a_part_that_still_sticks_when_the_gripper_stops_retracting_fails_the_release():
    phases = [{"kind": "acquire"}, {"kind": "servo"}, {"kind": "release", "retract_um": 3.0}]
    sc = task(phases, optics__objective="500X", part__start_um=[18.0, -12.0, 0.0], mechanics__adhesion_retract_um=5.0,
              mechanics__adhesion_jump_um=1.0)
    d = run_task_and_write(sc, None).to_dict()
    assert d["status"] == "failed"
    assert "the part still sticks to the gripper after retracting 3 µm (mechanics.adhesion_retract_um = 5)" in d["message"]
    assert d["final_error_um"]["z"] == pytest.approx(3.0, abs=0.1)  # lifted with the gripper
