"""--out is written whole: an earlier result is refused without --force and replaced whole with it; a killed
command leaves the previous result and a sibling marked PARTIAL; a kill -9 at random instants and at each step
of the folder swap leaves every folder complete, marked PARTIAL or empty; two runs of one seed give
byte-identical summaries (timings go to timings.json)."""
import os
import signal
import subprocess
import sys
import time

import pytest

from microservo.analysis.cli import main
from microservo.cosim.output.files import PARTIAL_MARKER, RESULT_MARKER

SHORT = ["--set", "run.duration_s=0.2", "--set", "optics.objective=200X"]


def test_an_earlier_result_is_refused_without_force_and_replaced_whole_with_it(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["run", "--out", str(out), *SHORT]) == 0
    assert (out / RESULT_MARKER).is_file() and not (out / PARTIAL_MARKER).exists()
    (out / "stale.txt").write_text("from an earlier version")
    capsys.readouterr()
    assert main(["run", "--out", str(out), *SHORT]) == 2
    assert "--force" in capsys.readouterr().err and (out / "stale.txt").exists()
    assert main(["run", "--out", str(out), "--force", *SHORT]) == 0
    assert not (out / "stale.txt").exists() and (out / "summary.json").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".r.")]   # no leftovers beside it


def test_out_must_be_a_folder_and_never_replaces_other_files(tmp_path, capsys):
    assert main(["run", "--out", "", *SHORT]) == 2
    assert "--out ''" in capsys.readouterr().err
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    assert main(["run", "--out", str(mine), "--force", *SHORT]) == 2
    assert "not a microservo result" in capsys.readouterr().err and (mine / "thesis.tex").read_text() == "precious"
    afile = tmp_path / "afile"
    afile.write_text("")
    assert main(["run", "--out", str(afile), *SHORT]) == 2


def test_a_refused_run_writes_nothing(tmp_path, capsys):
    out = tmp_path / "unstable"
    assert main(["run", "--out", str(out), "--set", "controller.latency_frames=3"]) == 2
    assert "predicted unstable" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.iterdir())


def test_two_runs_of_one_seed_give_byte_identical_summaries(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["run", "--out", str(a), *SHORT]) == 0
    assert main(["run", "--out", str(b), *SHORT]) == 0
    for name in ("summary.json", "vision.csv", "stage.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert "real_time_factor" in (a / "timings.json").read_text()
    assert "wall" not in (a / "summary.json").read_text()


@pytest.mark.slow
def test_a_killed_run_leaves_the_previous_result_and_a_marked_partial_folder(tmp_path):
    out = tmp_path / "r"
    assert main(["run", "--out", str(out), *SHORT]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    proc = subprocess.Popen([sys.executable, "-m", "microservo", "run", "--out", str(out), "--force",
                             "--set", "run.duration_s=60", "--set", "run.render=full"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not [p for p in tmp_path.iterdir() if p.name.startswith(".r.partial")]:
        time.sleep(0.1)
    time.sleep(1.0)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before        # the earlier run, intact
    partial = [p for p in tmp_path.iterdir() if p.name.startswith(".r.partial")]
    assert len(partial) == 1 and (partial[0] / PARTIAL_MARKER).is_file()


# --- kill -9 wherever it lands -------------------------------------------------------------------------
DETERMINISTIC = ("summary.json", "vision.csv", "stage.csv", "scenario.toml")

# Runs the CLI in a child that SIGKILLs itself at one exact point of the folder swap: before the exchange,
# right after it, or in the middle of removing the replaced result (after its Nth file).
KILL_AT = r"""
import os, signal, sys
from microservo.cosim.output import files
point = sys.argv[1]
die = lambda: os.kill(os.getpid(), signal.SIGKILL)
real_exchange, real_unlink = files._exchange, os.unlink
swapped = []
def exchange(a, b):
    if point == "before-exchange":
        die()
    ok = real_exchange(a, b)
    swapped.append(ok)
    if point == "after-exchange":
        die()
    return ok
def unlink(*a, **k):
    real_unlink(*a, **k)
    if point.startswith("removing-") and swapped:
        swapped.append(None)
        if len(swapped) - 1 == int(point.split("-")[1]):
            die()
files._exchange, os.unlink = exchange, unlink
from microservo.analysis.cli import main
sys.exit(main(sys.argv[2:]))
"""


def _folder_state(folder, reference):
    """'complete', 'partial' or 'empty'; anything else (a folder that claims to be whole and is not) fails."""
    names = {p.name for p in folder.iterdir()}
    if PARTIAL_MARKER in names:
        return "partial"
    if not names:
        return "empty"
    assert RESULT_MARKER in names, f"{folder.name}: files {sorted(names)} with neither marker"
    assert names == set(reference), f"{folder.name}: marked complete but holds {sorted(names)}"
    for name in DETERMINISTIC:
        assert (folder / name).read_bytes() == reference[name], f"{folder.name}/{name} is mixed"
    return "complete"


def _check_whole(tmp_path, reference, had_previous):
    out = tmp_path / "r"
    if had_previous or out.exists():
        assert out.is_dir() and _folder_state(out, reference) == "complete"   # never partial, never empty
    for sibling in tmp_path.iterdir():
        if sibling.name.startswith(".r."):
            _folder_state(sibling, reference)


def _reference(tmp_path):
    ref = tmp_path / "reference"
    assert main(["run", "--out", str(ref), *SHORT]) == 0
    return {p.name: p.read_bytes() for p in ref.iterdir()}


@pytest.mark.slow
def test_a_kill_at_each_step_of_the_swap_leaves_whole_folders(tmp_path):
    reference = _reference(tmp_path)
    for point in ("before-exchange", "after-exchange", "removing-1", "removing-3"):
        case = tmp_path / point
        case.mkdir()
        assert main(["run", "--out", str(case / "r"), *SHORT]) == 0
        proc = subprocess.run([sys.executable, "-c", KILL_AT, point, "run", "--out", str(case / "r"), "--force",
                               *SHORT], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=300)
        assert proc.returncode == -signal.SIGKILL, (point, proc.stderr.decode()[-2000:])
        _check_whole(case, reference, had_previous=True)
        assert [p for p in case.iterdir() if p.name.startswith(".r.")], point   # the kill left its sibling


@pytest.mark.slow
def test_kill_9_at_random_instants_leaves_the_previous_run_a_complete_new_one_or_a_marked_partial(tmp_path):
    import numpy as np
    reference = _reference(tmp_path)
    command = [sys.executable, "-m", "microservo", "run", *SHORT]
    started = time.monotonic()
    subprocess.run([*command, "--out", str(tmp_path / "timed")], check=True, stdout=subprocess.DEVNULL)
    whole = time.monotonic() - started
    rng = np.random.default_rng(16)
    for i, instant in enumerate(rng.uniform(0.1, 1.1, 8) * whole):
        case = tmp_path / f"case{i}"
        case.mkdir()
        had_previous = i % 2 == 0
        if had_previous:
            assert main(["run", "--out", str(case / "r"), *SHORT]) == 0
        proc = subprocess.Popen([*command, "--out", str(case / "r"), "--force"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(instant)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        _check_whole(case, reference, had_previous)
