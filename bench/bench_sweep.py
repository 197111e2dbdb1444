"""Benchmark of the sweep machinery: runs per second with 1 and 2 local workers, its overhead per run, runs/s per core.

Run:  .venv/bin/python bench/bench_sweep.py [--repeats 3] [--runs 64] [--grid 16 8]

The sweep is the standard 1-s step at 100X (an empty scenario) repeated with ``--runs``
seeds. Figures, each the median of ``--repeats``:

* runs/s of the sweep with 1 and 2 local workers, on a pool whose workers are started and
  have run the step once (their FMU loaded and the scene rasterized: what a long sweep
  sees), and cold (``run_sweep`` starting its own pool: interpreter start-up and imports of
  every worker included). Goal: 2 workers >= 1.8x one.
* the machinery's overhead per run: the 1-worker sweep against ``run_and_write`` called on
  the same runs in a loop in this process, with the parts the workers reuse (stage reset,
  rasters remembered) and one OpenCV thread, as in a worker. Goal <= 10 %. The plain loop
  (every run builds its FMU and rasterizes its scene) is printed beside it.
* runs/s per core of the 2-worker sweep on this machine's cores. Goal >= 15.
* CPU time per run (s of CPU of the workers, and of the sweep's own process, per run; from
  /proc): a figure the machine's other load changes little, beside the in-process loop's.
* CPU per run of a worker in a grid sweep (``--grid``: Q values times seeds, the same seeds at
  every point, as a design sweep runs them), where the worker's set-up memo (noise banks, frame 0
  and its features, laws: :mod:`microservo.cosim.loop.setup_memo`) serves every point after the
  first of each seed. Goal <= 12.5 ms (>= 80 runs per worker CPU-second). Beside it, the
  in-process loop over the grid with and without the memo.
* the in-process loop (parts reused) on the portable code of every kernel (microservo.native's
  wrappers all portable), interleaved with the compiled one: the compiled backend's share of a run.

Beside the 2-worker ratio: two independent processes running that in-process loop at the
same moment against one: what this machine gives two busy processes right now (its own
ceiling for any 2-worker figure).

On a shared machine the in-process loops are the fair comparison.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path

import _paths

SWEEP = """
[run]
duration_s = 1.0
seed = {seed}
[sweep]
repeats = {runs}
"""
#: A grid sweep: ``points`` values of Q, each run at the same ``seeds`` seeds (common random numbers).
GRID = """
[run]
duration_s = 1.0
seed = {seed}
[sweep]
repeats = {seeds}
[sweep.grid]
"controller.q" = {qs}
"""


def load_sweep(folder: Path, runs: int, seed: int):
    from microservo.cosim.batch import spec

    f = folder / f"bench_{seed}_{runs}.toml"
    f.write_text(SWEEP.format(runs=runs, seed=seed))
    return spec.load(f)


def load_grid(folder: Path, points: int, seeds: int, seed: int):
    """The grid sweep of ``points`` Q values (60 .. 90) times ``seeds`` seeds."""
    from microservo.cosim.batch import spec

    f = folder / f"grid_{seed}_{points}x{seeds}.toml"
    qs = [round(60.0 + 30.0 * i / max(points - 1, 1), 6) for i in range(points)]
    f.write_text(GRID.format(seeds=seeds, seed=seed, qs=qs))
    return spec.load(f)


def cpu_s(pids) -> float:
    """CPU time (user + system, s) the processes ``pids`` have used."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for pid in pids:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])  # utime, stime
    return total / tick


def timed_sweep(sw, folder: Path, pool=None, workers=None, cpu: dict | None = None) -> float:
    """Wall time of one sweep into a new folder (s); with a ``pool`` and ``cpu``, its workers' and this
    process's CPU seconds are added to ``cpu["workers"]``, ``cpu["sweep"]``."""
    from microservo.cosim.batch.sweep import run_sweep

    out = Path(tempfile.mkdtemp(dir=folder))
    pids = list(pool.executor._processes) if pool is not None and cpu is not None else []
    w0, p0 = cpu_s(pids), time.process_time()
    t0 = time.perf_counter()
    done = run_sweep(sw, out, pool=pool, workers=workers)
    wall = time.perf_counter() - t0
    if cpu is not None:
        cpu["workers"] = cpu.get("workers", 0.0) + cpu_s(pids) - w0
        cpu["sweep"] = cpu.get("sweep", 0.0) + time.process_time() - p0
    assert done.ran == len(sw.runs) and done.failed == 0, done
    return wall


def _warm_worker(task: dict, barrier) -> None:
    """In a worker: run the step once, then wait until every worker has (so each gets one)."""
    from microservo.cosim.batch.worker import run_task

    run_task(task)
    barrier.wait(timeout=600)


