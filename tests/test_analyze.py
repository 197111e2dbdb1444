"""The design's figures, sweeps and preflight (microservo.analysis.design, prediction, design_sweep, preflight_check)
and the `microservo analyze` command."""
import json
import math

import numpy as np
import pytest

from microservo.analysis.design import DesignInputs, design_from_scenario
from microservo.analysis.design_stage import stage_for, stage_model_kind
from microservo.analysis.design_sweep import pole_locus, sweep
from microservo.analysis.prediction import figures
from microservo.analysis.preflight_check import preflight
from microservo.analysis.tables import format_table
from microservo.cosim.paper_table import OBJECTIVES, TABLE1_Q
from microservo.errors import InputError

T = 1.0 / 30.0
PITCH_M = 87.5e-6  # effective sensor pitch implied by Table 1 (design.md)
MAG = {"20X": 20.0, "100X": 100.0, "200X": 200.0, "500X": 500.0}


L_STAGE = 1e8  # px^2 s^2/m^2, the stage-space weight of design.STAGE_SPACE_L


def ideal(objective, **kw):
    """Ideal-integrator design with a stage-space L (the closed forms below are in those units)."""
    kw.setdefault("l", L_STAGE)
    kw.setdefault("l_space", "stage")
    return DesignInputs(objective=objective, stage_dynamics=False, **kw)


def pole(objective, q, l, n_features=1):
    """Closed form for pure translation: p = L / (T^2 M J^2 Q + L), J = m / s (px/m)."""
    j = MAG[objective] / PITCH_M
    return l / (T**2 * n_features * j**2 * q + l)


@pytest.mark.parametrize("objective", OBJECTIVES)
def test_ideal_figures_match_closed_forms(objective):
    f = figures(ideal(objective))
    p = pole(objective, TABLE1_Q[objective], L_STAGE)
    g = 1 - p  # loop gain of g/(z - 1) per axis
    poles = np.array(f["poles"])
    # a 2x2 eig and the optics' m/s: rounding only
    np.testing.assert_allclose(poles[:, 0], [p, p], rtol=1e-6, atol=1e-12)
    assert f["stable"] and np.array(f["ideal_poles"])[:, 0] == pytest.approx([p, p], rel=1e-6)
    # x(k) = 1 - p^k: in the 2 % band from the first frame on (p < 0.02 at every objective with L = 1e8)
    assert f["settling_time_s"] == pytest.approx(T, rel=1e-9)
    assert f["overshoot_pct"] == pytest.approx(0.0, abs=1e-9)
    # margins of g/(z - 1): GM 2/g, PM 90 - asin(g/2) deg; frequency search to ~1e-3 deg
    assert f["gain_margin_db"] == pytest.approx(20 * math.log10(2 / g), abs=1e-6)
    assert f["phase_margin_deg"] == pytest.approx(90 - math.degrees(math.asin(g / 2)), abs=1e-3)
    assert f["max_stable_latency_frames"] == 1
    assert f["min_damping"] == pytest.approx(1.0)  # positive real poles: critically damped per mode


def test_default_poles_per_objective():
    # the numbers the docs quote for L = 1e8 (design module docstring)
    got = {o: figures(ideal(o))["ideal_poles"][0][0] for o in OBJECTIVES}
    assert got["20X"] == pytest.approx(1.88e-2, rel=1e-2)
    assert got["100X"] == pytest.approx(9.18e-4, rel=1e-2)
    assert got["200X"] == pytest.approx(1.72e-4, rel=1e-2)
    assert got["500X"] == pytest.approx(3.67e-5, rel=1e-2)


@pytest.mark.parametrize("objective", OBJECTIVES)
@pytest.mark.parametrize("features", [None, ((100.0, 100.0), (500.0, 140.0), (320.0, 400.0))])
def test_image_space_weight_gives_one_pole_everywhere(objective, features):
    # L = l J^T J: p = l / (T^2 q + l) whatever the magnification and feature count (microservo.controllers.law)
    d = DesignInputs(objective=objective, stage_dynamics=False, features_px=features)
    assert d.l_space == "image" and d.l == pytest.approx(0.02)  # the scenario's default
    f = figures(d)
    q = TABLE1_Q[objective]
    p = 0.02 / (T**2 * q + 0.02)
    np.testing.assert_allclose(np.array(f["poles"])[:, 0], [p, p], rtol=1e-9)  # rounding only
    # 2 % band: p^k <= 0.02 first at k = ceil(log 0.02 / log p) frames (3 frames = 0.1 s for p < 0.27)
    assert f["settling_time_s"] == pytest.approx(math.ceil(math.log(0.02) / math.log(p)) * T, rel=1e-9)
    assert f["settling_time_s"] == pytest.approx(0.1, rel=1e-9)


def test_one_frame_latency_nearly_undamped():
    f = figures(ideal("500X", latency_frames=1))
    g = 1 - pole("500X", 75.0, L_STAGE)
    assert f["stable"]
    assert f["spectral_radius"] == pytest.approx(math.sqrt(g), rel=1e-9)  # z^2 - z + g = 0
    assert f["settling_time_s"] is None  # does not settle within the horizon
    assert f["gain_margin_db"] == pytest.approx(20 * math.log10(1 / g), abs=1e-6)  # |z| = 1 at gain 1/g


