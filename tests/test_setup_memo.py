"""The set-up a worker shares between runs (noise banks, frame 0 and its features, the law): every run's record
is the record of the same run made alone, bit for bit, and the memo stays within its bounds."""
from dataclasses import asdict

import numpy as np
import pytest

from microservo.cosim import scenario as scenario_mod
from microservo.cosim.batch import spec
from microservo.cosim.batch.cache import WorkerCache
from microservo.cosim.batch.worker import run_task
from microservo.cosim.loop.setup_memo import SetupMemo
from microservo.cosim.output.run import run_and_write

GRID = """
[run]
duration_s = 0.2
render = "roi"
seed = 3

[sweep]
repeats = 2

[sweep.grid]
"controller.q" = [60.0, 90.0]
"camera.read_noise_grey" = [2.0, 2.0001]
"""


def records_equal(a, b) -> None:
    for name in ("t_s", "features_px", "true_features_px", "error_px", "residual", "lost", "command"):
        assert np.array_equal(getattr(a.vision, name), getattr(b.vision, name)), name
    for name in ("t_s", "x_true", "x_enc", "current_a"):
        assert np.array_equal(getattr(a.stage, name), getattr(b.stage, name)), name


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    f = tmp_path_factory.mktemp("memo") / "grid.toml"
    f.write_text(GRID)
    return spec.load(f)


def test_runs_sharing_their_set_up_are_the_runs_made_alone(grid):
    cache = WorkerCache()
    shared = []
    for t in grid.runs:
        sc = scenario_mod.from_dict(t.scenario, base_dir=t.base_dir)
        shared.append(run_and_write(sc, None, stage=cache.stage(sc), scene=cache.scene(sc), memo=cache.setup).run)
    memo = cache.setup
    # 8 runs, 2 seeds: one bank per seed; a start per seed and read noise (frame 0 has the noise in it);
    # a law per Q (without the rotation dof, frame 0's Jacobian is the same wherever the features are)
    assert memo.misses == {"noise bank": 2, "start": 4, "law": 2}
    assert memo.hits == {"noise bank": 6, "start": 4, "law": 6}
    for t, run in zip(grid.runs, shared):
        alone = run_and_write(scenario_mod.from_dict(t.scenario, base_dir=t.base_dir), None).run
        assert run.status == alone.status == "ok"
        records_equal(run, alone)
    cache.close()


def test_rows_of_a_worker_with_its_memo_are_the_rows_without(grid):
    tasks = [{**asdict(t), "out_dir": None} for t in grid.runs]
    with_memo = [run_task(t) for t in tasks + tasks]  # the tasks' repeats take everything from the memo
    keep = lambda row: {k: v for k, v in row.items() if k != "wall_s"}  # noqa: E731
    assert [keep(r) for r in with_memo[:8]] == [keep(r) for r in with_memo[8:]]
    cache = WorkerCache()
    for t, row in zip(grid.runs[:3], with_memo):
        sc = scenario_mod.from_dict(t.scenario, base_dir=t.base_dir)
        s = run_and_write(sc, None, stage=cache.stage(sc), scene=cache.scene(sc)).summary  # no memo
        assert [row[m] for m in ("rise_time_s", "overshoot_pct", "steady_state_error_um", "final_error_px")] == \
               [s[m] for m in ("rise_time_s", "overshoot_pct", "steady_state_error_um", "final_error_px")]
    cache.close()


def test_the_memo_is_bounded_and_keeps_the_most_recent():
    memo = SetupMemo(max_entries=3, max_bytes=10_000)
    made = []

    def maker(n):
        def make():
            made.append(n)
            return np.zeros(n, np.uint8), n
        return make

    for n in (4000, 4000, 4000):  # the third pushes the bytes past 10 000: the first goes
        memo.get("a", n + len(made), maker(n))
    assert len(memo) == 2 and memo.bytes == 8000
    value, got_made = memo.get("a", 4002, maker(4000))
    assert not got_made and value[1] == 4000 and not value[0].flags.writeable
    for k in range(10):
        memo.get("b", k, maker(1))
    assert len(memo) == 3 and memo.bytes == 3
    with pytest.raises(ValueError):
        memo.get("c", 0, lambda: (_ for _ in ()).throw(ValueError("no")))
    assert len(memo) == 3 and memo.misses["c"] == 1


def test_a_frame_0_taken_from_the_memo_is_read_only(grid):
    t = grid.runs[0]
    sc = scenario_mod.from_dict(t.scenario, base_dir=t.base_dir)
    memo = SetupMemo()
    run_and_write(sc, None, memo=memo)
    (frame0, x0, state), made = memo.get("start", next(k for kind, k in memo._values if kind == "start"), None)
    assert not made and frame0.shape == (480, 640) and not frame0.flags.writeable and len(x0) == sc.features.count
    with pytest.raises(ValueError):
        frame0[0, 0] = 0


def test_the_controllers_map_is_part_of_a_starts_key(tmp_path):
    """A camera turned 48 deg: with the model map the chosen features stay clear of where its first moves go, with a
    calibrated-like exact map (the map error undoing the turn) they need not; the two runs do not share a start."""
    cache = WorkerCache()
    base = ["run.duration_s=0.2", 'run.render="roi"', 'optics.objective="500X"', "camera.rotation_deg=48.0"]
    runs = {}
    for name, extra in (("model", []), ("corrected", ["controller.map_rotation_deg=48.0"])):
        sc = scenario_mod.load(None, base + extra)
        runs[name] = run_and_write(sc, None, stage=cache.stage(sc), scene=cache.scene(sc), memo=cache.setup).run
        alone = run_and_write(scenario_mod.load(None, base + extra), None).run
        records_equal(runs[name], alone)
    assert cache.setup.misses["start"] == 2
    assert not np.array_equal(runs["model"].vision.features_px[0], runs["corrected"].vision.features_px[0])
    cache.close()
