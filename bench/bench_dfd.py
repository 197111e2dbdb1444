"""Benchmark of depth from focus on the file serration at 100X (the paper's Figure 6).

Run:  .venv/bin/python bench/bench_dfd.py [--repeats 3] [--seed 1] [--timing-runs 5]

A 30-frame 640x480 focal stack of the serration scene (ridge 220 µm tall), acquired
through the stage FMU's Z position moves in steps of the depth of field Δ (8.6 µm),
rendered by the camera with read noise σ = 2 grey levels (shot noise off), seeded.

Figures, each printed as a table:
  * time per focus measure over the whole stack and per interpolation (medians of
    ``--timing-runs``), beside a plain cv2.GaussianBlur (σ = 2 px) over the same stack
    as the baseline, and the whole depth map (fft + gaussian) against the 0.5 s goal;
  * accuracy per measure x interpolation: coverage, RMS depth error against the scene's
    ground truth over reliable pixels (µm and units of Δ; goal <= 0.1 Δ with Gaussian
    interpolation), bias, and repeatability: per-pixel standard deviation over
    ``--repeats`` stacks with different camera seeds, as an RMS over the pixels reliable
    in every stack (goal <= 1 µm; the paper reports about 8 µm).
Rendering is not timed in the depth-map figures (it is printed once, for context).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import cv2
import numpy as np

from microservo.controllers.projection import part_from_pixels
from microservo.cosim.loop.focal_stack import acquire_focal_stack, default_z_positions
from microservo.cosim.microscope.camera import Camera
from microservo.cosim.microscope.optics import objective
from microservo.cosim.microscope.scene import file_serration
from microservo.cosim.output.terminal import format_table
from microservo.cosim.vision.depth import INTERPOLATIONS, depth_errors, depth_from_focus
from microservo.cosim.vision.focus import METHODS, focus_measure
from microservo.fmus.stage import StageFMU

WINDOW_PX = 15
N_FRAMES = 30
Z_START_M = -235e-6  # heights 15..220 µm in view are in focus at Z = -h: interior peaks


def median_time(fn, runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def truth_stage_z(optics, scene, pose, focus_z_m: float = 0.0) -> np.ndarray:
    """Stage z of best focus per pixel: a point at height h is in focus at Z = focus_z - h."""
    w, h = optics.image_size
    cols, rows = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    pp = part_from_pixels(np.stack([cols, rows], -1), pose, optics.magnification, optics.pixel_pitch_m,
                          optics.image_size)
    return focus_z_m - scene.height_at(pp[..., 0], pp[..., 1])


def acquire(optics, scene, seed: int):
    camera = Camera(optics, scene, seed=seed, read_noise_grey=2.0, full_well_e=None)
    with StageFMU() as stage:
        z = default_z_positions(optics, N_FRAMES, z_start_m=Z_START_M)
        return acquire_focal_stack(stage, camera, z)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="stacks with different camera seeds (default 3)")
    ap.add_argument("--seed", type=int, default=1, help="first camera seed (default 1)")
    ap.add_argument("--timing-runs", type=int, default=5, help="runs per timing median (default 5)")
    args = ap.parse_args(argv)

    optics = objective("100X")
    scene = file_serration(seed=0)
    delta = optics.depth_of_field_m
    seeds = [args.seed + i for i in range(max(1, args.repeats))]

    stacks = []
    for s in seeds:
        t0 = time.perf_counter()
        stacks.append(acquire(optics, scene, s))
        print(f"stack seed {s}: {N_FRAMES} frames {optics.image_size[0]}x{optics.image_size[1]} px rendered and "
              f"acquired in {time.perf_counter() - t0:.1f} s", flush=True)
    fs0 = stacks[0]
    truth = truth_stage_z(optics, scene, fs0.poses_true[0])
    print(f"Δ = {delta * 1e6:.2f} µm, encoder z {fs0.z_encoder_m[0] * 1e6:.2f} .. {fs0.z_encoder_m[-1] * 1e6:.2f} µm, "
          f"true surface in focus at {truth.min() * 1e6:.1f} .. {truth.max() * 1e6:.1f} µm, window {WINDOW_PX} px, "
          f"seeds {seeds}\n")

    # ---------------------------------------------------------------- timing
    frames_f32 = fs0.frames.astype(np.float32)
    runs = args.timing_runs
    base = median_time(lambda: [cv2.GaussianBlur(f, (0, 0), 2.0) for f in frames_f32], runs)
    rows = [["baseline: cv2.GaussianBlur σ=2 px over the stack", base * 1e3, 1.0]]
    measures = {}
    for m in METHODS:
        t = median_time(lambda m=m: measures.__setitem__(m, focus_measure(fs0.frames, m, window_px=WINDOW_PX,
                                                                          optics=optics)), runs)
        rows.append([f"focus measure {m}", t * 1e3, t / base])
    for it in INTERPOLATIONS:
        t = median_time(lambda it=it: depth_from_focus(measures["fft"], fs0.z_encoder_m, it, method="fft",
                                                       border_px=WINDOW_PX // 2), runs)
        rows.append([f"depth_from_focus {it} (on fft measures)", t * 1e3, t / base])

    def whole():
        f = focus_measure(fs0.frames, "fft", window_px=WINDOW_PX, optics=optics)
        return depth_from_focus(f, fs0.z_encoder_m, "gaussian", method="fft", border_px=WINDOW_PX // 2)

    t_whole = median_time(whole, runs)
    rows.append(["whole depth map: fft + gaussian (goal <= 500 ms)", t_whole * 1e3, t_whole / base])
    print(f"Timing, {N_FRAMES} frames of 640x480, medians of {runs} runs")
    print(format_table(["step", "median (ms)", "x baseline"], rows))
    print()

    # ---------------------------------------------------------------- accuracy and repeatability
    rows = []
    for m in METHODS:
        per_stack = [measures[m]] + [focus_measure(fs.frames, m, window_px=WINDOW_PX, optics=optics)
                                     for fs in stacks[1:]]
        for it in INTERPOLATIONS:
            dms = [depth_from_focus(f, fs.z_encoder_m, it, method=m, border_px=WINDOW_PX // 2)
                   for f, fs in zip(per_stack, stacks)]
            errs = [depth_errors(dm.depth_m, truth, dm.reliable) for dm in dms]
            rms = float(np.sqrt(np.mean([e["rms_m"] ** 2 for e in errs])))
            bias = float(np.mean([e["bias_m"] for e in errs]))
            cov = float(np.mean([dm.coverage for dm in dms]))
            if len(dms) > 1:
                all_ok = np.logical_and.reduce([dm.reliable for dm in dms])
                stack_d = np.stack([dm.depth_m[all_ok] for dm in dms])
                rep = float(np.sqrt(np.mean(np.var(stack_d, axis=0, ddof=1))))
            else:
                rep = float("nan")
            rows.append([m, it, cov, rms * 1e6, rms / delta, bias * 1e6, rep * 1e6, rep / delta])
        del per_stack
    print(f"Accuracy against the scene's ground truth (reliable pixels, {len(stacks)} stack(s)); "
          f"goals with gaussian: RMS <= 0.1 Δ = {0.1 * delta * 1e6:.2f} µm, repeatability <= 1 µm")
    print(format_table(["measure", "interpolation", "coverage", "RMS (µm)", "RMS (Δ)", "bias (µm)",
                        "repeat. (µm)", "repeat. (Δ)"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
