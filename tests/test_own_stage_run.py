"""Your own stage FMU end to end: a scenario mapping PiezoXY loads (or lists every problem at once),
build_stage makes a MappedStage with its notes, the master's position drive integrates u T, and the
paper's 50 px step at 100X settles on the piezo; the fmu build/info commands take your sources."""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from microservo.cosim import components
from microservo.cosim import scenario as sc_mod
from microservo.cosim.loop.drive import StageDrive
from microservo.cosim.loop.master import run_scenario
from microservo.cosim.metrics import step_metrics
from microservo.errors import ScenarioError
from microservo.fmus.mapped import MappedStage
from microservo.fmus.stage import StageFMU

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
T = 1 / 30
STAGE = """
[stage]
fmu = "PiezoXY.fmu"
command = "position"
inputs = {{ x = "{x_in}", y = "setpoint_y" }}
outputs = {{ x = "position_x", y = "position_y" }}
encoder_outputs = {{ x = "encoder_x", y = "encoder_y" }}
params = {{ {params} }}
"""


def scenario_file(folder: Path, fmu: Path, x_in="setpoint_x", params="omega_n_hz = 80.0", extra="") -> Path:
    shutil.copyfile(fmu, folder / "PiezoXY.fmu")
    path = folder / "piezo.toml"
    path.write_text(extra + STAGE.format(x_in=x_in, params=params))
    return path


def test_a_scenario_mapping_the_piezo_loads_and_round_trips(piezo_fmu, tmp_path):
    sc = sc_mod.load(scenario_file(tmp_path, piezo_fmu))
    assert sc.stage.command == "position" and sc.stage.params == {"omega_n_hz": 80.0}
    again = tmp_path / "again"
    again.mkdir()
    (again / "resolved.toml").write_text(sc_mod.dumps(sc))          # the FMU path is written absolute
    assert sc_mod.load(again / "resolved.toml").stage == sc.stage.__class__(
        **{**sc.stage.__dict__, "fmu": str((tmp_path / "PiezoXY.fmu").resolve())})


def test_a_misspelled_input_lists_every_problem_at_once(piezo_fmu, tmp_path):
    path = scenario_file(tmp_path, piezo_fmu, x_in="setpont_x", params='zeta = 200, slew_mm_z = 1',
                         extra="[thermal]\ndT_K = 1.0\n")
    with pytest.raises(ScenarioError) as info:
        sc_mod.load(path)
    problems = info.value.problems
    assert [re.split(r"[ :]", p)[0] for p in problems] == [
        "thermal.dT_K", "stage.inputs.x", "stage.params.zeta", "stage.params.slew_mm_z"]
    assert problems[0].startswith("thermal.dT_K = 1.0: thermal growth is modelled by the built-in StageServo only")
    assert problems[1] == ("stage.inputs.x = 'setpont_x': PiezoXY has no variable of that name (did you mean "
                           "'setpoint_x' or 'setpoint_y'?); allowed: PiezoXY's Real inputs setpoint_x, setpoint_y")
    assert problems[3].startswith("stage.params.slew_mm_z = 1: PiezoXY has no variable 'slew_mm_z' (did you mean "
                                  "'slew_mm_s'?)")
    assert str(info.value).startswith(f"{path}: 4 problem(s):")


def test_build_stage_is_your_fmu_with_its_notes_or_the_builtin(piezo_fmu, tmp_path):
    sc = sc_mod.load(scenario_file(tmp_path, piezo_fmu, params="slew_mm_s = 0.01"))
    with components.build_stage(sc) as stage:
        assert isinstance(stage, MappedStage) and stage.name == "PiezoXY"
        assert stage.parameters()["slew_mm_s"].start == pytest.approx(0.02)   # the FMU's start value, SI
        assert stage.notes == ("stage.params.slew_mm_s = 0.01 is taken as SI: 0.01 m/s = 10 mm/s in the FMU "
                               "(write '10 mm/s' to give it in mm/s)",)
    with components.build_stage(sc_mod.load(None)) as stage:
        assert isinstance(stage, StageFMU) and stage.notes == ()


