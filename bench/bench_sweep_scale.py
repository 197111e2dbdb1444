"""Benchmark of a sweep of ten thousand runs: wall time, runs/s, the sweep process's peak memory, and sweep-report.

Run:  .venv/bin/python bench/bench_sweep_scale.py [--points 100] [--repeats 100] [--workers 2] [--duration 0.1]

The sweep is ``--points`` values of Q (times 2 latencies, halved: ``points / 2`` Q values) at
100X, each run ``--repeats`` seeds, the shortest real runs (``--duration`` s: the step, the
tracker and the stage for 4 frames). Figures:

* the time to load and check the sweep file (every run's scenario built once);
* the sweep's wall time and runs/s on ``--workers`` local processes, and the CPU the workers used per run;
* the sweep process's peak resident memory (``getrusage(RUSAGE_SELF)``: this process only, its
  workers are their own), beside the same figure just before the sweep started (the sweep file
  loaded): the growth is what running the sweep costs. Goal <= 300 MB;
* ``microservo sweep-report DIR`` on the finished table as a user runs it (its own process:
  interpreter, imports, table, statistics, heat map, Parquet), median of 3, beside
  :func:`microservo.cosim.batch.summary.summarize` alone in this process. Goal <= 3 s.
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _paths

SWEEP = """
[run]
duration_s = {duration}
render = "roi"

[sweep]
repeats = {repeats}
accept = ["status.ok_fraction >= 1"]

[sweep.grid]
"controller.q" = {qs}
"controller.latency_frames" = [0, 1]
"""


def peak_rss_mb() -> float:
    """This process's peak resident set size, MB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--duration", type=float, default=0.1)
    args = ap.parse_args(argv)
    _paths.prepare("the workers: the same (their own processes, this environment and cache)")
    from microservo.cosim.batch import spec, summary
    from microservo.cosim.batch.executor import open_pool
    from microservo.cosim.batch.sweep import run_sweep
    from microservo.cosim.output.terminal import format_table

    qs = [round(50.0 + 0.5 * i, 3) for i in range(args.points // 2)]
    with tempfile.TemporaryDirectory(prefix="bench_sweep_scale.") as tmp:
        folder = Path(tmp)
        f = folder / "scale.toml"
        f.write_text(SWEEP.format(duration=args.duration, repeats=args.repeats, qs=qs))
        t0 = time.perf_counter()
        sw = spec.load(f)
        load_s = time.perf_counter() - t0
        n = len(sw.runs)
        print(f"{n} runs of {args.duration} s at 100X on {args.workers} local workers", flush=True)
        rss_before = peak_rss_mb()
        out = folder / "out"
        with open_pool(None, args.workers) as pool:
            t0 = time.perf_counter()
            done = run_sweep(sw, out, pool=pool)
            wall = time.perf_counter() - t0
            pids = list(pool.executor._processes)  # the pool's worker processes (their CPU from /proc)
            tick = os.sysconf("SC_CLK_TCK")
            worker_cpu = sum(sum(int(v) for v in Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[11:13])
                             for p in pids) / tick
        rss_after = peak_rss_mb()
        assert done.ran == n and done.failed == 0, done
        report = []
        for _ in range(3):
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "microservo", "sweep-report", str(out)], capture_output=True,
                               text=True)
            report.append(time.perf_counter() - t0)
            assert r.returncode == 0, r.stdout + r.stderr
        inner = []
        for _ in range(3):
            t0 = time.perf_counter()
            summary.summarize(out)
            inner.append(time.perf_counter() - t0)
    rows = [
        ["sweep file loaded and checked", f"{load_s:.1f} s", "", f"{n} runs"],
        ["sweep wall time", f"{wall:.1f} s", "", f"{n / wall:.1f} runs/s"],
        ["worker CPU per run", f"{worker_cpu / n * 1e3:.2f} ms", "", f"{n / worker_cpu:.1f} runs per worker CPU-s"
         if worker_cpu else ""],
        ["peak RSS of the sweep process", f"{rss_after:.0f} MB", "<= 300 MB",
         f"before the sweep (file loaded): {rss_before:.0f} MB"],
        [f"sweep-report on {n} rows (its own process)", f"{statistics.median(report):.2f} s", "<= 3 s",
         f"summarize() alone: {statistics.median(inner):.2f} s"],
    ]
    print(format_table(["figure", "value", "goal", "beside it"], rows, align="left"))


if __name__ == "__main__":
    main()
