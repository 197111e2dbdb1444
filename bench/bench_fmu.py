"""Benchmark of the StageServo FMU: PID ticks per second and the cost of one 30 Hz vision period.

Run:  .venv/bin/python bench/bench_fmu.py [--repeats 20]

Figures (medians of repeated runs), each beside a baseline measured in the same process:
  * ticks/s of the 4-axis model inside one long doStep (goal >= 1e6), beside a Python
    loop doing nothing for as many iterations (what a Python-side PID would start from);
  * one vision period through fmpy (one setReal, one doStep of 1/30 s, one getReal, plus
    the getInteger/getBoolean of ticks and flags) via StageFMU.step (goal <= 50 us), beside
    a bare fmi2GetReal call of the 20 outputs;
  * one vision period recorded at 10 stage points via StageFMU.step_samples (10 doSteps, 10 getReals,
    10 getBooleans: the ROI loop's stage part), by the process's backend (its loop in one C call,
    microservo.native.fmi2_samples, where the compiled backend is in use) beside the same calls made from
    Python through ctypes (``fmi2_samples`` portable), ``--repeats`` blocks alternating in the same process.
"""
from __future__ import annotations

import argparse
import ctypes
import os
import platform
import statistics
import time
from pathlib import Path

import _paths
import numpy as np

from microservo.fmus.stage import StageFMU
from microservo.native import fmi2_samples


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def ticks_per_second(stage: StageFMU, seconds: float = 1.0, repeats: int = 5) -> float:
    rates = []
    for _ in range(repeats):
        stage.reset()
        stage.step(0.0, v_cmd=[5e-3, -4e-3, 1e-3, 0.1])
        t0 = time.perf_counter()
        s = stage.step(seconds)
        dt = time.perf_counter() - t0
        rates.append(s.ticks / dt)
    return statistics.median(rates)


def python_empty_loop_rate(n: int, repeats: int = 5) -> float:
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            pass
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


def vision_period_us(stage: StageFMU, frames: int = 3000) -> float:
    stage.reset()
    rng = np.random.default_rng(0)
    cmds = rng.uniform(-5e-3, 5e-3, size=(frames, 4))
    times = np.empty(frames)
    for k in range(frames):
        t0 = time.perf_counter()
        stage.step(1.0 / 30.0, v_cmd=cmds[k])
        times[k] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


def bare_get_real_us(stage: StageFMU, calls: int = 3000) -> float:
    f, comp = stage._c_get_real, stage._slave.component
    vr, n = stage._vr_out, stage._n_out
    buf = (ctypes.c_double * n)()
    times = np.empty(calls)
    for k in range(calls):
        t0 = time.perf_counter()
        f(comp, vr, n, buf)
        times[k] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


def sample_loop_us(stage: StageFMU, blocks: int = 20, frames: int = 300) -> tuple[float, float, int]:
    """(compiled us, portable us, blocks where the compiled loop was faster) of step_samples(1/300, 10),
    ``blocks`` of each, alternating."""
    cmds = np.random.default_rng(1).uniform(-5e-3, 5e-3, size=(frames, 4))

    def block():
        stage.reset()
        times = np.empty(frames)
        for k in range(frames):
            t0 = time.perf_counter()
            stage.step_samples(1.0 / 300.0, 10, v_cmd=cmds[k])
            times[k] = time.perf_counter() - t0
        return [float(np.median(times) * 1e6)]

    def portable():
        with _paths.portable(fmi2_samples):
            return block()

    got = _paths.alternating({"compiled": block, "portable": portable}, blocks)
    wins = sum(a < b for a, b in zip(got["compiled"], got["portable"]))
    return statistics.median(got["compiled"]), statistics.median(got["portable"]), wins


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20,
                    help="blocks of 300 periods of step_samples per path, alternating (20)")
    args = ap.parse_args(argv)
    _paths.prepare("portable rows: the FMU's per-period sample loop (the same FMI calls from Python)")
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    with StageFMU() as stage:
        print(f"fmu: {stage.fmu_file}")
        tps = ticks_per_second(stage)
        empty = python_empty_loop_rate(2_200_000)
        vis = vision_period_us(stage)
        bare = bare_get_real_us(stage)
        c_loop, py_loop, wins = sample_loop_us(stage, args.repeats)
    rows = [
        ("PID ticks/s, 4 axes, one 1 s doStep", f"{tps:,.0f}", ">= 1,000,000", "empty Python loop, iterations/s", f"{empty:,.0f}"),
        ("30 Hz vision period via StageFMU.step, us", f"{vis:.1f}", "<= 50", "bare fmi2GetReal of 20 outputs, us", f"{bare:.2f}"),
        ("30 Hz period at 10 points via step_samples (compiled), us", f"{c_loop:.1f}", "",
         "the same calls from Python (portable), us", f"{py_loop:.1f}"),
    ]
    w = [max(len(r[i]) for r in rows) for i in range(5)]
    head = ("figure", "median", "goal", "baseline", "median")
    w = [max(wi, len(h)) for wi, h in zip(w, head)]
    line = lambda r: "  ".join(str(c).ljust(wi) for c, wi in zip(r, w))  # noqa: E731
    print(line(head))
    for r in rows:
        print(line(r))
    print(f"step_samples compiled vs portable: {c_loop:.1f} vs {py_loop:.1f} us, {py_loop / c_loop:.2f}x; the "
          f"compiled loop was faster in {wins} of {args.repeats} alternating blocks")


if __name__ == "__main__":
    main()
