import subprocess
import sys

from analysis.cli import main


def test_version_prints_package_version(capsys):
    import cosim

    try:
        main(["--version"])
    except SystemExit as exc:
        assert exc.code == 0
    assert capsys.readouterr().out.strip() == f"microservo {cosim.__version__}"


def test_help_runs_as_console_module():
    out = subprocess.run([sys.executable, "-m", "analysis.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    assert "microservo" in out.stdout