def test_the_position_drive_integrates_u_T_into_the_set_point(piezo_fmu, tmp_path):
    sc = sc_mod.load(scenario_file(tmp_path, piezo_fmu))
    with components.build_stage(sc) as stage:
        drive = StageDrive(stage, ["x", "y"], "position")
        for _ in range(3):
            drive.step_frame(T, 10, [1e-3, -2e-4])                 # m/s
        setpoints_mm = stage._backend.fmu.getReal([1, 2])
    np.testing.assert_allclose(setpoints_mm, [3 * 1e-3 * T * 1e3, 3 * -2e-4 * T * 1e3], rtol=1e-12)


def test_the_paper_step_at_100x_settles_on_the_piezo(piezo_fmu, tmp_path):
    run = run_scenario(sc_mod.load(scenario_file(tmp_path, piezo_fmu)))
    assert run.status == "ok", run.message
    m = step_metrics(run.vision.t_s, run.vision.error_px, run.step_vector_px, 1.0)
    assert m.settled and m.settling_time_s <= 0.1 + T + 1e-9 and m.overshoot_pct <= 5.0
    moved_um = (run.stage.x_true[-1, 0] - run.stage.x_true[0, 0]) * 1e6
    assert abs(moved_um - 43.75) <= 0.875 + 1e-6                      # 50 px at 100X, within the deadband
    assert np.all(np.isnan(run.stage.current_a)) and not run.stage.saturated.any()


@pytest.mark.slow
@pytest.mark.parametrize("omega_n_hz", [80.0, 30.0])   # a fast piezo and a slow one (the loop overshoots)
def test_analyze_predicts_your_stages_settling_within_one_frame_of_the_cosimulation(piezo_fmu, tmp_path,
                                                                                     omega_n_hz):
    from microservo.analysis.design import design_from_scenario
    from microservo.analysis.prediction import figures

    sc = sc_mod.load(scenario_file(tmp_path, piezo_fmu, params=f"omega_n_hz = {omega_n_hz}"))
    f = figures(design_from_scenario(sc))
    assert f["stage_model"].startswith("identified") and f["stable"]
    run = run_scenario(sc)
    m = step_metrics(run.vision.t_s, run.vision.error_px, run.step_vector_px, 1.0)
    assert run.status == "ok" and m.settled
    assert abs(f["settling_time_s"] - m.settling_time_s) <= T + 1e-9, (f["settling_time_s"], m.settling_time_s)


@pytest.mark.slow
def test_the_custom_rig_example_runs_end_to_end(piezo_fmu, tmp_path):
    from microservo.analysis.cli import main

    shutil.copyfile(EXAMPLES / "custom_rig.toml", tmp_path / "custom_rig.toml")
    shutil.copyfile(piezo_fmu, tmp_path / "PiezoXY.fmu")
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "custom_rig.toml"), "--out", str(out)]) == 0    # the preflight passes
    import json

    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "ok" and s["objective"] == "custom" and s["settling_time_s"] <= 0.1 + T + 1e-9
    assert s["object_pixel_um"] == pytest.approx(4.65 / 20.0)


def test_the_custom_rig_example_loads(piezo_fmu, tmp_path):
    shutil.copyfile(EXAMPLES / "custom_rig.toml", tmp_path / "custom_rig.toml")
    shutil.copyfile(piezo_fmu, tmp_path / "PiezoXY.fmu")
    sc = sc_mod.load(tmp_path / "custom_rig.toml")
    assert (sc.camera.width_px, sc.camera.height_px, sc.camera.bit_depth) == (1024, 768, 12)
    assert sc.optics.objective == "custom" and sc.stage.command == "position"
    assert sc.stage.params["slew_mm_s"] == "20 mm/s"
    assert "microservo fmu build --sources examples/piezo_stage --out examples/PiezoXY.fmu" in \
        (EXAMPLES / "custom_rig.toml").read_text()


def test_cli_builds_your_sources_and_lists_their_units(piezo_sources, tmp_path, capsys):
    from microservo.analysis.cli import main

    out = tmp_path / "PiezoXY3.fmu"
    assert main(["fmu", "build", "--sources", str(piezo_sources), "--fmi-version", "3", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out) and out.is_file()
    assert main(["fmu", "info", "--fmu", str(out), "--causality", "output"]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"{out}: PiezoXY, FMI 3.0 co-simulation; binary for this platform: yes")
    assert re.search(r"^position_x\s+output\s+Float64\s+mm\s", text, flags=re.M)     # its declared type's unit
    assert main(["fmu", "build", "--sources", str(tmp_path / "nothing")]) == 2
    assert "--sources " in capsys.readouterr().err
