import subprocess
import sys

from microservo.analysis.cli import main
from microservo.errors import FMUParameterError, ScenarioError


def test_version_prints_package_version(capsys):
    import microservo

    try:
        main(["--version"])
    except SystemExit as exc:
        assert exc.code == 0
    assert capsys.readouterr().out.strip() == f"microservo {microservo.__version__}"


def test_help_runs_as_console_module():
    out = subprocess.run([sys.executable, "-m", "microservo", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    assert "microservo" in out.stdout


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "microservo", *args], capture_output=True, text=True)


def test_user_errors_exit_2_without_traceback_bugs_keep_theirs(tmp_path):
    from microservo.analysis.cli.common import is_user_error


    assert is_user_error(ScenarioError(["x"])) and is_user_error(FMUParameterError("x.R"))
    assert is_user_error(FileNotFoundError(2, "No such file", "a.toml"))
    # a ValueError that no project module defines is a bug, not the user's mistake
    assert not is_user_error(ValueError("not enough values to unpack"))

    (tmp_path / "afile").write_text("")
    for args in (["run", "--out", str(tmp_path / "afile")],
                 ["run", "--set", 'controller.dofs=["z"]', "--out", str(tmp_path / "o")],  # z is invisible to J
                 ["run", "--set", "stage.params={x.R = -1}", "--out", str(tmp_path / "o2")]):
        proc = _cli(*args)
        assert proc.returncode == 2, (args, proc.stderr)
        assert "Traceback" not in proc.stderr and proc.stderr.startswith("microservo: error:")
