"""Sweeps that run: the local pool's rows equal runs made one at a time, a Dask LocalCluster gives the same rows, a run
that raises is a failed row, and a sweep killed by SIGKILL then resumed ends with the table of an uninterrupted one."""
import math
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from microservo.analysis.cli import main
from microservo.analysis.report import sweep_section
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.batch import spec
from microservo.cosim.batch.accept import METRICS
from microservo.cosim.batch.results import RESULTS_FILE, Results
from microservo.cosim.batch.sweep import run_sweep
from microservo.cosim.output.run import run_and_write

SMALL = """
[run]
duration_s = 0.3
render = "roi"

[sweep]
repeats = {repeats}
accept = [{accept}]

[sweep.grid]
"optics.objective" = ["20X", "100X"]
"controller.latency_frames" = [0, 1]
"""


def sweep_file(folder: Path, repeats=2, accept='"settling_time_s.p95 <= 0.2", "status.ok_fraction >= 1"') -> Path:
    f = folder / "small.toml"
    f.write_text(SMALL.format(repeats=repeats, accept=accept))
    return f


def table(out: Path) -> dict:
    """id -> row without wall_s (NaN as None, so that rows compare with ==)."""
    with Results.open(out / RESULTS_FILE) as db:
        rows = db.rows()
    return {r["id"]: {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items() if k != "wall_s"}
            for r in rows}


