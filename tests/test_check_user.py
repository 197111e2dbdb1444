"""microservo check of the user's own scenarios: baselines they own, per-scenario tolerances, tubes, JUnit / JSON /
Markdown output, a folder of scenarios, the pool, bad baselines, and the pytest API (microservo.testing)."""
from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w
import xmlschema

from microservo.analysis import check as ck
from microservo.analysis.cli import main
from microservo.analysis.tubes import tube_check
from microservo.errors import InputError
from microservo.testing import ScenarioAssertionError, assert_matches_baseline, assert_settles

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
JUNIT = xmlschema.XMLSchema(str(Path(__file__).parent / "data" / "junit.xsd"))
T = 1 / 30


def junit_cases(path: Path):
    """(classname, name, failure message or None) of every test case of a JUnit file valid against the schema."""
    JUNIT.validate(str(path))
    import xml.etree.ElementTree as ET

    out = []
    for case in ET.parse(path).getroot().iter("testcase"):
        fail = case.find("failure")
        out.append((case.get("classname"), case.get("name"), None if fail is None else fail.get("message")))
    return out


def edit_toml(path: Path, edit) -> None:
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    edit(data)
    path.write_text(tomli_w.dumps(data), encoding="utf-8")


@pytest.fixture
def rig(tmp_path, piezo_fmu) -> Path:
    """examples/custom_rig.toml beside its piezo FMU, in a folder of its own."""
    folder = tmp_path / "rigs"
    folder.mkdir()
    shutil.copyfile(EXAMPLES / "custom_rig.toml", folder / "custom_rig.toml")
    shutil.copyfile(piezo_fmu, folder / "PiezoXY.fmu")
    return folder / "custom_rig.toml"


# ------------------------------------------------------------------------------------------------ tubes

def test_a_tube_holds_its_own_curve_and_catches_a_departure_where_it_happens():
    t = np.arange(31) * T
    y = 50.0 * np.exp(-t / 0.02)
    assert tube_check(t, y, t, y, 0.0).ok
    moved = y.copy()
    moved[3] += 0.7
    res = tube_check(t, y, t, moved, 0.5)
    assert not res.ok and res.outside == 1 and res.first_t_s == pytest.approx(3 * T)
    assert res.first_excess == pytest.approx(0.2) and res.first_upper == pytest.approx(y[3] + 0.5)
    assert "left the tube at t = 0.1000 s" in res.describe("error_norm_px")
    assert tube_check(t, y, t, moved, 0.7 + 1e-9).ok


def test_a_time_tolerance_admits_a_curve_moved_in_time_and_a_value_one_within_the_band():
    t = np.linspace(0, 1, 101)
    ref = np.where(t >= 0.5, 1.0, 0.0)
    late = np.where(t >= 0.52, 1.0, 0.0)
    assert not tube_check(t, ref, t, late, 0.1).ok
    assert tube_check(t, ref, t, late, 0.1, time_s=0.03).ok
    res = tube_check(t, ref, t, late, 0.1, time_s=0.01)
    assert res.first_t_s == pytest.approx(0.51) and res.outside == 1  # 0.50 has the step in its window


def test_nan_agrees_only_with_nan_and_time_past_the_reference_is_outside():
    t = np.arange(5.0)
    ref = np.array([1.0, np.nan, 1.0, 1.0, 1.0])
    assert tube_check(t, ref, t, ref, 0.1).ok
    assert not tube_check(t, ref, t, np.ones(5), 0.1).ok
    longer = np.arange(7.0)
    res = tube_check(t, np.ones(5), longer, np.ones(7), 0.1)
    assert not res.ok and res.outside == 2 and res.first_t_s == 5.0


# --------------------------------------------------------------------------------------- your own rig

@pytest.mark.slow
def test_your_rig_checked_against_your_baseline_fails_naming_the_metric_and_junit_holds_that_failure(rig, tmp_path,
                                                                                                      capsys):
    """custom_rig with its piezo FMU: `check --update` writes a baseline the user owns; the piezo's omega_n lowered
    until settling grows by frames (0.1 s -> 0.2 s; the frame grid steps from 0.133 s at 11 Hz to 0.2 s at 10.5 Hz)
    fails on exactly that metric (the lab allows this rig 10 %-points of overshoot), reported as a changed
    scenario; the JUnit file validates and holds exactly that failure."""
    base = tmp_path / "baseline.toml"
    assert main(["check", "--update", "--baseline", str(base), str(rig), "--signals", "none"]) == 0
    capsys.readouterr()
    rec = ck.load_baseline(base).scenarios["custom_rig"]
    assert rec["source"] == "rigs/custom_rig.toml" and len(rec["fmu_sha256"]) == 64 and rec["signals"] == []
    assert rec["metrics"]["settling_time_s"] == pytest.approx(0.1)
    edit_toml(base, lambda d: d["scenarios"]["custom_rig"].update(
        tolerances={"overshoot_pct": {"value": 10.0, "why": "this rig's gripper tolerates overshoot"}}))
    assert main(["check", "--baseline", str(base), str(rig)]) == 0
    capsys.readouterr()

    rig.write_text(rig.read_text().replace("omega_n_hz = 80.0", "omega_n_hz = 10.5"))
    junit = tmp_path / "check.xml"
    assert main(["check", "--baseline", str(base), str(rig), "--junit", str(junit)]) == 1
    out = capsys.readouterr().out
    assert "note: custom_rig: changed since the baseline: stage.params.omega_n_hz: 80.0 -> 10.5" in out
    bad = [line for line in out.splitlines() if line.startswith("REGRESSION")]
    assert len(bad) == 1 and re.match(r"REGRESSION custom_rig: settling_time_s regressed: measured 0\.2, baseline "
                                      r"0\.1 \(tolerance ±0\.0334\)", bad[0]), bad
    cases = junit_cases(junit)
    assert {(c, n) for c, n, _ in cases} == {("custom_rig", m) for m in ck.STEP_METRICS}
    failed = [(c, n, m) for c, n, m in cases if m is not None]
    assert failed == [("custom_rig", "settling_time_s",
                       "settling_time_s regressed: measured 0.2, baseline 0.1 (tolerance ±0.0334)")]


