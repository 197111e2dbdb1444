"""Benchmark of the closed loop: real-time factor of the standard 1-second step scenario, compiled beside portable.

Run:  .venv/bin/python bench/bench_servo.py [--repeats 5] [--objective 100X]

Real-time factor = simulated seconds per wall second, of the whole run (feature
selection on frame 0 included; the parts are built beforehand: kernels and FMU built,
FMU loaded, scene rasterized) and of the per-frame loop alone, for full 640x480
frames (goal >= 40x) and ROI mode (goal >= 150x for the frame loop, 0.22 ms per
frame, and >= 100x for the whole run), with the median cost per frame of each part
(FMU, render, track, control; render includes the tracker's window_array() call)
and the tracker's coarse searches per frame. Printed beside baselines run in the
same process, the configurations interleaved: each loop on the portable code of every
kernel (microservo.native's wrappers all portable: the tracker's frame step, the
Lucas-Kanade loop and the SSD search in numpy/OpenCV, the camera's window render and
noise draws, the FMU's per-point calls from Python; the same results, bit for bit: the
script checks the positions), the same ROI loop with the tracker's prediction-first LK
off (the coarse SSD search for every feature in every frame), the bare FMU loop alone
(one set/doStep/get per frame, no vision) and cv2.matchTemplate of five 16x16 templates
over a full frame, the plain way to find five features with no tracker state.

On a shared machine the in-process baselines are the fair comparison.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import _paths
import numpy as np


def loop_rtf(render: str, objective: str, samples: int, lk_first: bool = True, portable: bool = False) -> tuple:
    """(RTF of the whole run, median part timings, RTF of the frame loop, coarse searches per frame, the
    tracked positions); ``portable``: every kernel on its portable code (module docstring)."""
    from contextlib import nullcontext

    from microservo.cosim import scenario
    from microservo.cosim.loop.master import Master

    sc = scenario.load(None, [f"optics.objective={objective}", f"run.render={render}",
                              f"run.stage_samples_per_frame={samples}"])
    with Master(sc) as m, (_paths.portable(*_paths.ALL) if portable else nullcontext()):
        m.tracker.lk_first = lk_first
        m.camera.render(np.zeros(4), 0)  # rasterize the scene once, outside the timing
        t0 = time.perf_counter()
        run = m.run()
        wall = time.perf_counter() - t0
        coarse = m.tracker.coarse_searches / len(run.vision.t_s)
    return (run.vision.t_s[-1] / wall, run.timings_s, (len(run.vision.t_s) / 30) / run.timings_s["loop_s"],
            coarse, np.asarray(run.vision.features_px))


def fmu_only_rtf(frames: int = 301) -> float:
    from microservo.fmus.stage import StageFMU

    with StageFMU() as st:
        t0 = time.perf_counter()
        for _ in range(frames):
            st.step(1 / 30, v_cmd=np.zeros(4))
        return (frames / 30) / (time.perf_counter() - t0)


def match_template_ms(repeats: int = 50) -> float:
    import cv2

    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (480, 640), dtype=np.uint8)
    temps = [frame[100 + 40 * i:116 + 40 * i, 200:216].copy() for i in range(5)]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for t in temps:
            cv2.minMaxLoc(cv2.matchTemplate(frame, t, cv2.TM_SQDIFF))
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--objective", default="100X")
    args = ap.parse_args(argv)
    _paths.prepare("portable rows: every kernel's portable code")
    cpu = next((l.split(":", 1)[1].strip() for l in Path("/proc/cpuinfo").read_text().splitlines()
                if l.startswith("model name")), platform.processor())
    print(f"machine: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"objective {args.objective}, medians of {args.repeats} runs of the 1 s step (31 frames)")
    # (render, stage samples per frame, prediction-first LK, portable, goal)
    configs = [("full", 10, True, False, ">= 40x"), ("full", 1, True, False, ">= 40x"),
               ("full", 10, True, True, "baseline"), ("roi", 10, True, False, ">= 150x / 100x"),
               ("roi", 1, True, False, ">= 150x / 100x"), ("roi", 10, True, True, "baseline"),
               ("roi", 10, False, False, "baseline")]
    results = {c: [] for c in configs}
    for i in range(args.repeats):  # configurations interleaved (reversed every other round), so a change of
        for c in (configs if i % 2 == 0 else configs[::-1]):  # load hits them alike
            results[c].append(loop_rtf(c[0], args.objective, c[1], lk_first=c[2], portable=c[3]))
    positions = {c[:4]: res[0][4] for c, res in results.items()}
    for render in ("full", "roi"):
        if not np.array_equal(positions[(render, 10, True, False)], positions[(render, 10, True, True)],
                              equal_nan=True):
            raise SystemExit(f"{render}: the compiled and the portable loop tracked different positions")
    rows = []
    for (render, samples, lk_first, portable, goal), res in results.items():
        rtf = statistics.median(r[0] for r in res)
        rtf_loop = statistics.median(r[2] for r in res)
        parts = {k: statistics.median(r[1][k] for r in res) * 1e6 for k in ("fmu", "render", "track", "control")}
        name = (f"{render}, {samples} stage sample(s)/frame" + ("" if lk_first else ", coarse search always")
                + (", portable" if portable else ""))
        rows.append([name, f"{rtf:.1f}x", f"{rtf_loop:.1f}x", f"{1e3 / 30 / rtf_loop:.3f}", goal,
                     *(f"{parts[k]:.0f}" for k in ("fmu", "render", "track", "control")),
                     f"{statistics.median(r[3] for r in res):.2f}"])
    from microservo.cosim.output.terminal import format_table

    print(format_table(["loop", "RTF whole run", "RTF frame loop", "ms/frame", "goal (loop / whole)", "fmu µs",
                        "render µs", "track µs", "control µs", "coarse/frame"], rows))
    by = {(c[0], c[1], c[2], c[3]): statistics.median(r[2] for r in res) for c, res in results.items()}
    ms = {k: 1e3 / 30 / v for k, v in by.items()}
    print(f"frame loop, compiled vs portable (same process, the same positions): ROI "
          f"{ms[('roi', 10, True, False)]:.3f} vs {ms[('roi', 10, True, True)]:.3f} ms per frame, "
          f"{by[('roi', 10, True, False)] / by[('roi', 10, True, True)]:.2f}x faster; full frames "
          f"{ms[('full', 10, True, False)]:.3f} vs {ms[('full', 10, True, True)]:.3f} ms, "
          f"{by[('full', 10, True, False)] / by[('full', 10, True, True)]:.2f}x")
    print()
    print(format_table(["baseline (same process)", "median"],
                       [["FMU alone, 1 doStep per frame: real-time factor", f"{fmu_only_rtf():.0f}x"],
                        ["cv2.matchTemplate, 5 templates over a full frame, ms", f"{match_template_ms():.2f}"]]))


if __name__ == "__main__":
    main()
