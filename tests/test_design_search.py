"""`microservo design` (analysis/search.py, analysis/cli/design.py): the search on the linear model, its
confirmation through the sweep engine, the files it writes."""
import json

import numpy as np
import pytest

from microservo.analysis import search
from microservo.analysis.design import design_from_scenario
from microservo.analysis.design_stage import stage_for
from microservo.cosim import scenario as sc_mod


@pytest.mark.slow
def test_constraints_filter_and_rank():
    d = design_from_scenario(sc_mod.load(None))
    stage = stage_for(d)
    q = np.geomspace(1.0, 1e4, 9)
    res = search.search_objective(d, stage, search.Constraints(), q)
    best = res["best"]
    assert best["meets"] and best["overshoot_pct"] <= 5.0 and best["disk_margin"] >= 0.5
    assert all(best["settling_time_s"] <= r["settling_time_s"] for r in res["rows"] if r["meets"])
    # ties on the frame grid go to the larger disk margin
    assert all(best["disk_margin"] >= r["disk_margin"] for r in res["rows"]
               if r["meets"] and r["settling_time_s"] == best["settling_time_s"])
    # a tight overshoot limit keeps the gentler gains only
    gentle = search.search_objective(d, stage, search.Constraints(max_overshoot_pct=0.5), q)
    assert all(r["overshoot_pct"] <= 0.5 for r in gentle["rows"] if r["meets"])
    assert any("overshoot" in (r["why"] or "") for r in gentle["rows"])
    # a wide calibration-error box (scale 0.5..2, +-60 deg) and half a frame of extra delay: only slow gains survive
    box = search.search_objective(d, stage, search.Constraints(scale_box=(0.5, 2.0), rotation_deg=60.0), q)
    assert box["best"]["q_per_px2"] < 10.0
    assert all("calibration-error box" in r["why"] for r in box["rows"] if r["q_per_px2"] >= 10.0)
    strict = search.search_objective(d, stage, search.Constraints(min_disk_margin=1.99), q)
    assert strict["best"] is None


def test_bad_constraints_are_input_errors():
    with pytest.raises(search.InputError, match="scale-box"):
        search.Constraints(scale_box=(1.2, 2.0)).check()


@pytest.mark.slow
def test_cli_search_confirms_and_writes_a_runnable_scenario(tmp_path, capsys):
    from microservo.analysis.cli import main

    out = tmp_path / "d"
    code = main(["design", "--objectives", "100X", "--q-range", "10:1000:5", "--top", "1", "--seeds", "1",
                 "--workers", "1", "--out", str(out)])
    assert code == 0
    rec = json.loads((out / "designs.json").read_text())
    res = rec["objectives"]["100X"]
    chosen = res["chosen"]
    assert chosen["ok_fraction"] == 1.0 and chosen["runs"] == 1
    assert res["table1_cosim"]["q"] == 75.0  # Table 1's hand-tuned Q co-simulated beside it
    sc = sc_mod.load(out / "design_100X.toml")
    assert sc.controller.q == pytest.approx(chosen["q"]) and sc.optics.objective == "100X"
    assert (out / "design_search.png").is_file() and "Q Table 1" in capsys.readouterr().out


@pytest.mark.slow
def test_design_on_a_dask_local_cluster_is_the_design_of_one_process(tmp_path):
    from microservo.analysis.cli import main

    args = ["design", "--objectives", "100X", "--q-range", "10:1000:5", "--top", "2", "--seeds", "2"]
    assert main(args + ["--workers", "1", "--out", str(tmp_path / "one")]) == 0
    assert main(args + ["--scheduler", "local", "--workers", "2", "--out", str(tmp_path / "dask")]) == 0
    one, dask = (json.loads((tmp_path / d / "designs.json").read_text()) for d in ("one", "dask"))
    assert one["objectives"]["100X"]["chosen"]["runs"] == 2
    assert dask == one
    assert (tmp_path / "dask" / "design_100X.toml").read_text() == (tmp_path / "one" / "design_100X.toml").read_text()
