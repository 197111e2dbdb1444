"""Sweeps of tasks: rows carry the task's metrics (its time, the placement's errors, each phase's time), equal to the
runs made alone; criteria on them judge as the numbers say; an unknown metric is named with the allowed ones; a step
sweep's table keeps its own columns."""
import json
import math
import shutil
import sqlite3
import tomllib
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import tomli_w

from microservo.analysis.cli import main
from microservo.analysis.report import sweep_section
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.batch import accept, columns, spec
from microservo.cosim.batch.results import RESULTS_FILE, Results
from microservo.cosim.batch.sweep import run_sweep, sweep_meta
from microservo.cosim.batch.worker import run_task
from microservo.cosim.output.task_files import run_task_and_write, task_summary
from microservo.errors import ScenarioError

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
EXAMPLE = EXAMPLES / "sweep_assembly.toml"
FINE = [{"kind": "acquire"}, {"kind": "servo", "name": "fine"}, {"kind": "release", "name": "release",
                                                                   "retract_um": 10.0},
        {"kind": "verify", "name": "verify", "tolerance_um": 0.3}]
FINE_COLUMNS = ("task_time_s", "placement_error_um", "placement_height_error_um", "phase_acquire0_time_s",
                "phase_fine_time_s", "phase_release_time_s", "phase_verify_time_s")


def fine_sweep(table: dict, **sections) -> dict:
    """The example's rig at 500X with the fine placement of tests/test_task.py and ``table`` as [sweep]."""
    data = tomllib.loads(EXAMPLE.read_text())
    data.update(optics={"objective": "500X"}, task=FINE, sweep=table)
    data["part"]["start_um"] = [18.0, -12.0, 0.0]
    data.pop("features")
    for key, value in sections.items():
        sec, _, name = key.partition("__")
        data.setdefault(sec, {})[name] = value
    return data


def load(data: dict) -> spec.Sweep:
    return spec.from_dict(data, source="task sweep", base_dir=EXAMPLES)


def payload(t) -> dict:
    return {"id": t.id, "point": t.point, "sample": t.sample, "repeat": t.repeat, "seed": t.seed, "params": t.params,
            "scenario": t.scenario, "base_dir": t.base_dir, "plots": False, "out_dir": None}


def alone(t) -> dict:
    """The run's task metrics and status, made alone in this process."""
    sc = scenario_mod.from_dict(t.scenario, base_dir=t.base_dir)
    s = task_summary(run_task_and_write(sc, None))
    return {"status": s["status"], **columns.task_values(sc, s)}


def same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def test_a_task_sweeps_columns_are_its_metrics_and_each_phases_time():
    sw = load(fine_sweep({"grid": {"mechanics.adhesion_jump_um": [0.0, 0.5]}}))
    assert sw.metrics == FINE_COLUMNS
    meta = sweep_meta(sw)
    assert meta[columns.META_KEY] == list(FINE_COLUMNS)
    # every phase column parses as a criterion's metric
    for m in FINE_COLUMNS:
        assert isinstance(accept.parse_criterion(f"{m}.p95 <= 1", sw.metrics), accept.Criterion)


