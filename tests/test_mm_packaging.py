"""The Micro-Manager extra: exact pins, installed as pinned; without it every other command works and the
Micro-Manager commands say what to install."""
import importlib.metadata
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from microservo.cosim.mm.extra import INSTALL, PINS, available

ROOT = Path(__file__).resolve().parents[1]
#: Runs the command line with pymmcore-plus made unimportable (as if the extra were not installed).
WITHOUT_EXTRA = ("import sys; sys.modules['pymmcore_plus'] = None; "
                 "from microservo.analysis.cli import main; sys.exit(main(sys.argv[1:]))")


def test_the_extra_pins_exact_versions_and_the_test_extra_includes_it():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert extras["mm"] == ["pymmcore-plus[io]==0.18.1", "pymmcore==12.5.1.75.0"]
    assert {r.split("[")[0].split("==")[0]: r.split("==")[1] for r in extras["mm"]} == PINS
    assert any(r.startswith("microservo[") and "mm" in r.split("[")[1].rstrip("]").split(",") for r in extras["test"])
    assert "microservo.cosim.mm" in tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]


def test_the_installed_versions_are_the_pins():
    if not available():
        pytest.skip("needs the extra microservo[mm]")
    for name, version in PINS.items():
        assert importlib.metadata.version(name) == version, name


def _without_extra(*args, cwd=None):
    return subprocess.run([sys.executable, "-c", WITHOUT_EXTRA, *args], capture_output=True, text=True, cwd=cwd)


@pytest.mark.parametrize("args", [["mm-core", "--print"], ["servo-mm", "--out", "{tmp}/o"],
                                  ["calibrate", "--mm", "--out", "{tmp}/c"],
                                  ["dfd", str(ROOT / "examples" / "dfd_serration_100x.toml"), "--mm",
                                   "--out", "{tmp}/d"]])
def test_without_the_extra_the_mm_commands_say_what_to_install(tmp_path, args):
    proc = _without_extra(*[a.format(tmp=tmp_path) for a in args])
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("microservo: error:") and INSTALL in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists() and not (tmp_path / "c").exists()  # refused before any work


@pytest.mark.slow
def test_without_the_extra_every_other_command_works(tmp_path):
    help_ = _without_extra("--help")
    assert help_.returncode == 0 and "mm-core" in help_.stdout and "servo-mm" in help_.stdout
    run = _without_extra("run", "--out", str(tmp_path / "run"), "--set", "run.duration_s=0.2")
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "run" / "summary.json").exists()
