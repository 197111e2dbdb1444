"""The command line: version and help, the user-error rule (exit 2, one line) against bugs (traceback, exit 1)."""
import subprocess
import sys

import pytest

from microservo.analysis.cli import EXIT_FAILED, EXIT_INPUT, main, user_message
from microservo.errors import FMUParameterError, InputError, ScenarioError, SetupError


def test_version_prints_package_version(capsys):
    import microservo

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"microservo {microservo.__version__}"


def test_version_verbose_says_the_compiler_the_cache_and_each_kernels_backend(capsys, monkeypatch, tmp_path):
    from microservo import native

    assert main(["--version", "--verbose"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("microservo ") and any(line.startswith("C compiler: ") for line in out)
    assert any(line.startswith("cache: ") for line in out) and f"{native.ENV}: auto" in out
    for name in native.KERNELS:
        assert f"  {name}: compiled" in out, out


def test_build_says_in_one_line_what_it_built_and_what_is_in_use(capsys):
    assert main(["build"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("microservo build: 7 of 7 kernels compiled; stage FMU StageServo-")


def test_help_runs_as_console_module():
    out = subprocess.run([sys.executable, "-m", "microservo", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for command in ("paper", "run", "analyze", "report", "check", "track", "dfd", "fmu"):
        assert command in out.stdout


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "microservo", *args], capture_output=True, text=True)


def test_the_user_error_family_is_explicit():
    assert user_message(ScenarioError(["x"])) and user_message(FMUParameterError("x.R"))
    assert user_message(InputError("--out: bad")) == "--out: bad"
    assert user_message(SetupError("no C compiler"))
    assert "a.toml" in user_message(FileNotFoundError(2, "No such file", "a.toml"))
    # a plain ValueError, even one raised inside microservo, is a bug, not the user's mistake
    assert user_message(ValueError("not enough values to unpack")) is None
    assert user_message(KeyError("x")) is None


@pytest.mark.slow
def test_user_errors_exit_2_without_traceback(tmp_path):
    (tmp_path / "afile").write_text("")
    for args in (["run", "--out", str(tmp_path / "afile")],
                 ["run", "--set", 'controller.dofs=["z"]', "--out", str(tmp_path / "o")],  # z is invisible to J
                 ["run", "--set", "stage.params={x.R = -1}", "--out", str(tmp_path / "o2")]):
        proc = _cli(*args)
        assert proc.returncode == EXIT_INPUT, (args, proc.stderr)
        assert "Traceback" not in proc.stderr and proc.stderr.startswith("microservo: error:")


def test_a_plain_value_error_inside_a_command_is_shown_as_a_bug(tmp_path, monkeypatch, capsys):
    import microservo.cosim.output.run as run_output

    def broken(*args, **kwargs):
        raise ValueError("operands could not be broadcast together")

    monkeypatch.setattr(run_output, "run_and_write", broken)
    assert main(["run", "--out", str(tmp_path)]) == EXIT_FAILED
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err
    assert "ValueError: operands could not be broadcast together" in err
    assert "this is a bug in microservo" in err
    assert "microservo: error:" not in err


def test_parsing_the_command_line_imports_nothing_heavy():
    """--version, --help, every command's --help and an argparse usage error answer without importing
    numpy, OpenCV, python-control, matplotlib or fmpy: each command imports what it uses, in its handler."""
    import subprocess
    import sys

    code = """
import contextlib, io, sys
from microservo.analysis.cli import build_parser, main
names = sorted(build_parser()._subparsers._group_actions[0].choices)
for argv in [['--version'], ['--help'], ['run', '--no-such-option']] + [[n, '--help'] for n in names]:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        try:
            main(argv)
        except SystemExit:
            pass
print(len(names), sorted(m for m in ('numpy', 'scipy', 'cv2', 'control', 'matplotlib', 'fmpy') if m in sys.modules))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split(maxsplit=1)
    assert int(out[0]) >= 14 and out[1].strip() == "[]", out


def test_the_process_exit_keeps_what_an_ordinary_exit_does():
    """exit_process: the status, buffered output and atexit's handlers as at an ordinary exit; a non-daemon
    thread still running gets the ordinary exit (it is waited for), not a cut."""
    import subprocess
    import sys

    code = ("import atexit, sys; from microservo.analysis.cli import exit_process; "
            "atexit.register(lambda: print('handler ran')); sys.stdout.write('buffered '); exit_process(3)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert (p.returncode, p.stdout) == (3, "buffered handler ran\n")
    code = ("import threading, time; from microservo.analysis.cli import exit_process; "
            "threading.Thread(target=lambda: (time.sleep(0.3), print('thread done'))).start(); exit_process(4)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert (p.returncode, p.stdout) == (4, "thread done\n")


def test_a_profiled_command_still_writes_its_profile(tmp_path):
    """``python -m cProfile -o F -m microservo ...``: cProfile writes F after the program, so the exit is the
    ordinary one under a profiler."""
    import pstats
    import subprocess
    import sys

    prof = tmp_path / "cli.prof"
    p = subprocess.run([sys.executable, "-m", "cProfile", "-o", str(prof), "-m", "microservo", "paper", "--out",
                        str(tmp_path / "x"), "--repeats", "0"], capture_output=True, text=True)  # main returns 2
    assert "--repeats 0" in p.stderr and prof.is_file(), p.stderr  # (cProfile itself swallows the status)
    assert pstats.Stats(str(prof)).total_calls > 0


def test_the_script_exits_with_the_commands_status(tmp_path):
    """``python -m microservo`` ends through entry(): a user's mistake is status 2 with its one line."""
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "microservo", "paper", "--out", str(tmp_path / "x"), "--repeats", "0"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.startswith("microservo: error: --repeats 0"), p.stderr
