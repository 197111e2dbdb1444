"""The preflight cache (analysis/preflight.py): the same answer as the computation, one entry per design
whatever the seed, a new one for a changed design, file or code, a spoiled file recomputed; a repeated
``microservo run`` does not import python-control."""
import json
import subprocess
import sys

import pytest

from microservo.analysis import preflight, preflight_check
from microservo.cosim import scenario as sc_mod


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setattr(preflight, "cache_dir", lambda: tmp_path / "preflight")
    monkeypatch.setattr(preflight, "_memory", {})
    return tmp_path / "preflight"


def test_seed_shares_the_key_and_design_changes_it():
    base = sc_mod.load(None, [])
    assert preflight.design_key(base) == preflight.design_key(sc_mod.load(None, ["run.seed=7"]))
    for change in ("controller.q=40", "controller.l=0.001", "optics.objective=20X", "run.frame_rate_hz=60",
                   "stage.params={\"x.mass\" = 12.0}", "timing.readout_s=0.01"):
        assert preflight.design_key(sc_mod.load(None, [change])) != preflight.design_key(base), change


def test_key_follows_the_code(monkeypatch):
    sc = sc_mod.load(None, [])
    before = preflight.design_key(sc)
    monkeypatch.setattr(preflight, "code_hash", lambda: "another version")
    assert preflight.design_key(sc) != before


@pytest.mark.slow
def test_cached_answers_are_the_computed_ones_and_survive_a_new_process(cache, monkeypatch):
    stable = sc_mod.load(None, [])
    unstable = sc_mod.load(None, ["controller.map_scale=[-1.0,-1.0]"])  # sign error: positive feedback
    calls = []
    real = preflight_check.run_preflight
    monkeypatch.setattr(preflight_check, "run_preflight", lambda s: calls.append(1) or real(s))
    want = [real(stable), real(unstable)]
    assert want[0] == [] and want[1] and "unstable" in want[1][0]
    assert [preflight.run_preflight(stable), preflight.run_preflight(unstable)] == want
    assert len(calls) == 2 and len(list(cache.glob("*.json"))) == 2
    preflight.run_preflight(sc_mod.load(None, ["run.seed=3"]))   # same design: from memory
    monkeypatch.setattr(preflight, "_memory", {})                # a new process: from disk
    assert preflight.run_preflight(unstable) == want[1]
    assert len(calls) == 2


@pytest.mark.parametrize("content", ["", "{not json", '{"a": 1}', "[1, 2]", "\xff\xfe"])
def test_a_spoiled_entry_is_recomputed_and_rewritten(cache, content):
    sc = sc_mod.load(None, ["controller.map_scale=[-1.0,-1.0]"])
    want = preflight_check.run_preflight(sc)
    path = cache / f"{preflight.design_key(sc)}.json"
    cache.mkdir(parents=True)
    path.write_bytes(content.encode("latin-1"))
    assert preflight.run_preflight(sc) == want
    assert json.loads(path.read_text()) == {"problems": want, "notes": preflight_check.capture_notes(sc)}


@pytest.mark.slow
def test_a_repeated_run_does_not_import_python_control(tmp_path):
    """... nor scipy or pandas (python-control's own imports, and what a sweep's results use)."""
    code = ("import sys; from microservo.analysis.cli import main; "
            "rc = main(['run', '--out', sys.argv[1], '--set', 'run.duration_s=0.2']); "
            "print(rc, [m for m in ('control', 'scipy', 'pandas') if m in sys.modules])")
    first = subprocess.run([sys.executable, "-c", code, str(tmp_path / "a")], capture_output=True, text=True)
    second = subprocess.run([sys.executable, "-c", code, str(tmp_path / "b")], capture_output=True, text=True)
    assert first.returncode == 0 and second.returncode == 0, first.stderr + second.stderr
    assert second.stdout.strip().splitlines()[-1] == "0 []"
    assert (tmp_path / "a" / "summary.json").read_bytes() == (tmp_path / "b" / "summary.json").read_bytes()
