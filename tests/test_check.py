"""microservo check: the committed baseline holds; a tampered or foreign one is caught."""
import math
import re

import pytest

from microservo.analysis import check as ck
from microservo.analysis.cli import main
from microservo.errors import InputError


@pytest.fixture(scope="module")
def measured():
    base = ck.load_baseline(ck.default_baseline_path())
    return ck.measure_all(list(base.scenarios))


def _tampered(tmp_path, old, new, count=1):
    text = ck.default_baseline_path().read_text(encoding="utf-8")
    assert text.count(old) >= 1, old
    path = tmp_path / "baseline.toml"
    path.write_text(text.replace(old, new, count), encoding="utf-8")
    _with_curves(path)
    return path


def _with_curves(path):
    """The committed reference curves beside a baseline written to ``path`` (``<stem>.curves``, named in the file
    as ``baseline.curves``: a copy under both names)."""
    import shutil

    src = ck.default_baseline_path().parent / "baseline.curves"
    for name in ("baseline.curves", f"{path.stem}.curves"):
        if not (path.parent / name).exists():
            shutil.copytree(src, path.parent / name)


def test_committed_baseline_holds(measured):
    # CI's settling-time regression check: the same comparison `microservo check` makes
    rows = ck.check(measurements=measured)
    assert {r.scenario for r in rows} == set(ck.DEFAULT_CHECK_SCENARIOS)
    assert len([r for r in rows if not r.is_tube]) == 4 * 3 + 3
    assert {r.scenario for r in rows if r.is_tube} == set(ck.DEFAULT_CHECK_SCENARIOS)  # each one's error curve
    assert ck.failures(rows) == [], ck.format_rows(rows)


def test_baseline_holds_the_paper_claims():
    # the committed numbers themselves: ~0.1 s +/- a frame, little overshoot, thermal drift
    # of the closed form alpha L dT (1 - e^-1) at 20 s, hypot over x and y (L = 0.15 m)
    b = ck.load_baseline(ck.default_baseline_path())
    for name in ("paper_20x", "paper_100x", "paper_200x", "paper_500x"):
        m = b.scenarios[name]["metrics"]
        assert abs(m["settling_time_s"] - 0.1) <= 1 / 30 + 1e-9
        assert m["overshoot_pct"] <= 5.0
    drift = 1.15e-5 * 0.15 * 2.0 * (1 - math.exp(-1)) * math.sqrt(2) * 1e6
    # the FMU's growth is alpha (L + x) dT; x stays within microns of 0: 1e-4 relative
    assert b.scenarios["thermal_hold_20s"]["metrics"]["encoder_only_drift_um"] == pytest.approx(drift, rel=1e-4)


def test_tampered_settling_time_fails_naming_it(tmp_path, measured, capsys):
    # baseline says one frame (0.0333 s) where 0.1 s is measured: two frames off, beyond +/- one frame
    path = _tampered(tmp_path, 'settling_time_s = 0.1\n', 'settling_time_s = 0.0333\n')
    b = ck.load_baseline(path)
    tampered = [n for n, r in b.scenarios.items() if r["metrics"].get("settling_time_s") == 0.0333]
    assert len(tampered) == 1
    name = tampered[0]
    rows = ck.check(path, measurements=measured)
    bad = ck.failures(rows)
    assert len(bad) == 1 and bad[0].startswith(f"{name}: settling_time_s regressed")
    # a wider tolerance (0.07 s > 0.0667 s) lets it pass
    assert not ck.failures(ck.check(path, tolerance_s=0.07, measurements=measured))
    # the command: exit 1, naming scenario and metric (this one scenario only re-runs)
    rc = main(["check", "--baseline", str(path), "--scenarios", name])
    out = capsys.readouterr().out
    assert rc == 1
    assert re.search(rf"REGRESSION {name}: settling_time_s regressed: measured 0\.1\b", out)
    assert "FAIL" in out


def _edited(tmp_path, edit):
    """The committed baseline with ``edit(data)`` applied to its parsed TOML."""
    import tomllib

    import tomli_w

    data = tomllib.loads(ck.default_baseline_path().read_text(encoding="utf-8"))
    edit(data)
    path = tmp_path / "edited.toml"
    path.write_text(tomli_w.dumps(data), encoding="utf-8")
    _with_curves(path)
    return path


