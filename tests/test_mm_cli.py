"""``microservo mm-core`` (instructions, or an interactive session that never waits on a terminal) and
``servo-mm``'s safety options, and a turned camera: refused on the model map, servoed on the calibrated one."""
import csv
import json
import subprocess
import sys

import pytest

from microservo.cosim.mm.extra import available  # sets PYMM_LOG_FILE before pymmcore-plus loads

if not available():
    pytest.skip("needs the extra microservo[mm]", allow_module_level=True)

from microservo.analysis.cli import main  # noqa: E402


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "microservo", *args], capture_output=True, text=True,
                          stdin=subprocess.DEVNULL, timeout=300)


def test_mm_core_prints_how_to_get_a_core(capsys):
    assert main(["mm-core", "--print", "--set", "optics.objective=20X"]) == 0
    out = capsys.readouterr().out
    assert "from microservo.cosim.mm.core import sim_core" in out and "optics.objective=20X" in out
    exec(compile(out, "<mm-core --print>", "exec"), {})  # the printed code runs


def test_mm_core_without_a_terminal_prints_instead_of_waiting():
    proc = _cli("mm-core")  # stdin is not a terminal
    assert proc.returncode == 0 and "sim_core" in proc.stdout and ">>>" not in proc.stderr


def test_mm_core_interactive_session_reads_stdin_and_closes_the_core():
    proc = subprocess.run([sys.executable, "-m", "microservo", "mm-core", "--interactive"], capture_output=True,
                          text=True, timeout=300,
                          input="core.setXYPosition(3.0, 4.0)\nprint('at', core.getXYPosition(), core.getPixelSizeUm())\n")
    assert proc.returncode == 0, proc.stderr
    assert "at (3.0, 4.0) 0.875" in proc.stdout
    assert "core closed" in proc.stderr and "Traceback" not in proc.stderr


def test_servo_mm_dry_run_sends_nothing_and_a_bad_travel_option_is_refused(tmp_path):
    out = tmp_path / "dry"
    assert main(["servo-mm", "--out", str(out), "--dry-run", "--set", "run.duration_s=0.1"]) == 0
    rows = list(csv.DictReader((out / "commands.csv").open()))
    assert len(rows) == 4 and {r["sent"] for r in rows} == {"0"}
    assert main(["servo-mm", "--out", str(tmp_path / "t"), "--travel-um=-10,10,-10,10"]) == 1  # refused: exit 1
    assert main(["servo-mm", "--out", str(tmp_path / "b"), "--travel-um", "10,-10,0"]) == 2


@pytest.mark.slow
def test_servo_mm_of_a_turned_camera_refuses_the_model_map_and_runs_on_the_calibrated_one(tmp_path, capsys):
    turned = ["--set", "camera.rotation_deg=90", "--set", "run.duration_s=0.3"]
    assert main(["servo-mm", "--out", str(tmp_path / "model"), *turned]) == 2  # the preflight: unstable, and why
    assert "camera is rotated 90 deg" in capsys.readouterr().err
    assert main(["servo-mm", "--out", str(tmp_path / "forced"), "--allow-unstable", *turned]) == 1
    assert "controller.jacobian = 'model' does not know it" in capsys.readouterr().out
    assert main(["calibrate", "--mm", "--out", str(tmp_path / "cal"), *turned]) == 0
    cal = tmp_path / "cal" / "calibration.json"
    assert main(["servo-mm", "--out", str(tmp_path / "cal_run"), *turned, "--set", "controller.jacobian=calibrated",
                 "--set", f"controller.calibration={cal}"]) == 0
    assert json.loads((tmp_path / "cal_run" / "summary.json").read_text())["status"] == "ok"
