"""Benchmark of the commands as a user starts them: the main job, one run, and the CLI's answer, as processes.

Run:  .venv/bin/python bench/bench_main.py [--repeats 3] [--skip-paper] [--report]

Each figure is the median wall time of ``--repeats`` processes, with the CPU time (user +
system of the process and its children) beside it, and its baseline measured in the same
script, one after the other:

* ``microservo --version`` and ``microservo run --help`` (goal <= 0.3 s), beside a bare
  ``python -c pass`` of the same interpreter;
* ``microservo run --out D`` of the default scenario (goal <= 1.5 s), with the preflight and the
  scene's raster answered from their disk caches (a repeated run, what a user meets from the second
  run on); the same with ``MICROSERVO_NATIVE=off`` (every kernel on its portable numpy/OpenCV code: the
  compiled backend's share of a run); with the raster cache emptied first (the scene rasterized in the
  process); with the preflight's entry removed first (python-control imported and the margins
  computed); and with both (a first run), beside ``python -c "import numpy, cv2, fmpy"``, the least
  any run imports; the variants in turn;
* ``microservo paper --out D`` on defaults (the runs and Figure 6 on a pool of the machine's
  cores; goal <= 10 s), beside ``paper --workers 1 --run-plots`` (everything in one process, each
  run's PNG drawn), the two in turn after one untimed process of each (:func:`alternating`);
* with ``--report``: ``microservo report --out D`` on defaults (Table 1's runs and Figure 6 on the
  pool), beside ``report --workers 1`` (everything in one process), and whether their report.json
  agree (every number but the one wall-clock figure, stage_fit.seconds).

The children use a cache folder of their own (``MICROSERVO_CACHE_DIR`` set to a temporary
folder: the kernels and the FMU are built there before anything is timed). They run with Python's
bytecode cache on (``PYTHONDONTWRITEBYTECODE`` removed from their environment), as on a user's machine;
with it off every process compiles microservo's modules again. On a shared machine compare the figures
with their baselines.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _paths

EXE = [sys.executable, "-m", "microservo"]


#: The children's environment: the user's, with the bytecode cache on (module docstring).
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def timed(argv, env=None) -> tuple[float, float]:
    """Wall and CPU seconds (this child and its children) of one process (environment ``env``, else
    :data:`ENV`)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env or ENV)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def median_of(make_argv, repeats: int, before=None) -> tuple[float, float]:
    walls, cpus = [], []
    for i in range(repeats):
        if before is not None:
            before()
        w, c = timed(make_argv(i))
        walls.append(w)
        cpus.append(c)
    return statistics.median(walls), statistics.median(cpus)