def test_five_features_stiffen_the_loop():
    feats = tuple((100.0 + 80 * i, 120.0 + 40 * i) for i in range(5))
    f = figures(ideal("20X", features_px=feats))
    p = pole("20X", 90.0, L_STAGE, n_features=5)
    np.testing.assert_allclose(np.array(f["poles"])[:, 0], [p, p], rtol=1e-6)  # rounding only


def test_preflight():
    assert preflight(ideal("100X")) == []
    problems = preflight(ideal("100X", latency_frames=2))
    assert any("unstable" in s for s in problems)
    problems = preflight(ideal("100X", latency_frames=1))
    assert problems and all("margin" in s for s in problems)


def test_preflight_takes_a_scenario():
    from microservo.cosim import scenario

    # what `microservo run` calls (microservo.analysis.cli.run.PREFLIGHT): the scenario's design with the stage model
    assert preflight(scenario.load(None)) == []
    problems = preflight(scenario.load(None, ["controller.latency_frames=2"]))
    assert any("unstable" in s for s in problems)


def test_sweep_flags_unstable_and_tabulates():
    rows = sweep(ideal("20X"), objectives=["20X", "500X"], q_values=[0.0, 1.0, 90.0])
    assert len(rows) == 6
    assert [r["stable"] for r in rows] == [False, True, True, False, True, True]  # Q = 0: K = 0, pole at 1
    table = format_table(rows)
    assert table.count("NO (unstable)") == 2


def test_pole_locus_moves_to_origin_as_Q_grows():
    qs = np.logspace(-2, 3, 11)
    loc = pole_locus(ideal("20X"), "20X", qs)
    want = [pole("20X", q, L_STAGE) for q in qs]
    np.testing.assert_allclose(loc[:, 0].real, want, rtol=1e-6)  # closed form, rounding only


def test_unknown_objective_and_non_pd_L():
    with pytest.raises(InputError, match="objective = '50X'"):
        figures(ideal("50X"))


    with pytest.raises(InputError, match="L"):
        figures(ideal("20X", l=np.array([[1.0, 2.0], [2.0, 1.0]])))


# ---- the command -------------------------------------------------------------------------

def run_cli(argv):
    from microservo.analysis.cli import main

    return main(argv)


