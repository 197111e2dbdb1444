"""The results table: columns, +inf / NaN / JSON values round-trip, WAL journal, and a folder with results refused unless resumed or forced."""
import math
import sqlite3
import sys

import pytest

from microservo.cosim.batch import spec
from microservo.cosim.batch.executor import open_pool
from microservo.cosim.batch.results import RESULTS_FILE, Results
from microservo.cosim.batch.sweep import open_results
from microservo.errors import InputError, SetupError


def _sweep(tmp_path, name="s.toml", repeats=2):
    f = tmp_path / name
    f.write_text(f"""
[run]
duration_s = 0.1
[sweep]
repeats = {repeats}
[sweep.grid]
"optics.objective" = ["20X", "100X"]
"controller.q" = [75, [75, 75, 75, 75, 75, 75, 75, 75, 75, 75]]
""")
    return spec.load(f)


def test_rows_round_trip_with_inf_nan_and_json_values(tmp_path):
    sw = _sweep(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    db = open_results(out, sw, resume=False, force=False)
    assert sw.json_columns == ["controller.q"]
    t = sw.runs[2]
    row = {"id": t.id, "point": t.point, "sample": t.sample, "repeat": t.repeat, **t.params, "seed": t.seed,
           "status": "ok", "settling_time_s": math.inf, "rise_time_s": math.nan, "overshoot_pct": 80.5,
           "steady_state_error_um": 0.25, "final_error_px": 1.5, "wall_s": 0.1, "error": None}
    db.insert(row)
    got = db.rows()
    assert len(got) == 1 and got[0]["controller.q"] == [75] * 10 and got[0]["optics.objective"] == "20X"
    assert got[0]["settling_time_s"] == math.inf and math.isnan(got[0]["rise_time_s"])
    assert db.completed_ids() == {t.id}
    db.close()
    con = sqlite3.connect(out / RESULTS_FILE)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    cols = [r[1] for r in con.execute("PRAGMA table_info(runs)")]
    assert cols == ["id", "point", "sample", "repeat", "optics.objective", "controller.q", "seed", "status",
                    "settling_time_s", "rise_time_s", "overshoot_pct", "steady_state_error_um", "final_error_px",
                    "wall_s", "error"]
    # a plain SQL reader sees the values: the swept key as its column, JSON text for a list
    assert con.execute('SELECT "controller.q", rise_time_s FROM runs').fetchone() == ("[" + ", ".join(["75"] * 10) + "]",
                                                                                      None)
    meta = dict(con.execute("SELECT key, value FROM meta"))
    assert {"sweep_file", "sweep_text", "base_scenario", "parameter_columns", "version"} <= set(meta)


def test_a_folder_with_results_is_refused_unless_resumed_or_forced(tmp_path):
    sw = _sweep(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    db = open_results(out, sw, resume=False, force=False)
    t = sw.runs[0]
    db.insert({"id": t.id, "point": 0, "sample": 0, "repeat": 0, **t.params, "seed": 1, "status": "ok"})
    db.close()
    with pytest.raises(InputError, match=r"holds the results of a sweep \(1 of 8 runs\); --resume finishes it, "
                                         r"--force deletes them"):
        open_results(out, sw, resume=False, force=False)
    with open_results(out, sw, resume=True, force=False) as db:
        assert db.completed_ids() == {t.id}
    # another sweep (more repeats: other runs) cannot resume these results
    with pytest.raises(InputError, match="holds a different sweep"):
        open_results(out, _sweep(tmp_path, "t.toml", repeats=3), resume=True, force=False)
    with pytest.raises(InputError, match="choose one"):
        open_results(out, sw, resume=True, force=True)
    with open_results(out, sw, resume=False, force=True) as db:
        assert db.count() == 0
    # resuming where nothing ran yet starts the sweep
    (tmp_path / "fresh").mkdir()
    with open_results(tmp_path / "fresh", sw, resume=True, force=False) as db:
        assert db.count() == 0
    with Results.open(out / RESULTS_FILE) as db:
        assert db.meta()["total_runs"] == 8 and db.meta()["fingerprint"] == sw.fingerprint()


def test_without_dask_a_scheduler_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "dask", None)  # import dask now fails, as where it is not installed
    with pytest.raises(SetupError, match=r"pip install 'microservo\[dask\]'"):
        with open_pool("local", 2):
            pass
    with pytest.raises(InputError, match="--workers 2: a cluster at tcp://host:8786 has the workers it has"):
        with open_pool("tcp://host:8786", 2):
            pass