def warm_pool(workers: int, folder: Path):
    """A started pool whose every worker has run the 1-s step once (FMU loaded, scene rasterized)."""
    import multiprocessing
    from dataclasses import asdict

    from microservo.cosim.batch.executor import open_pool

    cm = open_pool(None, workers)
    pool = cm.__enter__()
    with multiprocessing.get_context("spawn").Manager() as manager:
        barrier = manager.Barrier(workers)
        tasks = [{**asdict(t), "out_dir": None} for t in load_sweep(folder, workers, 10_000).runs]
        for f in [pool.executor.submit(_warm_worker, t, barrier) for t in tasks]:
            f.result()
    return cm, pool


def in_process_loop(sw, reuse: bool, portable: bool = False, memo: bool = True) -> float:
    """Wall time of ``run_and_write`` on the sweep's runs in this process (s); ``portable``: every kernel on
    its portable code; ``memo``: with ``reuse``, the set-up memo of a worker (noise banks, frame 0, laws)."""
    from microservo.cosim import scenario as scenario_mod
    from microservo.cosim.batch.cache import WorkerCache
    from microservo.cosim.output.run import run_and_write

    cache = WorkerCache()
    scenarios = [scenario_mod.from_dict(t.scenario, base_dir=t.base_dir) for t in sw.runs]
    if reuse:  # warm, as a worker is after its first run
        run_and_write(scenarios[0].replace(run__seed=10_000), None, stage=cache.stage(scenarios[0]),
                      scene=cache.scene(scenarios[0]))
    with _paths.portable(*_paths.ALL) if portable else nullcontext():
        t0, c0 = time.perf_counter(), time.process_time()
        for sc in scenarios:
            if reuse:
                run_and_write(sc, None, stage=cache.stage(sc), scene=cache.scene(sc), memo=cache.setup if memo else None)
            else:
                run_and_write(sc, None)
        wall = time.perf_counter() - t0
    LOOP_CPU.append(time.process_time() - c0)
    cache.close()
    return wall


LOOP_CPU: list = []  # CPU seconds of each in-process loop (for the table)


def loop_child(runs: int, seed: int, start_at: float) -> None:
    """In a child process: warm up, wait for ``start_at`` (epoch s), print the in-process loop's runs/s."""
    import cv2

    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory(prefix="bench_sweep_loop.") as tmp:
        sw = load_sweep(Path(tmp), runs, seed)
        in_process_loop(load_sweep(Path(tmp), 2, seed + 50_000), reuse=True)
        time.sleep(max(0.0, start_at - time.time()))
        print(runs / in_process_loop(sw, reuse=True), flush=True)