@pytest.mark.slow
def test_a_tube_catches_a_slower_rise_that_every_metric_lets_pass(tmp_path, capsys):
    """The paper's 100X step with the command limited to 0.95 mm/s (below its first command): the rise is about
    10 % slower and settles on the same frame, every scalar metric within its tolerance; the tube of the error
    curve fails at the first frame, saying by how much."""
    folder = tmp_path / "rigs"
    folder.mkdir()
    scenario = folder / "step100.toml"
    scenario.write_text('[optics]\nobjective = "100X"\n')
    base = tmp_path / "b.toml"
    assert main(["check", "--update", "--baseline", str(base), str(scenario)]) == 0
    assert (tmp_path / "b.curves" / "step100.csv").is_file()
    scenario.write_text('[optics]\nobjective = "100X"\n\n[controller]\nv_max_mm_s = 0.95\n')
    capsys.readouterr()
    summary, data = tmp_path / "s.md", tmp_path / "r.json"
    assert main(["check", "--baseline", str(base), str(scenario), "--summary", str(summary), "--json",
                 str(data)]) == 1
    out = capsys.readouterr().out
    bad = [line for line in out.splitlines() if line.startswith("REGRESSION")]
    assert len(bad) == 1 and bad[0].startswith("REGRESSION step100: tube:error_norm_px regressed: error_norm_px left "
                                               "the tube at t = 0.0333 s:"), bad
    excess = float(re.search(r"by ([0-9.]+) \(", bad[0]).group(1))
    assert excess > 2.0  # 10 % of a 40 px first move, less the 1 px tube
    result = json.loads(data.read_text())
    checks = {c["metric"]: c for c in result["scenarios"]["step100"]["checks"]}
    assert all(checks[m]["ok"] for m in ck.STEP_METRICS) and not checks["tube:error_norm_px"]["ok"]
    assert result["ok"] is False and result["failures"] == [bad[0][len("REGRESSION "):]]
    assert "REGRESSION" in summary.read_text() and "**FAIL**" in summary.read_text()


@pytest.mark.slow
def test_a_folder_of_scenarios_on_the_pool_gives_the_serial_results(tmp_path, capsys):
    folder = tmp_path / "rigs"
    folder.mkdir()
    (folder / "a20.toml").write_text('[optics]\nobjective = "20X"\n')
    (folder / "b500.toml").write_text('[optics]\nobjective = "500X"\n')
    (folder / "grid.toml").write_text('[sweep]\nseeds = 2\n')  # a sweep file: not a scenario
    base = tmp_path / "b.toml"
    assert main(["check", "--update", "--baseline", str(base), str(folder), "--workers", "2"]) == 0
    assert sorted(ck.load_baseline(base).scenarios) == ["a20", "b500"]
    serial = ck.run_check(base, sources=ck.discover([str(folder)]))
    pooled = ck.run_check(base, sources=ck.discover([str(folder)]), workers=2, out_dir=tmp_path / "runs")
    assert [(r.scenario, r.metric, r.measured, r.ok) for r in serial.rows] == \
           [(r.scenario, r.metric, r.measured, r.ok) for r in pooled.rows]
    on_dask = ck.run_check(base, sources=ck.discover([str(folder)]), scheduler="local", workers=2)
    assert [(r.scenario, r.metric, r.measured, r.ok) for r in on_dask.rows] == \
           [(r.scenario, r.metric, r.measured, r.ok) for r in serial.rows]
    assert not serial.failures and len(serial.rows) == 2 * 4
    assert (tmp_path / "runs" / "b500" / "step_response.png").is_file()
    capsys.readouterr()
    assert main(["check", "--baseline", str(base)]) == 0  # the baseline's own scenarios, found by their source


# ----------------------------------------------------------------------------------------- bad input

