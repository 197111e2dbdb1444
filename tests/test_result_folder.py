"""--out is written whole: an earlier result is refused without --force and replaced whole with it; a killed
command leaves the previous result and a sibling marked PARTIAL; two runs of one seed give byte-identical
summaries (timings go to timings.json)."""
import os
import signal
import subprocess
import sys
import time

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
