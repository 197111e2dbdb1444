"""microservo report: one self-contained HTML file, its PNGs and report.json (quick mode)."""
import base64
import json
import math
import re

import pytest

from microservo.analysis import report as rp
from microservo.analysis.cli import main


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    assert main(["report", "--out", str(out), "--quick"]) == 0
    return out


@pytest.mark.slow
def test_html_is_self_contained(quick):
    page = (quick / "report.html").read_text(encoding="utf-8")
    # opens offline: no external reference of any kind
    assert not re.search(r"https?://|<link|<script|url\(", page)
    srcs = re.findall(r'<img [^>]*src="([^"]+)"', page)
    pngs = sorted(p.name for p in quick.glob("*.png"))
    # figure 5, comparison, pole map, steps, stage fit, latency, sweep, calibration maps, fractional latency,
    # jitter, thermal
    assert len(srcs) == len(pngs) == 11
    for s in srcs:
        assert s.startswith("data:image/png;base64,")
        assert base64.b64decode(s.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    for title in ("Table 1", "Prediction vs co-simulation", "pole", "identified", "Latency", "Robustness", "Thermal",
                  "Depth from defocus"):
        assert title.lower() in page.lower()


@pytest.mark.slow
def test_json_holds_every_section_and_the_numbers_agree(quick):
    r = json.loads((quick / "report.json").read_text())
    assert r["quick"] and r["repeats"] == 1 and r["seeds"] == [1]
    recs = {x["objective"]: x for x in r["table1"]["records"]}
    assert list(recs) == ["20X", "100X", "200X", "500X"]
    assert recs["20X"]["paper"]["step_um"] == 218.75 and recs["500X"]["paper"]["repeatability_um"] == 0.35
    # the Table 1 run (seed 1) and the comparison's co-simulation (seed 1) are the same run: same numbers
    for c in r["prediction_vs_cosimulation"]["comparisons"]:
        assert c["cosim"]["settling_time_s"] == recs[c["objective"]]["settling_time_s"]
        assert c["settling_agrees"]  # within one vision period
    # design figures: l/(T^2 q + l) with the stage model, stable, one frame of latency at most
    for f in r["design"]["objectives"].values():
        assert f["stable"] and f["max_stable_latency_frames"] == 1
    assert r["design"]["stage"]["kind"] == "physical"  # what the design figures use for the built-in stage
    # the built-in stage identified beside its physical model: 1 mm/s held 10 frames within 0.15 um,
    # the same settling frame at 100X and 500X (20X and 200X sit on the band's edge, within 0.1 px)
    fit = r["stage_fit"]
    assert fit["figure"] == "stage_fit.png" and fit["held_command"] == {"v_m_s": 1e-3, "frames": 10}
    for a in fit["axes"].values():
        assert a["orders"] == {"na": 0, "nb": 2, "nk": 1} and a["held_step_max_diff_um"] < 0.15
        assert a["nrmse"]["validation"]["position"] > 0.999
    for obj, v in fit["objectives"].items():
        assert v["step_max_diff_px"] < 0.1
        if obj in ("100X", "500X"):
            assert v["settling_time_s"]["physical"] == v["settling_time_s"]["identified"]
    lat = {(x["objective"], x["latency_frames"]): x for x in r["latency"]["predicted"]}
    assert lat[("100X", 0)]["stable"] and lat[("100X", 1)]["stable"] and not lat[("100X", 2)]["stable"]
    assert any(c["parted"] for c in r["latency"]["sweep"])
    # thermal: 10 s shortened hold; encoder-only drift is the closed form alpha L dT(1 - e^-t/tau),
    # hypot over x and y (L = 0.15 m); 1e-4 relative: x stays within microns of 0 in alpha (L + x)
    th = r["thermal"]
    assert th["duration_s"] == 10.0
    drift = 1.15e-5 * 0.15 * 2.0 * (1 - math.exp(-10 / 20)) * math.sqrt(2) * 1e6
    assert th["summary"]["encoder_only_drift_um"] == pytest.approx(drift, rel=1e-4)
    assert th["summary"]["visual_servo_max_error_px"] < th["summary"]["encoder_only_drift_px"] / 5
    d = r["depth_from_defocus"]
    assert not d["included"] and d["skipped_quick"]


@pytest.mark.slow
def test_dfd_section_embeds_figure6_and_its_numbers(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def fake_dfd(out_dir, repeats, progress=False):  # stands in for the ~25 s experiment
        assert repeats >= 2  # a repeatability needs two seeds
        out_dir.mkdir(parents=True, exist_ok=True)
        fig, ax = plt.subplots()
        ax.plot([0, 1])
        fig.savefig(out_dir / "figure6_depth.png")
        plt.close(fig)
        return {"repeatability_um": 7.5, "frames": 30}

    monkeypatch.setattr(rp, "dfd_experiment", fake_dfd)
    data, body = rp.dfd_section(tmp_path, progress=False)
    assert data["included"] and data["result"]["repeatability_um"] == 7.5
    assert data["figures"] == ["dfd/figure6_depth.png"]
    assert "data:image/png;base64," in body and "7.5" in body


def test_bad_repeats_is_a_user_error(tmp_path, capsys):
    assert main(["report", "--out", str(tmp_path), "--repeats", "0"]) == 2
    assert "--repeats 0" in capsys.readouterr().err


@pytest.mark.slow
def test_json_holds_the_robustness_numbers(quick):
    rob = json.loads((quick / "report.json").read_text())["robustness"]
    m, f = rob["margins"]["100X"], rob["figures"]["100X"]
    assert m["max_rotation_deg"] == pytest.approx(f["phase_margin_deg"], abs=0.05)
    maps = rob["maps"]["100X"]
    assert [x["extra_delay_frames"] for x in maps] == [0.0, 0.5, 1.0]
    # the nominal point is stable, and the stable region shrinks as the delay grows
    counts = [sum(map(sum, x["stable"])) for x in maps]
    assert counts[0] > counts[1] > counts[2] > 0
    mc = rob["jitter"]["monte_carlo"]["100X"]
    assert mc["settled_fraction"] == 1.0 and len(rob["jitter"]["cosim_settling_s"]["100X"]) == 2
    assert rob["design_search"] == {"included": False, "skipped_quick": True}


@pytest.mark.slow
def test_report_numbers_do_not_depend_on_the_workers(tmp_path, monkeypatch):
    """Table 1's runs on a pool of two processes give report.json byte for byte as one process does, and
    Figure 6 is handed the same pool (its stacks' numbers on a pool: test_paper). The other sections, which
    run in the report's own process either way, are stubbed out, and so is Figure 6 (about 10 s a stack)."""
    from microservo.cosim.batch.executor import open_pool

    for name in ("design_section", "stage_fit_section", "latency_section", "robustness_section", "thermal_section"):
        monkeypatch.setattr(rp, name, lambda out, *a, _n=name, **k: ({"stub": _n}, f"<p>{_n}</p>"))
    monkeypatch.setattr(rp, "compare_section", lambda out, *a, **k: ({"stub": "compare"}, "<p>compare</p>", []))
    handed = []

    def fake_dfd(out_dir, repeats, progress=False, executor=None):
        handed.append((repeats, executor))
        return {"repeatability_um": 0.25, "repeats": repeats}

    class FakeJob:  # what the report makes with a pool: the stacks queued before Table 1's runs
        def __init__(self, out_dir, repeats, executor=None):
            self.out_dir, self.repeats, self.executor = out_dir, repeats, executor

        def result(self, progress=False):
            return fake_dfd(self.out_dir, self.repeats, progress, self.executor)

    monkeypatch.setattr(rp, "dfd_experiment", fake_dfd)
    monkeypatch.setattr(rp, "Figure6Job", FakeJob)
    one = rp.build_report(tmp_path / "one", repeats=1)
    with open_pool(workers=2) as pool:
        two = rp.build_report(tmp_path / "two", repeats=1, executor=pool.executor)
    assert handed == [(2, None), (2, pool.executor)]
    assert (tmp_path / "one" / "report.json").read_bytes() == (tmp_path / "two" / "report.json").read_bytes()
    assert two["depth_from_defocus"]["result"] == {"repeatability_um": 0.25, "repeats": 2}
    assert [r["objective"] for r in two["table1"]["records"]] == ["20X", "100X", "200X", "500X"]
    assert one["table1"]["records"][0]["settling_time_s"] > 0
    for rel in ("runs/500X/seed1/summary.json", "runs/20X/seed1/vision.csv"):
        assert (tmp_path / "one" / rel).read_bytes() == (tmp_path / "two" / rel).read_bytes()


@pytest.mark.parametrize("argv, named", [(["--workers", "0"], "--workers 0"), (["--repeats", "0"], "--repeats 0")])
def test_report_refuses_bad_workers_before_anything_runs(tmp_path, capsys, argv, named):
    assert main(["report", "--out", str(tmp_path / "r"), *argv]) == 2
    assert named in capsys.readouterr().err and not (tmp_path / "r").exists()