@pytest.fixture
def small_baseline(tmp_path):
    folder = tmp_path / "rigs"
    folder.mkdir()
    (folder / "s20.toml").write_text('[optics]\nobjective = "20X"\n')
    base = tmp_path / "b.toml"
    assert main(["check", "--update", "--baseline", str(base), str(folder / "s20.toml")]) == 0
    return base, folder / "s20.toml"


def test_bad_baselines_each_get_one_clear_message(small_baseline, tmp_path, capsys):
    base, scenario = small_baseline
    capsys.readouterr()

    def fails_with(args, message):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        assert re.search(message, err), err

    other = tmp_path / "other.toml"
    other.write_text('[optics]\nobjective = "200X"\n')
    fails_with(["check", "--baseline", str(base), str(other)], r"scenario 'other': not in baseline .*it holds s20")
    curve = tmp_path / "b.curves" / "s20.csv"
    lines = curve.read_text().splitlines()
    curve.write_text("\n".join(lines[:-1]) + "\n")
    fails_with(["check", "--baseline", str(base)], r"s20\.csv: 30 rows, but the baseline says samples = 31")
    curve.write_text("t_s,something_else\n0,1\n")
    fails_with(["check", "--baseline", str(base)], r"s20\.csv: no column error_norm_px")
    curve.unlink()
    fails_with(["check", "--baseline", str(base)], r"s20\.csv: file not found")
    text = base.read_text()
    base.write_text(text.replace("format = 2", "format = 7"))
    fails_with(["check", "--baseline", str(base)], r"format = 7; this version reads format 1 or 2")
    base.write_text(text.replace('[tubes.error_norm_px]', '[tubes.error_nrm_px]'))
    fails_with(["check", "--baseline", str(base)], r"tubes\.error_nrm_px: unknown signal")
    base.write_text(text.replace('source = "rigs/s20.toml"', 'source = "rigs/gone.toml"'))
    fails_with(["check", "--baseline", str(base)], r"scenarios\.s20\.source = 'rigs/gone\.toml': no such file")
    fails_with(["check", "--update", "--baseline", str(base), str(scenario), "--signals", "error_nrom_px"],
               r"--signals 'error_nrom_px': unknown signal\(s\) error_nrom_px; known: error_norm_px")


def test_two_scenarios_of_one_name_are_refused(tmp_path):
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "rig.toml").write_text('[optics]\nobjective = "20X"\n')
    with pytest.raises(InputError, match="two scenarios are named 'rig'"):
        ck.discover([str(tmp_path / "a"), str(tmp_path / "b")])


# ------------------------------------------------------------------------------------------ pytest API

def test_assert_settles_passes_and_fails_naming_the_metric_the_value_the_limit_and_the_files(tmp_path):
    out = assert_settles("paper_100x", within_s=0.15, overshoot_pct=5.0, out_dir=tmp_path / "ok")
    assert out.metrics["settling_time_s"] == pytest.approx(0.1) and (tmp_path / "ok" / "summary.json").is_file()
    with pytest.raises(ScenarioAssertionError) as err:
        assert_settles(out, within_s=0.05)
    msg = str(err.value)
    assert "settling_time_s = 0.1, limit 0.05" in msg and str(tmp_path / "ok") in msg


def test_assert_matches_baseline_with_the_committed_baseline_and_a_changed_one(tmp_path):
    assert_matches_baseline("paper_500x", ck.default_baseline_path(), out_dir=tmp_path / "a")
    data = tomllib.loads(ck.default_baseline_path().read_text(encoding="utf-8"))
    data["scenarios"]["paper_500x"]["metrics"]["settling_time_s"] = 0.2
    edited = tmp_path / "baseline.toml"
    edited.write_text(tomli_w.dumps(data), encoding="utf-8")
    shutil.copytree(ck.default_baseline_path().parent / "baseline.curves", tmp_path / "baseline.curves")
    with pytest.raises(ScenarioAssertionError, match=r"paper_500x: settling_time_s regressed: measured 0\.1, baseline "
                                                     r"0\.2"):
        assert_matches_baseline("paper_500x", edited, out_dir=tmp_path / "b")


def test_the_run_fixture_runs_into_the_tests_folder(microservo_run, tmp_path):
    out = microservo_run("paper_20x")
    assert out.out_dir == tmp_path / "paper_20x" and out.status == "ok"
    assert math.isfinite(out.metrics["settling_time_s"]) and len(out.curves["error_norm_px"]) == len(out.t_s)


@pytest.mark.slow
def test_the_docs_example_test_file_passes_under_pytest(tmp_path):
    """The Python example of docs/regression_checks.md, run as a test file by pytest in a fresh process (the
    microservo_run fixture comes from the installed plugin)."""
    text = (ROOT / "docs" / "regression_checks.md").read_text(encoding="utf-8")
    block = re.search(r"```python\n(# tests/test_my_rig\.py\n.*?)```", text, re.S).group(1)
    (tmp_path / "test_my_rig.py").write_text(block)
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path)],
                          capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "3 passed" in proc.stdout