@pytest.fixture(scope="module")
def pool_sweep(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    sw = spec.load(sweep_file(d))
    done = run_sweep(sw, d / "pool", workers=2)
    return sw, d / "pool", done


@pytest.mark.slow
def test_the_local_pool_runs_every_run_as_a_run_made_alone(pool_sweep):
    sw, out, done = pool_sweep
    assert (done.total, done.ran, done.skipped, done.failed) == (8, 8, 0, 0) and done.pool == "2 local process(es)"
    rows = table(out)
    assert set(rows) == {t.id for t in sw.runs}
    assert [rows[t.id]["optics.objective"] for t in sw.runs] == ["20X"] * 4 + ["100X"] * 4
    # the workers reused stages and scene rasters between runs: each row is still the run made on its own,
    # bit for bit (a new FMU, a new scene, in this process)
    for t in (sw.runs[0], sw.runs[3], sw.runs[5], sw.runs[7]):
        s = run_and_write(scenario_mod.from_dict(t.scenario, base_dir=t.base_dir), None).summary
        row = rows[t.id]
        assert row["status"] == s["status"] == "ok" and row["seed"] == s["seed"] == t.seed
        assert row["settling_time_s"] == (math.inf if s["settling_time_s"] is None or math.isnan(s["settling_time_s"])
                                          else s["settling_time_s"])
        assert [row[m] for m in METRICS[1:]] == [s[m] for m in METRICS[1:]]
    # 100X with a frame of latency does not settle in 0.3 s: +inf
    assert rows[sw.runs[7].id]["settling_time_s"] == math.inf


@pytest.mark.slow
def test_a_dask_local_cluster_gives_identical_rows(pool_sweep, tmp_path):
    sw, out, _ = pool_sweep
    done = run_sweep(sw, tmp_path / "dask", scheduler="local", workers=2)
    assert "Dask LocalCluster of 2 process(es) at tcp://127.0.0.1:" in done.pool
    assert table(tmp_path / "dask") == table(out)


def test_a_running_dask_cluster_at_its_tcp_address_gives_the_same_runs(pool_sweep, tmp_path):
    from dask.distributed import LocalCluster

    _, out, _ = pool_sweep
    # another sweep file holding two of the pool sweep's runs: the same ids, the same values
    f = tmp_path / "part.toml"
    f.write_text(SMALL.format(repeats=2, accept="").replace('["20X", "100X"]', '["100X"]').replace("[0, 1]", "[0]"))
    sw = spec.load(f)
    with LocalCluster(n_workers=1, processes=True, threads_per_worker=1, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        done = run_sweep(sw, tmp_path / "tcp", scheduler=cluster.scheduler_address)
    assert done.pool.startswith(f"the Dask cluster at {cluster.scheduler_address}")
    whole = table(out)
    for run_id, row in table(tmp_path / "tcp").items():
        assert {k: v for k, v in row.items() if k != "point"} == {k: v for k, v in whole[run_id].items() if k != "point"}


def test_sweep_report_judges_the_points(pool_sweep, capsys):
    _, out, _ = pool_sweep
    assert main(["sweep-report", str(out)]) == 1
    text = capsys.readouterr().out
    assert "point 1 (optics.objective=20X, controller.latency_frames=1) fails: settling_time_s.p95 <= 0.2" in text
    assert "point 3 (optics.objective=100X, controller.latency_frames=1) fails: settling_time_s.p95 <= 0.2 (inf)" in text
    assert "2 of 4 point(s) pass" in text
    assert pq.read_table(out / "results.parquet").num_rows == 8
    assert (out / "heatmap_settling_time_s_median.png").is_file()


def test_the_report_section_of_a_sweep(pool_sweep, tmp_path):
    _, out, _ = pool_sweep
    data, body = sweep_section(tmp_path, out)
    assert data["failed_points"] == [1, 3] and not data["passed"] and data["total_runs"] == 8
    assert (tmp_path / data["figure"]).is_file() and "data:image/png;base64," in body
    assert "settling_time_s.p95 &lt;= 0.2" in body


@pytest.mark.slow
def test_a_run_that_raises_is_a_failed_row(tmp_path, capsys):
    f = tmp_path / "fail.toml"
    # a feature at column 625 leaves the 640 px frame during a 50 px step to the right: the master refuses it
    f.write_text("""
[run]
duration_s = 0.1
[sweep]
[sweep.grid]
"features.points_px" = [[], [[625.0, 240.0]]]
""")
    sw = spec.load(f)
    done = run_sweep(sw, tmp_path / "out", workers=1, keep_runs=True)
    assert (done.ran, done.failed) == (2, 1)
    ok, bad = (table(tmp_path / "out")[t.id] for t in sw.runs)
    assert ok["status"] == "ok" and ok["error"] is None
    assert bad["status"] == "error" and "features.points_px" in bad["error"]
    assert all(bad[m] is None for m in METRICS) and bad["features.points_px"] == [[625.0, 240.0]]
    assert (tmp_path / "out" / "runs" / sw.runs[0].id / "summary.json").is_file()  # --keep-runs
    assert not (tmp_path / "out" / "runs" / sw.runs[1].id).exists()
    assert main(["sweep-report", str(tmp_path / "out")]) == 1
    text = capsys.readouterr().out
    assert "point 1 (features.points_px=[[625.0, 240.0]]) fails: 1 run(s) raised" in text
    assert "1 of 2 point(s) pass" in text


def _rows_in(path: Path) -> int:
    """Rows in the results table so far, read without creating or changing anything."""
    if not path.exists():
        return 0
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5)
        try:
            return con.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
        finally:
            con.close()
    except sqlite3.OperationalError:  # not created yet
        return 0


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
def test_a_sweep_killed_by_sigkill_and_resumed_ends_with_the_uninterrupted_table(tmp_path, capsys):
    f = sweep_file(tmp_path, repeats=4, accept='"status.ok_fraction >= 1"')
    sw = spec.load(f)
    run_sweep(sw, tmp_path / "whole", workers=2)
    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "microservo", "sweep", str(f), "--out", str(killed)]
    proc = subprocess.Popen(cmd + ["--workers", "1"], start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 180
        while proc.poll() is None and time.monotonic() < deadline and _rows_in(killed / RESULTS_FILE) < 3:
            time.sleep(0.02)
        workers = _children(proc.pid)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
        n = _rows_in(killed / RESULTS_FILE)
        assert 3 <= n < len(sw.runs)
        # the worker (and multiprocessing's helper) leave as soon as the sweep is gone
        deadline = time.monotonic() + 20
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert workers and not any(_alive(p) for p in workers)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    resumed = subprocess.run(cmd + ["--resume", "--workers", "2"], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert f"{len(sw.runs)} runs ({n} already done, {len(sw.runs) - n} run now" in resumed.stdout
    assert table(killed) == table(tmp_path / "whole")
    assert main(cmd[3:]) == 2  # again, without --resume or --force: refused
    assert "--resume finishes it, --force deletes them" in capsys.readouterr().err


def test_runs_go_out_in_batches_of_one_seed_each_run_once(tmp_path):
    """A batch holds the runs of one repeat (one seed): a worker's set-up memo serves them all after the first.
    With fewer seeds than workers a seed is split, so every worker has work; a batch stays within
    MAX_BATCH_RUNS runs and MAX_BATCH_SIMULATED_S of simulated time."""
    from microservo.cosim.batch import sweep as sweep_mod

    sw = spec.load(sweep_file(tmp_path, repeats=3))  # 4 points x 3 seeds
    todo = sorted(sw.runs, key=lambda t: (t.repeat, t.sample, t.point))
    got = sweep_mod.batches(todo, workers=2)
    assert [[t.id for t in b] for b in got] == [[t.id for t in todo[i:i + 4]] for i in (0, 4, 8)]
    assert all(len({t.seed for t in b}) == 1 for b in got)
    split = sweep_mod.batches(todo[:4], workers=2)  # one seed, two workers: two halves
    assert [len(b) for b in split] == [2, 2] and [t for b in split for t in b] == todo[:4]
    assert [len(b) for b in sweep_mod.batches(todo, workers=8)] == [2, 2] * 3  # 8 workers, 3 seeds: halves
    f = tmp_path / "long.toml"
    f.write_text(SMALL.format(repeats=1, accept='"status.ok_fraction >= 1"').replace("duration_s = 0.3",
                                                                                    "duration_s = 6.0"))
    long = sorted(spec.load(f).runs, key=lambda t: (t.repeat, t.sample, t.point))
    assert [len(b) for b in sweep_mod.batches(long, workers=1)] == [2, 2]  # 16 s of simulated time: 2 runs of 6 s
    many = [todo[0]] * (sweep_mod.MAX_BATCH_RUNS + 3)
    assert [len(b) for b in sweep_mod.batches(many, workers=1)] == [sweep_mod.MAX_BATCH_RUNS, 3]