def test_foreign_baseline_is_refused(tmp_path, capsys):
    path = _tampered(tmp_path, '"optics.objective=20X"', '"optics.objective=100X"')
    with pytest.raises(InputError, match=r"scenario 'paper_20x' was written for overrides \['optics.objective=100X'\]"):
        ck.check(path, names=["paper_20x"])

    def other_l(data):  # a baseline written when the default l was 0.05
        rec = data["scenarios"]["paper_500x"]
        rec["scenario_sha256"] = "0" * 64
        rec["resolved"]["controller"]["l"] = 0.05
    path = _edited(tmp_path, other_l)
    with pytest.raises(InputError, match=r"scenario 'paper_500x' resolves differently .*controller.l: 0.05 -> 0.02"):
        ck.check(path, names=["paper_500x"])
    assert main(["check", "--baseline", str(path), "--scenarios", "paper_500x"]) == 2
    assert "paper_500x" in capsys.readouterr().err

    def no_resolved(data):  # hash only, and it differs
        rec = data["scenarios"]["paper_500x"]
        rec["scenario_sha256"] = "0" * 64
        del rec["resolved"]
    with pytest.raises(InputError, match=r"scenario 'paper_500x' resolves differently .*sha256"):
        ck.check(_edited(tmp_path, no_resolved), names=["paper_500x"])


def test_keys_added_to_the_schema_since_are_accepted_with_a_note(tmp_path, measured):
    section = []

    def older_schema(data):  # written before the schema's last section existed
        rec = data["scenarios"]["paper_100x"]
        rec["scenario_sha256"] = "0" * 64
        section.append(list(rec["resolved"])[-1])
        del rec["resolved"][section[0]]
    notes = []
    rows = ck.check(_edited(tmp_path, older_schema), names=["paper_100x"], measurements=measured, notes=notes)
    assert not ck.failures(rows)
    assert len(notes) == 1 and notes[0].startswith("paper_100x: keys added since the baseline") and f"{section[0]}." in notes[0]


@pytest.mark.parametrize("old,new,message", [
    ("[scenarios.paper_100x.metrics]\n", "[scenarios.paper_100x.metrics]\nrise_time_ms = 3.0\n",
     "scenarios.paper_100x.metrics.rise_time_ms: unknown metric"),
    ("[scenarios.paper_200x", "[scenarios.paper_300x", "scenario 'paper_300x' is not a built-in scenario"),
    ("format = 2", "format = [", "not valid TOML"),
    ("[tolerances.overshoot_pct]\nvalue = 1.0", "[tolerances.overshoot_pct]\nvalue = -1.0",
     r"tolerances.overshoot_pct.value = -1.0: must be a finite number >= 0"),
])
def test_bad_baselines_are_user_errors(tmp_path, capsys, old, new, message):
    path = _tampered(tmp_path, old, new, count=-1)
    with pytest.raises(InputError, match=message):
        ck.verify_scenarios(b := ck.load_baseline(path), b.scenarios)
    assert main(["check", "--baseline", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("microservo: error:") and "Traceback" not in err


def test_missing_baseline_and_unknown_scenario_exit_2(tmp_path, capsys):
    assert main(["check", "--baseline", str(tmp_path / "none.toml")]) == 2
    assert "file not found" in capsys.readouterr().err
    assert main(["check", "--scenarios", "paper_50x"]) == 2
    assert "paper_50x" in capsys.readouterr().err
    with pytest.raises(InputError, match="'nope'"):
        ck.scenario_of("nope")


def test_update_round_trip(tmp_path, measured):
    path = tmp_path / "b.toml"
    ck.write_baseline(path, measured, {"settling_time_s": 0.05}, {"settling_time_s": "test"})
    b = ck.load_baseline(path)
    assert b.tolerances["settling_time_s"] == 0.05 and b.reasons["settling_time_s"] == "test"
    assert b.reasons["overshoot_pct"].startswith("%-points")  # defaults keep their reasons
    for name, m in measured.items():
        assert b.scenarios[name]["metrics"] == pytest.approx(m.metrics, nan_ok=True)
        assert b.scenarios[name]["overrides"] == list(ck.BUILTIN_SCENARIOS[name])
    assert not ck.failures(ck.check(path, measurements=measured))
    assert not list(tmp_path.glob(".b.toml.*"))  # atomic: no temp file left behind
