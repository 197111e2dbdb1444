"""``microservo paper``: Figure 5 drawn from the runs themselves, with the step and band the scenario used."""
import json

import pytest

from microservo.analysis.cli import main


@pytest.mark.parametrize("step_px", [20.0])
def test_figure5_plots_the_step_the_scenario_used(tmp_path, step_px):
    out = tmp_path / "paper"
    assert main(["paper", "--out", str(out), "--objectives", "100X", "--repeats", "1", "--dfd-repeats", "0",
                 "--set", f"step.px={step_px}"]) == 0
    data = json.loads((out / "paper.json").read_text())
    curve = data["figure5"]["100X"]
    assert curve["target_px"] == pytest.approx(step_px)
    assert curve["band_px"] == pytest.approx(1.0)          # max(2 % of 20 px, the 1 px deadband)
    assert curve["displacement_px"][0] == pytest.approx(0.0, abs=0.1)
    assert curve["displacement_px"][-1] == pytest.approx(step_px, abs=curve["band_px"])   # settled on 20, not 50
    assert data["servo"][0]["step_px"] == pytest.approx(step_px)
    assert (out / "figure5_step_responses.png").stat().st_size > 10_000
    assert (out / "runs" / "100X" / "seed1" / "summary.json").is_file()


@pytest.mark.slow
def test_paper_numbers_do_not_depend_on_the_workers(tmp_path):
    """Two worker processes (the runs and Figure 6 on a pool) give paper.json byte for byte as one
    process does; per-run PNGs only with --run-plots."""
    args = ["--objectives", "100X,500X", "--repeats", "2", "--dfd-repeats", "2", "--set", "run.duration_s=0.3"]
    assert main(["paper", "--out", str(tmp_path / "one"), "--workers", "1", *args]) == 0
    assert main(["paper", "--out", str(tmp_path / "two"), "--workers", "2", "--run-plots", *args]) == 0
    assert (tmp_path / "one" / "paper.json").read_bytes() == (tmp_path / "two" / "paper.json").read_bytes()
    assert not (tmp_path / "one" / "runs" / "100X" / "seed1" / "step_response.png").exists()
    assert (tmp_path / "two" / "runs" / "500X" / "seed2" / "step_response.png").stat().st_size > 10_000
    for name in ("summary.json", "vision.csv", "stage.csv"):
        assert (tmp_path / "one" / "runs" / "500X" / "seed2" / name).read_bytes() == \
               (tmp_path / "two" / "runs" / "500X" / "seed2" / name).read_bytes()


@pytest.mark.parametrize("argv, named", [
    (["--set", "controller.map_scale=-1"], "controller.map_scale = -1"),   # refused before Figure 6 starts
    (["--repeats", "0"], "--repeats 0"), (["--repeats", "1001"], "--repeats 1001"),
    (["--dfd-repeats", "51"], "--dfd-repeats 51"), (["--workers", "0"], "--workers 0"),
])
def test_paper_refuses_before_anything_runs(tmp_path, capsys, argv, named):
    assert main(["paper", "--out", str(tmp_path / "p"), *argv]) == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "p").exists()