@pytest.mark.slow
def test_cli_writes_files(tmp_path, capsys):
    rc = run_cli(["analyze", "--out", str(tmp_path), "--ideal-stage", "--q-range", "0.1:100:5",
                  "--set", "controller.l=0.05"])
    assert rc == 0
    data = json.loads((tmp_path / "analysis.json").read_text())
    assert list(data["objectives"]) == list(OBJECTIVES)
    for rec in data["objectives"].values():
        for key in ("poles", "stable", "damping", "settling_time_s", "overshoot_pct", "gain_margin_db",
                    "phase_margin_deg", "max_stable_latency_frames"):
            assert key in rec
    assert data["objectives"]["20X"]["poles"][0][0] == pytest.approx(0.05 / (T**2 * 90 + 0.05), rel=1e-9)
    assert len(data["pole_map"]["poles"]["500X"]) == 5
    for png in ("pole_map.png", "step_response.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = capsys.readouterr().out
    assert "500X" in out and "GM dB" in out


def test_cli_objectives_subset_and_unstable_exit(tmp_path, capsys):
    rc = run_cli(["analyze", "--out", str(tmp_path), "--ideal-stage", "--objectives", "100X",
                  "--set", "controller.latency_frames=2", "--q-range", "1:10:2"])
    assert rc == 1
    data = json.loads((tmp_path / "analysis.json").read_text())
    assert list(data["objectives"]) == ["100X"] and data["objectives"]["100X"]["stable"] is False
    assert "NO (unstable)" in capsys.readouterr().out


@pytest.mark.parametrize("argv,needle", [
    (["--objectives", "20X,50X"], "50X"),
    (["--set", "controller.l=[1.0, -2.0]"], "controller.l"),
    (["--set", "controller.l=[[1.0, 2.0], [2.0, 1.0]]"], "l"),
    (["--set", "controller.l=-1"], "controller.l"),
    (["--q-range", "5:1:3"], "--q-range"),
])
def test_cli_user_errors(tmp_path, capsys, argv, needle):
    rc = run_cli(["analyze", "--out", str(tmp_path), "--ideal-stage"] + argv)
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("microservo: error:") and needle in err and "Traceback" not in err


def test_stage_model_keeps_the_paper_settling(tmp_path):
    # with the FMU's PID loop (one-tick delayed hold) the default design still settles in 0.1 s
    # (3 frames) or less at every objective: the stage adds only ~1 tick (0.45 ms) of lag
    from microservo.cosim import scenario

    for name in OBJECTIVES:
        f = figures(design_from_scenario(scenario.load(None), name))
        assert f["stable"] and f["stage_model"].startswith("stage PID")
        assert f["settling_time_s"] <= 0.1 + 1e-9
        assert f["overshoot_pct"] < 0.1  # the delay pairs the pole with a fast complex one: ~0 overshoot


def test_cli_sweep(tmp_path, capsys):
    rc = run_cli(["analyze", "--out", str(tmp_path), "--ideal-stage", "--objectives", "20X", "--q-range", "1:10:2",
                  "--sweep", "--sweep-q-factors", "0.5,1", "--sweep-l", "0.02"])
    assert rc == 0
    rows = json.loads((tmp_path / "sweep.json").read_text())["rows"]
    assert [r["q_per_px2"] for r in rows] == [45.0, 90.0]
    # image-space weight: p = l/(T^2 q + l) exactly (ideal stage, no latency)
    assert rows[0]["spectral_radius"] == pytest.approx(0.02 / (T**2 * 45 + 0.02), rel=1e-9)


# ---- the stage model: physical or identified ----------------------------------------------

def test_the_default_stage_model_is_the_physical_one():
    from microservo.analysis import stage_model
    from microservo.cosim import scenario

    d = design_from_scenario(scenario.load(None), "100X")
    assert stage_model_kind(d) == "physical"
    st = stage_for(d)
    assert st.kind == "physical" and st.identification is None
    for got, want in zip(st, stage_model.discrete_stage_models(T, ("x", "y"))):  # today's model, bit for bit
        np.testing.assert_array_equal(got.A, want.A)
        np.testing.assert_array_equal(got.B, want.B)


@pytest.mark.slow
def test_identified_once_for_every_objective_and_recorded(tmp_path, capsys):
    from microservo.cosim import scenario

    sc = scenario.load(None)
    first = stage_for(design_from_scenario(sc, "20X", stage_model="identified"))
    again = stage_for(design_from_scenario(sc, "500X", stage_model="identified"))
    assert first.identification is again.identification  # the in-memory cache: one identification
    other = stage_for(design_from_scenario(scenario.load(None, ["stage.params={\"x.mass\" = 12.0}"]),
                                                 stage_model="identified"))
    assert other.identification is not first.identification  # other parameters, another identification
    rc = run_cli(["analyze", "--out", str(tmp_path), "--stage-model", "identified", "--objectives", "100X,500X",
                  "--q-range", "1:10:2"])
    assert rc == 0
    data = json.loads((tmp_path / "analysis.json").read_text())
    stage = data["stage"]
    assert stage["kind"] == "identified" and stage["command"] == "velocity" and stage["T_s"] == pytest.approx(T)
    for axis in ("x", "y"):
        a = stage["axes"][axis]
        assert a["orders"] == {"na": 0, "nb": 2, "nk": 1} and a["seeds"] == {"estimation": 1, "validation": 2}
        assert a["nrmse"]["validation"]["position"] > 0.999 and a["nrmse"]["estimation"]["increment"] > 0.95
    assert data["objectives"]["100X"]["stage_model"].startswith("identified")
    assert (tmp_path / "stage_fit.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "orders na=0 nb=2 nk=1" in capsys.readouterr().out


def test_own_fmu_is_identified_and_cannot_take_the_physical_model(tmp_path):
    import shutil

    from microservo.cosim import scenario
    from microservo.fmus.build import fmu_path

    shutil.copy(fmu_path(), tmp_path / "mine.fmu")
    (tmp_path / "s.toml").write_text('[stage]\nfmu = "mine.fmu"\ninputs = { x = "x.v_cmd", y = "y.v_cmd" }\n'
                                     'outputs = { x = "x.x_true", y = "y.x_true" }\n')
    d = design_from_scenario(scenario.load(tmp_path / "s.toml"))
    assert stage_model_kind(d) == "identified"
    with pytest.raises(InputError, match="stage.fmu = 'mine.fmu'"):
        stage_model_kind(d.replace(stage_model="physical"))
    with pytest.raises(InputError, match="stage model 'fitted'"):
        stage_model_kind(d.replace(stage_model="fitted"))
    pos = design_from_scenario(scenario.load(None, ["stage.command=position"]))
    assert stage_model_kind(pos) == "identified"  # the physical model is of the velocity mode


def test_cli_prints_and_writes_the_robust_margins(tmp_path, capsys):
    import json

    from microservo.analysis.cli import main

    assert main(["analyze", "--objectives", "100X", "--q-range", "1:100:3", "--out", str(tmp_path / "a")]) == 0
    text = capsys.readouterr().out
    assert "robust margins" in text and "max rot. err deg" in text
    rob = json.loads((tmp_path / "a" / "robust.json").read_text())["objectives"]["100X"]
    f = rob["figures"]
    assert rob["margins"]["max_rotation_deg"] == pytest.approx(f["phase_margin_deg"], abs=0.05)
    assert rob["margins"]["flips"]["horizontal"]["stable"] is False
    assert 0 < f["disk_margin"] < 2