def alternating(make_a, make_b, repeats: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """:func:`median_of` of two commands run in turn (a, b, b, a, a, b, ...), so that a change of the
    machine's load during the bench reaches both alike. The first process of each is not timed: it
    fills what it caches (the Figure 6 raster, the preflight of each objective)."""
    timed(make_a(-1))
    timed(make_b(-1))
    got = ([], []), ([], [])
    for i in range(repeats):
        for which in ((0, 1) if i % 2 == 0 else (1, 0)):
            w, c = timed((make_a, make_b)[which](i))
            got[which][0].append(w)
            got[which][1].append(c)
    return tuple((statistics.median(ws), statistics.median(cs)) for ws, cs in got)


def row(name, figure, baseline_name, baseline, goal) -> list[str]:
    return [name, f"{figure[0]:.2f} s ({figure[1]:.2f} s CPU)", goal,
            f"{baseline_name}: {baseline[0]:.2f} s ({baseline[1]:.2f} s CPU)"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-paper", action="store_true", help="only the CLI and run figures")
    ap.add_argument("--report", action="store_true", help="also time `report` with its pool and in one process")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench_main_"))
    ENV["MICROSERVO_CACHE_DIR"] = os.environ["MICROSERVO_CACHE_DIR"] = str(tmp / "cache")
    from microservo.analysis import preflight
    from microservo.cosim import scenario
    from microservo.cosim.microscope import raster_cache
    from microservo.cosim.output.terminal import format_table

    n = args.repeats
    rows = []
    try:
        _paths.prepare("the children: the same (their own processes, this environment and cache); the portable "
                       "row: MICROSERVO_NATIVE=off")  # the kernels and the FMU built in the children's cache
        print(f"{os.cpu_count()} cores", flush=True)
        # caches filled, bytecode written
        subprocess.run([*EXE, "run", "--out", str(tmp / "warm")], check=True, capture_output=True, env=ENV)
        bare = median_of(lambda i: [sys.executable, "-c", "pass"], n)
        rows.append(row("microservo --version", median_of(lambda i: [*EXE, "--version"], n), "python -c pass", bare,
                        "<= 0.3 s"))
        rows.append(row("microservo run --help", median_of(lambda i: [*EXE, "run", "--help"], n), "python -c pass",
                        bare, "<= 0.3 s"))
        imports = median_of(lambda i: [sys.executable, "-c", "import numpy, cv2, fmpy"], n)
        entry = preflight.cache_dir() / f"{preflight.design_key(scenario.load(None, []))}.json"

        def no_rasters():
            shutil.rmtree(raster_cache.cache_dir(), ignore_errors=True)

        def first_run():
            no_rasters()
            entry.unlink(missing_ok=True)

        portable_env = {**ENV, "MICROSERVO_NATIVE": "off"}
        variants = (("caches warm", None, None), ("caches warm, MICROSERVO_NATIVE=off", None, portable_env),
                    ("raster cache cold", no_rasters, None),
                    ("preflight cold", lambda: entry.unlink(missing_ok=True), None), ("both cold", first_run, None))
        times = {name: ([], []) for name, _, _ in variants}
        for i in range(n):  # the variants in turn, so that a change of the machine's load reaches them all
            for name, before, env in variants:
                if before is not None:
                    before()
                w, c = timed([*EXE, "run", "--out", str(tmp / f"run_{len(times[name][0])}_{name[:4]}_{len(name)}")],
                             env)
                times[name][0].append(w)
                times[name][1].append(c)  # the run filled again what its ``before`` emptied
        for name, _, _ in variants:
            fig = statistics.median(times[name][0]), statistics.median(times[name][1])
            rows.append(row(f"microservo run ({name})", fig, "import numpy, cv2, fmpy", imports, "<= 1.5 s"))
        warm, off = (statistics.median(times[k][0]) for k in ("caches warm", "caches warm, MICROSERVO_NATIVE=off"))
        portable_line = (f"microservo run, caches warm, compiled vs portable (MICROSERVO_NATIVE=off): {warm:.2f} vs "
                         f"{off:.2f} s, {off / warm:.2f}x")
        if not args.skip_paper:
            old, new = alternating(lambda i: [*EXE, "paper", "--out", str(tmp / f"p1_{i}"), "--workers", "1", "--run-plots"],
                                   lambda i: [*EXE, "paper", "--out", str(tmp / f"p_{i}")], n)
            rows.append(row("microservo paper (defaults)", new, "--workers 1 --run-plots", old, "<= 10 s"))
            same = (tmp / "p_0" / "paper.json").read_bytes() == (tmp / "p1_0" / "paper.json").read_bytes()
            print(f"paper.json identical between the two: {same}")
        if args.report:
            old = median_of(lambda i: [*EXE, "report", "--out", str(tmp / f"r1_{i}"), "--workers", "1"], n)
            new = median_of(lambda i: [*EXE, "report", "--out", str(tmp / f"r_{i}")], n)
            rows.append(row("microservo report (defaults)", new, "--workers 1", old, "—"))

            def numbers(path):
                data = json.loads(path.read_text())
                data["stage_fit"].pop("seconds")  # wall clock
                return data

            same = numbers(tmp / "r_0" / "report.json") == numbers(tmp / "r1_0" / "report.json")
            print(f"report.json the same between the two (but stage_fit.seconds): {same}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(format_table(["command", "median (CPU)", "goal", "baseline in the same run"], rows))
    print(portable_line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
