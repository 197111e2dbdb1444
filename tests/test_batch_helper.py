"""The helper process (microservo.cosim.batch.helper) and a run's PNGs drawn in it: the same files as drawn
in the run's own process, every answer in order, errors raised where the call was made, and a helper
that is gone leaving the PNGs to be drawn here."""
import os
import subprocess
import sys

import pytest

from microservo.cosim import scenario as sc_mod
from microservo.cosim.batch.helper import Helper, HelperLost
from microservo.cosim.loop.master import run_scenario
from microservo.cosim.output.run import summarize, write_run


def test_the_helper_and_the_plots_it_draws_import_nothing_heavy():
    """A command starts the helper before it imports numpy (the helper module is the standard library's),
    and the helper draws without loading OpenCV, fmpy or a run's modules (what would make it late)."""
    code = ("import sys; import microservo.cosim.batch.helper; a = sorted(m for m in ('numpy', 'matplotlib') "
            "if m in sys.modules); import microservo.cosim.output.plots; "
            "print(a, sorted(m for m in ('cv2', 'fmpy', 'scipy', 'control', 'microservo.cosim.scenario') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[] []", out


def test_answers_come_in_order_and_errors_are_raised_here():
    with Helper("colorsys") as h:
        pid, bad, square = h.submit(os.getpid), h.submit(int, "not a number"), h.submit(pow, 7, 2)
        assert pid.result() != os.getpid()  # another process
        with pytest.raises(ValueError, match="not a number"):
            bad.result()
        assert square.result() == 49
        assert h.submit(max, 3, 9).result() == 9  # still serving after an error
        proc = h._proc
    proc.join(timeout=20)  # told to stop: it ends by itself
    assert proc.exitcode == 0


def test_a_helper_that_is_gone_is_said_to_be_lost():
    h = Helper()
    h.submit(abs, -1).result()  # started
    h._proc.kill()
    h._proc.join(timeout=20)
    with pytest.raises(HelperLost):
        h.submit(abs, -2).result()
    with pytest.raises(HelperLost):  # and stays so
        h.submit(abs, -3).result()
    h.close()


@pytest.fixture(scope="module")
def short_run():
    run = run_scenario(sc_mod.load(None, ["optics.objective=200X", "run.duration_s=0.3"]))
    return run, summarize(run)


@pytest.mark.slow
def test_pngs_drawn_in_the_helper_are_the_files_drawn_here(tmp_path, short_run):
    run, summary = short_run
    here = write_run(run, tmp_path / "here", summary)
    with Helper("microservo.cosim.output.plots") as h:
        there = write_run(run, tmp_path / "there", summary, drawer=h)
    for name in ("step_response.png", "summary.json", "vision.csv", "stage.csv"):
        assert (there / name).read_bytes() == (here / name).read_bytes(), name


def test_a_lost_helper_leaves_the_pngs_to_be_drawn_here(tmp_path, short_run):
    run, summary = short_run
    h = Helper()
    h._proc.kill()
    h._proc.join(timeout=20)
    out = write_run(run, tmp_path / "r", summary, drawer=h)
    assert (out / "step_response.png").read_bytes() == write_run(run, tmp_path / "s", summary).joinpath(
        "step_response.png").read_bytes()
    h.close()


def test_only_the_script_starts_the_png_helper(tmp_path, monkeypatch):
    """``main`` called by a caller's own code starts no process (a spawned one would import the caller's
    script again); the script's ``main(helpers=True)`` draws the PNG in the helper, the same file."""
    from microservo.analysis import cli
    from microservo.analysis.cli.run import DRAWING_MODULES
    from microservo.cosim.batch import helper as helper_mod

    made = []

    class Recorded(helper_mod.Helper):
        def __init__(self, *modules):
            made.append(modules)
            super().__init__(*modules)

    monkeypatch.setattr(helper_mod, "Helper", Recorded)
    argv = ["--set", "optics.objective=200X", "--set", "run.duration_s=0.3"]
    assert cli.main(["run", "--out", str(tmp_path / "a"), *argv]) == 0
    assert made == []
    if not helper_mod.worth_a_helper():
        pytest.skip("one core: the script draws in its own process too")
    assert cli.main(["run", "--out", str(tmp_path / "b"), *argv], helpers=True) == 0
    assert made == [DRAWING_MODULES]
    assert (tmp_path / "b" / "step_response.png").read_bytes() == (tmp_path / "a" / "step_response.png").read_bytes()