def test_an_unknown_metric_is_named_with_the_metrics_this_sweep_allows(tmp_path, capsys):
    with pytest.raises(ScenarioError) as exc:
        load(fine_sweep({"accept": ["phase_fin_time_s.p95 <= 0.2", "settling_time_s.max <= 1",
                                    "placement_error_um.max <= 0.5"]}))
    problems = exc.value.problems
    assert len(problems) == 2
    assert problems[0].startswith("sweep.accept[0] = 'phase_fin_time_s.p95 <= 0.2': unknown metric "
                                  "'phase_fin_time_s' in this task sweep (did you mean phase_fine_time_s?); allowed: "
                                  + ", ".join(FINE_COLUMNS) + ", status.ok_fraction")
    assert "'settling_time_s' in this task sweep (a step's metric: this sweep's base scenario is a task)" in problems[1]
    # the command says so in one line per problem, exit 2, before any run
    data = fine_sweep({"accept": ["phase_fin_time_s.p95 <= 0.2"]})
    data["manipulator"]["fmu"] = str(EXAMPLES / "manipulator_xyz")
    f = tmp_path / "bad.toml"
    f.write_text(tomli_w.dumps(data))
    assert main(["sweep", str(f), "--out", str(tmp_path / "out"), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert "sweep.accept[0] = 'phase_fin_time_s.p95 <= 0.2': unknown metric 'phase_fin_time_s'" in err
    assert "Traceback" not in err and not (tmp_path / "out" / RESULTS_FILE).exists()
    # a step sweep names its own metrics, and says where a task's metric comes from
    step = {"run": {"duration_s": 0.3}, "sweep": {"accept": ["placement_error_um.max <= 0.5"],
                                                  "grid": {"controller.latency_frames": [0, 1]}}}
    with pytest.raises(ScenarioError) as exc:
        spec.from_dict(step)
    assert exc.value.problems == [
        "sweep.accept[0] = 'placement_error_um.max <= 0.5': unknown metric 'placement_error_um' (a task's metric: "
        "this sweep's base scenario has no [[task]] phases); allowed: " + ", ".join(accept.METRICS)
        + ", status.ok_fraction"]


def test_a_step_sweeps_table_has_no_task_columns_and_a_table_without_the_key_opens_as_a_step_sweeps(tmp_path):
    step = spec.from_dict({"run": {"duration_s": 0.3}, "sweep": {"grid": {"controller.latency_frames": [0, 1]}}})
    assert step.metrics == accept.METRICS
    meta = sweep_meta(step)
    assert columns.META_KEY not in meta  # the step sweep's meta is what it always was
    with Results.create(tmp_path / "step.sqlite", meta) as db:
        assert db.metrics == accept.METRICS
        assert db.columns == ["id", "point", "sample", "repeat", "controller.latency_frames", "seed", "status",
                              *accept.METRICS, "wall_s", "error"]
    task = load(fine_sweep({"grid": {"mechanics.adhesion_jump_um": [0.0]}}))
    with Results.create(tmp_path / "task.sqlite", sweep_meta(task)) as db:
        assert db.columns == ["id", "point", "sample", "repeat", "mechanics.adhesion_jump_um", "seed", "status",
                              *FINE_COLUMNS, "wall_s", "error", "message"]
    with Results.open(tmp_path / "task.sqlite") as db:
        names = [r[1] for r in db._conn.execute("PRAGMA table_info(runs)")]
    assert not set(accept.METRICS) & set(names) and set(FINE_COLUMNS) <= set(names)


def test_the_turrets_tables_and_the_mechanics_are_sweep_keys():
    sw = load(fine_sweep({"grid": {"turret.parcentric_um": [{}, {"500X": [1.5, -1.0]}]},
                          "sample": {"method": "lhs", "count": 2, "seed": 3,
                                     "axes": {"mechanics.adhesion_jump_um": {"uniform": [0.1, 0.4]}}}}))
    assert sw.json_columns == ["turret.parcentric_um"]
    assert [t.scenario["turret"]["parcentric_um"] for t in sw.runs] == [{}, {}, {"500X": [1.5, -1.0]},
                                                                       {"500X": [1.5, -1.0]}]
    jumps = [t.scenario["mechanics"]["adhesion_jump_um"] for t in sw.runs]
    assert jumps[:2] == jumps[2:] and all(0.1 <= j <= 0.4 for j in jumps) and jumps[0] != jumps[1]
    with pytest.raises(ScenarioError) as exc:
        load(fine_sweep({"grid": {"turret.parcentric_um": [{"501X": [1.0, 0.0]}]}}))
    assert "sweep.grid.\"turret.parcentric_um\"[0] = {'501X': [1.0, 0.0]}: turret.parcentric_um" in str(exc.value)


def test_one_entry_of_a_turret_table_is_a_key_set_beside_the_bases_other_entries():
    sw = load(fine_sweep({"grid": {"turret.parcentric_um.500X": [[1.0, -0.5], [2.0, 0.0]]},
                          "sample": {"method": "sobol", "count": 2, "seed": 1,
                                     "axes": {"turret.parfocal_um.500X": {"uniform": [-2.0, 2.0]}}}},
                         turret__parcentric_um={"200X": [0.5, 0.5]}, turret__parfocal_um={"100X": 1.0}))
    assert [t.scenario["turret"]["parcentric_um"] for t in sw.runs[::2]] == [
        {"200X": [0.5, 0.5], "500X": [1.0, -0.5]}, {"200X": [0.5, 0.5], "500X": [2.0, 0.0]}]
    focal = [t.scenario["turret"]["parfocal_um"] for t in sw.runs]
    assert all(set(f) == {"100X", "500X"} and f["100X"] == 1.0 and -2.0 <= f["500X"] <= 2.0 for f in focal)
    assert focal[0] != focal[1] and [t.params["turret.parfocal_um.500X"] for t in sw.runs] == [f["500X"] for f in focal]
    # an entry that must be an offset pair is not sampled as a number: the scenario's check says so at the ends
    with pytest.raises(ScenarioError) as exc:
        load(fine_sweep({"sample": {"method": "lhs", "count": 2,
                                    "axes": {"turret.parcentric_um.500X": {"uniform": [0.0, 1.0]}}}}))
    assert ("sweep.sample.axes.\"turret.parcentric_um.500X\" = { uniform = [0, 1] }, at its end 0.0: "
            "turret.parcentric_um = {'500X': 0.0} [µm]: 500X: must be [x_um, y_um]") in str(exc.value)


def test_a_task_run_in_a_worker_is_the_run_made_alone_and_a_raising_one_is_an_error_row():
    sw = load(fine_sweep({"grid": {"mechanics.adhesion_jump_um": [0.6]}}, mechanics__adhesion_retract_um=5.0,
                         run__seed=3))
    t = sw.runs[0]
    row = run_task({**payload(t), "metrics": list(sw.metrics)})
    ref = alone(t)
    assert row["status"] == ref["status"] and row["error"] is None and row["seed"] == 3
    assert (row["message"] is None) == (row["status"] == "ok")
    assert all(same(row[m], ref[m]) for m in FINE_COLUMNS)
    assert 0.0 < row["placement_error_um"] < 1.0 and row["phase_fine_time_s"] > 0
    assert row["task_time_s"] == pytest.approx(sum(row[f"phase_{n}_time_s"] for n in ("acquire0", "fine", "release",
                                                                                         "verify")))
    bad = {**payload(t), "metrics": list(sw.metrics), "scenario": {**t.scenario, "optics": {"objective": "7X"}}}
    err = run_task(bad)
    assert err["status"] == "error" and "optics.objective" in err["error"]
    assert all(math.isnan(err[m]) for m in FINE_COLUMNS)


def _rows(point, place, fine, statuses):
    return [{"point": point, "status": s, "error": None, "task_time_s": 0.4, "placement_error_um": p,
             "placement_height_error_um": 0.01, "phase_fine_time_s": f} for p, f, s in zip(place, fine, statuses)]


def test_criteria_on_task_metrics_pass_and_fail_as_the_numbers_say():
    metrics = ("task_time_s", "placement_error_um", "placement_height_error_um", "phase_fine_time_s")
    crit = [accept.parse_criterion(c, metrics) for c in
            ("placement_error_um.max <= 0.5", "phase_fine_time_s.p95 <= 0.2", "status.ok_fraction >= 0.9")]
    fine = [0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.3]  # P95 at h = 8.55: 0.1 + 0.55 * 0.2 = 0.21
    v = accept.judge(0, _rows(0, [0.2] * 10, fine, ["ok"] * 10), crit, 10)
    assert v.values["phase_fine_time_s.p95 <= 0.2"] == pytest.approx(0.21)
    assert v.failed == ("phase_fine_time_s.p95 <= 0.2",)
    fine[-1] = 0.28  # 0.1 + 0.55 * 0.18 = 0.199
    v = accept.judge(0, _rows(0, [0.2] * 9 + [0.5], fine, ["ok"] * 9 + ["failed"]), crit, 10)
    assert v.passed and v.values["status.ok_fraction >= 0.9"] == 0.9 and v.values["placement_error_um.max <= 0.5"] == 0.5
    v = accept.judge(0, _rows(0, [0.2] * 8 + [0.5, 0.5000001], fine, ["ok"] * 8 + ["failed"] * 2), crit, 10)
    assert v.failed == ("placement_error_um.max <= 0.5", "status.ok_fraction >= 0.9")
    # a phase the task did not reach has no time: NaN, and the criterion on it fails
    v = accept.judge(0, _rows(0, [0.2] * 10, fine[:9] + [math.nan], ["ok"] * 9 + ["failed"]), crit, 10)
    assert v.failed == ("phase_fine_time_s.p95 <= 0.2",)


def test_sweep_report_on_a_task_sweeps_table_judges_writes_and_draws(tmp_path, capsys):
    sw = load(fine_sweep({"repeats": 2, "accept": ["placement_error_um.max <= 0.3", "status.ok_fraction >= 1"],
                          "grid": {"mechanics.adhesion_jump_um": [0.0, 0.6], "turret.change_s": [0.5, 1.0]}}))
    out = tmp_path / "sw"
    out.mkdir()
    with Results.create(out / RESULTS_FILE, sweep_meta(sw)) as db:
        for t in sw.runs:
            place = 0.1 + t.params["mechanics.adhesion_jump_um"] * (t.repeat + 0.5)  # 0.1, 0.2; 0.4, 1.0
            db.insert({"id": t.id, "point": t.point, "sample": 0, "repeat": t.repeat, **t.params, "seed": t.seed,
                       "status": "ok" if place <= 0.3 else "failed", "task_time_s": 0.4 + t.repeat,
                       "placement_error_um": place, "placement_height_error_um": 0.01,
                       "phase_acquire0_time_s": 0.033, "phase_fine_time_s": 0.1, "phase_release_time_s": 0.2,
                       "phase_verify_time_s": 0.033, "wall_s": 0.5,
                       "message": None if place <= 0.3 else f"phase 'verify' (verify): {place:.1f} µm off"})
    assert main(["sweep-report", str(out)]) == 1
    text = capsys.readouterr().out
    assert "place max µm" in text and "fine p95 s" in text and "settle" not in text
    assert "point 2 (mechanics.adhesion_jump_um=0.6, turret.change_s=0.5) fails: placement_error_um.max <= 0.3 (1); " \
           "status.ok_fraction >= 1 (0)" in text
    assert "accept [placement_error_um.max <= 0.3; status.ok_fraction >= 1]: 2 of 4 point(s) pass" in text
    assert "  point 2: a task failed: phase 'verify' (verify): 0.4 µm off" in text
    assert "  point 3: a task failed: phase 'verify' (verify): 1.0 µm off" in text
    js = json.loads((out / "sweep_summary.json").read_text())
    assert js["metric_columns"] == list(FINE_COLUMNS) and js["failed_points"] == [2, 3]
    p0 = js["points"][0]
    assert p0["statuses"] == {"ok": 2, "failed": 0, "error": 0}
    assert p0["statistics"]["task_time_s"]["mean"] == pytest.approx(0.9)
    assert p0["statistics"]["placement_error_um"]["max"] == pytest.approx(0.1)
    assert js["heatmap"] == {"quantity": "placement_error_um.median", "x": "mechanics.adhesion_jump_um",
                             "y": "turret.change_s"}
    assert (out / "heatmap_placement_error_um_median.png").stat().st_size > 0

    t = pq.read_table(out / "results.parquet")
    assert "phase_fine_time_s" in t.column_names and "settling_time_s" not in t.column_names
    assert main(["sweep-report", str(out), "--metric", "settling_time_s.max"]) == 2
    assert "unknown metric 'settling_time_s' in this task sweep" in capsys.readouterr().err
    data, body = sweep_section(tmp_path, out)
    assert "place max µm" in body and "FAIL: placement_error_um.max &lt;= 0.3" in body
    assert data["failed_points"] == [2, 3]


@pytest.fixture(scope="module")
def pool_sweep(tmp_path_factory):
    d = tmp_path_factory.mktemp("task_sweep")
    sw = load(fine_sweep({"repeats": 2, "grid": {"mechanics.adhesion_jump_um": [0.0, 0.8]}},
                         mechanics__adhesion_retract_um=5.0))
    done = run_sweep(sw, d / "pool", workers=2, keep_runs=True)
    with Results.open(d / "pool" / RESULTS_FILE) as db:
        rows = {r["id"]: r for r in db.rows()}
    return sw, d / "pool", done, rows


@pytest.mark.slow
def test_a_task_sweep_on_the_local_pool_gives_the_rows_of_the_runs_made_alone(pool_sweep):
    sw, out, done, rows = pool_sweep
    assert (done.total, done.ran, done.failed) == (4, 4, 0)
    assert set(rows) == {t.id for t in sw.runs}
    for t in sw.runs:
        ref, row = alone(t), rows[t.id]
        assert row["status"] == ref["status"] and row["seed"] == t.seed and row["error"] is None
        assert all(same(row[m], ref[m]) for m in FINE_COLUMNS), t.id
    # --keep-runs: each run's own task files, as `microservo run` writes them
    for t in sw.runs:
        d = json.loads((out / "runs" / t.id / "task.json").read_text())
        assert d["seed"] == t.seed and d["final_error_um"]["lateral"] == rows[t.id]["placement_error_um"]
        assert (out / "runs" / t.id / "task.png").stat().st_size > 0
    # no jump: the chip is left within the verify tolerance (0.3 µm) in every seed
    still = [rows[t.id]["placement_error_um"] for t in sw.runs if t.point == 0]
    assert max(still) < 0.3 and all(rows[t.id]["status"] == "ok" for t in sw.runs if t.point == 0)


@pytest.mark.slow
def test_a_task_sweep_on_a_dask_local_cluster_gives_the_pools_rows(pool_sweep, tmp_path):
    sw, out, done, rows = pool_sweep
    dask = run_sweep(sw, tmp_path / "dask", scheduler="local", workers=2)
    assert (dask.ran, dask.failed) == (4, 0)  # the built manipulator FMU went to the workers that lacked it
    with Results.open(tmp_path / "dask" / RESULTS_FILE) as db:
        got = {r["id"]: r for r in db.rows()}
    for k, r in rows.items():
        assert {c: v for c, v in got[k].items() if c != "wall_s"} == {c: v for c, v in r.items() if c != "wall_s"}


@pytest.mark.slow
def test_acceptance_on_a_task_sweeps_rows_holds_at_its_value_and_fails_just_below(pool_sweep):
    sw, out, done, rows = pool_sweep
    pr = [rows[t.id] for t in sw.runs if t.point == 1]
    worst = max(r["placement_error_um"] for r in pr)
    p95 = float(np.percentile([r["phase_fine_time_s"] for r in pr], 95))
    holds = [accept.parse_criterion(c, sw.metrics) for c in (f"placement_error_um.max <= {worst!r}",
                                                              f"phase_fine_time_s.p95 <= {p95!r}")]
    below = [accept.parse_criterion(c, sw.metrics) for c in (f"placement_error_um.max <= {worst * (1 - 1e-9)!r}",
                                                              f"phase_fine_time_s.p95 < {p95!r}")]
    assert accept.judge(1, pr, holds, 2).passed
    assert accept.judge(1, pr, below, 2).failed == tuple(c.text for c in below)



@pytest.mark.slow
def test_resume_runs_the_task_runs_missing_from_the_table_and_ends_with_the_same_rows(pool_sweep, tmp_path):
    sw, out, done, rows = pool_sweep
    part = tmp_path / "part"
    part.mkdir()
    shutil.copy(out / RESULTS_FILE, part / RESULTS_FILE)
    gone = [t.id for t in sw.runs if t.point == 1]
    with sqlite3.connect(part / RESULTS_FILE) as conn:
        conn.executemany("DELETE FROM runs WHERE id = ?", [(i,) for i in gone])
    again = run_sweep(sw, part, workers=1, resume=True)
    assert (again.skipped, again.ran, again.failed) == (2, 2, 0)
    with Results.open(part / RESULTS_FILE) as db:
        assert db.metrics == FINE_COLUMNS
        got = {r["id"]: r for r in db.rows()}
    assert {k: {c: v for c, v in r.items() if c != "wall_s"} for k, r in got.items()} == \
        {k: {c: v for c, v in r.items() if c != "wall_s"} for k, r in rows.items()}


def test_the_example_sweep_checks_and_its_base_is_a_task():
    sw = spec.load(EXAMPLE)
    assert len(sw.runs) == 24 and sw.grid_keys == ["mechanics.adhesion_jump_um", "turret.parcentric_um"]
    assert sw.metrics[:3] == accept.TASK_METRICS and "phase_fine_time_s" in sw.metrics