def parallel_loops(k: int, runs: int) -> float:
    """Runs/s of ``k`` independent processes each running the in-process loop at the same moment (summed)."""
    import subprocess

    start_at = time.time() + 12.0  # after every child has started and warmed up
    procs = [subprocess.Popen([sys.executable, __file__, "--loop-child", str(runs), str(20_000 + 1000 * i),
                               str(start_at)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(k)]
    total = 0.0
    for p in procs:
        out, err = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"an in-process loop child failed:\n{err}")
        total += float(out.split()[-1])
    return total


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--runs", type=int, default=64)
    ap.add_argument("--grid", nargs=2, type=int, default=(16, 8), metavar=("POINTS", "SEEDS"),
                    help="the grid sweep: POINTS values of Q times SEEDS seeds (16 8)")
    ap.add_argument("--loop-child", nargs=3, metavar=("RUNS", "SEED", "START_AT"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.loop_child:
        loop_child(int(args.loop_child[0]), int(args.loop_child[1]), float(args.loop_child[2]))
        return
    import cv2

    from microservo.cosim.output.terminal import format_table

    cv2.setNumThreads(1)  # as in a worker (microservo.cosim.batch.process.limit_threads)
    _paths.prepare("the workers: the same (their own processes, this environment and cache); portable row: "
                   "the in-process loop on every kernel's portable code")
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor())
    cores = os.cpu_count() or 1
    print(f"machine: {cpu}, {cores} cores, Python {platform.python_version()}; {args.runs} runs of the 1-s 100X step per sweep, "
          f"medians of {args.repeats}", flush=True)
    n = args.runs
    with tempfile.TemporaryDirectory(prefix="bench_sweep.") as tmp:
        folder = Path(tmp)
        sw = load_sweep(folder, n, 1)
        grid = load_grid(folder, *args.grid, 1)
        n_grid = len(grid.runs)
        res = {k: [] for k in ("w1", "w2", "cold1", "cold2", "loop_reuse", "loop_portable", "loop_plain", "par1",
                               "par2", "grid2")}
        grid_cpu: dict = {}
        grid_loop_cpu: dict = {"memo": [], "no memo": []}
        pools = {w: warm_pool(w, folder) for w in (1, 2)}
        cpu = {1: {}, 2: {}}
        loop_cpu = []
        try:
            for i in range(args.repeats):  # interleaved, so a change of load hits them alike
                res["w1"].append(timed_sweep(sw, folder, pool=pools[1][1], cpu=cpu[1]))
                res["w2"].append(timed_sweep(sw, folder, pool=pools[2][1], cpu=cpu[2]))
                res["loop_reuse"].append(in_process_loop(sw, reuse=True))
                loop_cpu.append(LOOP_CPU[-1])
                res["loop_portable"].append(in_process_loop(sw, reuse=True, portable=True))
                if i == 0:
                    res["loop_plain"].append(in_process_loop(sw, reuse=False))
                res["grid2"].append(timed_sweep(grid, folder, pool=pools[2][1], cpu=grid_cpu))
                for memo in (True, False):
                    in_process_loop(grid, reuse=True, memo=memo)
                    grid_loop_cpu["memo" if memo else "no memo"].append(LOOP_CPU[-1])
                print(f"  repeat {i + 1}: 1 worker {n / res['w1'][-1]:.1f} runs/s, 2 workers "
                      f"{n / res['w2'][-1]:.1f} runs/s, in-process loop {n / res['loop_reuse'][-1]:.1f} runs/s "
                      f"(portable {n / res['loop_portable'][-1]:.1f})",
                      file=sys.stderr, flush=True)
        finally:
            for cm, _ in pools.values():
                cm.__exit__(None, None, None)
        for _ in range(args.repeats):
            res["cold1"].append(timed_sweep(sw, folder, workers=1))
            res["cold2"].append(timed_sweep(sw, folder, workers=2))
            res["par1"].append(n / parallel_loops(1, n))
            res["par2"].append(n / parallel_loops(2, n))
    med = {k: statistics.median(v) for k, v in res.items()}
    rate = {k: n / v for k, v in med.items()}
    overhead = (med["w1"] - med["loop_reuse"]) / med["loop_reuse"] * 100
    per_run_ms = (med["w1"] - med["loop_reuse"]) / n * 1e3
    rows = [
        ["sweep, 1 worker (warm pool)", f"{rate['w1']:.1f} runs/s", "",
         f"in-process loop, parts reused: {rate['loop_reuse']:.1f} runs/s"],
        ["sweep, 2 workers (warm pool)", f"{rate['w2']:.1f} runs/s", "",
         f"in-process loop, parts reused: {rate['loop_reuse']:.1f} runs/s"],
        ["2 workers / 1 worker (warm)", f"{rate['w2'] / rate['w1']:.2f}x", ">= 1.8x",
         f"2 independent in-process loops / 1: {rate['par2'] / rate['par1']:.2f}x"],
        ["sweep, 1 / 2 workers (cold: pool started by the sweep)", f"{rate['cold1']:.1f} / {rate['cold2']:.1f} runs/s",
         "", f"ratio {rate['cold2'] / rate['cold1']:.2f}x"],
        ["machinery overhead per run (1 worker vs the loop)", f"{overhead:+.1f} % ({per_run_ms:+.2f} ms)", "<= 10 %",
         f"plain loop (new FMU and raster per run): {rate['loop_plain']:.1f} runs/s"],
        [f"runs/s per core (2 workers, {cores} cores)", f"{rate['w2'] / min(2, cores):.1f}", ">= 15",
         f"in-process loop on one core: {rate['loop_reuse']:.1f}"],
    ]
    per_run = {w: {k: v / (args.repeats * n) * 1e3 for k, v in cpu[w].items()} for w in (1, 2)}
    loop_ms = statistics.median(loop_cpu) / n * 1e3
    rows += [
        ["CPU per run, workers + sweep process (1 worker)",
         f"{per_run[1]['workers']:.1f} + {per_run[1]['sweep']:.1f} ms", "", f"in-process loop: {loop_ms:.1f} ms"],
        ["CPU per run, workers + sweep process (2 workers)",
         f"{per_run[2]['workers']:.1f} + {per_run[2]['sweep']:.1f} ms", "", f"in-process loop: {loop_ms:.1f} ms"],
        ["runs per CPU-second of a worker (2 workers)", f"{1e3 / per_run[2]['workers']:.1f}", "",
         f"in-process loop: {1e3 / loop_ms:.1f}"],
    ]
    grid_ms = grid_cpu["workers"] / (args.repeats * n_grid) * 1e3
    memo_ms, plain_ms = (statistics.median(grid_loop_cpu[k]) / n_grid * 1e3 for k in ("memo", "no memo"))
    rows += [
        [f"CPU per run of a worker, grid {args.grid[0]} Q x {args.grid[1]} seeds (2 workers)",
         f"{grid_ms:.1f} ms ({1e3 / grid_ms:.1f} runs/CPU-s)", "<= 12.5 ms",
         f"in-process loop, set-up memo: {memo_ms:.1f} ms; without: {plain_ms:.1f} ms"],
        ["sweep of the grid, 2 workers (warm pool)", f"{n_grid / statistics.median(res['grid2']):.1f} runs/s", "", ""],
    ]
    rows.append(["in-process loop, parts reused: compiled", f"{rate['loop_reuse']:.1f} runs/s", "",
                 f"portable (every kernel): {rate['loop_portable']:.1f} runs/s, "
                 f"{rate['loop_reuse'] / rate['loop_portable']:.2f}x"])
    print(format_table(["figure", "median", "goal", "baseline (same process)"], rows, align="left"))


if __name__ == "__main__":
    main()
