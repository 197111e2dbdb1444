"""Benchmark of depth from focus on the file serration at 100X (the paper's Figure 6), compiled beside portable.

Run:  .venv/bin/python bench/bench_dfd.py [--repeats 3] [--seed 1] [--timing-runs 5] [--figure6 5] [--natural PARTS]

A 30-frame 640x480 focal stack of the serration scene (ridge 220 µm tall), acquired
through the stage FMU's Z position moves in steps of the depth of field Δ (8.6 µm),
rendered by the camera with read noise σ = 2 grey levels (shot noise off), seeded.

Figures, each printed as a table:
  * time per focus measure over the whole stack and per interpolation (medians of
    ``--timing-runs``), beside a plain cv2.GaussianBlur (σ = 2 px) over the same stack
    as the baseline, and the whole depth map (fft + gaussian) against the 0.2 s goal;
  * the fft measure's patch grid by the process's backend (one C call per thread,
    microservo.native.fft_grid, where the compiled backend is in use) beside its portable numpy sums
    (``fft_grid`` portable; the same values, checked) and beside the same transform by float32 matrix
    products through numpy's BLAS (tests/reference.py's fft_grid_blas), alternating in the same process;
  * the depth maps, stack models and the fft measure against their plain implementations, kept as
    references (tests/reference.py), timed in the same process, alternating (the fft measure's
    separable transform against its FFT: not the bits, float32 rounding; the largest relative
    difference printed);
  * with ``--figure6 R``: the paper's Figure 6 experiment (``dfd_experiment(out, R)``, in-process) with
    the fft measure and with its FFT reference, alternately, CPU and wall time, and how far the table
    moves (largest difference per column);
  * accuracy per measure x interpolation: coverage, RMS depth error against the scene's
    ground truth over reliable pixels (µm and units of Δ; goal <= 0.1 Δ with Gaussian
    interpolation), bias, and repeatability: per-pixel standard deviation over
    ``--repeats`` stacks with different camera seeds, as an RMS over the pixels reliable
    in every stack (goal <= 1 µm; the paper reports about 8 µm).
Rendering is not timed in the depth-map figures (it is printed once, for context). The natural
textures need scikit-image (the project's ``bench`` extra).

Natural textures (``--natural``, on by default; bench/natural_textures.py): the tuned and the
held-out scikit-image textures on a smooth surface 40 µm deep, 100X, 16 frames in steps of Δ
from 3 Δ below the lowest point (the surface in the stack's lower quarter: not symmetric about
it), read noise σ = 2, with both PSFs. A pixel is *textured* when its window's in-focus,
noise-free band energy (the fft measure of the in-focus frame) is at least the mean band energy
of the noise alone. Per texture and PSF: the textured fraction; the share of the textured
pixels the map keeps and their RMS error (Δ) with the noise rule (``depth_from_stack``, its
default significance) beside the contrast rule (no noise model: the in-process baseline); the mean
and RMS of the reported σ, and the error over them (honest: within 1.5). Goals:
>= 80 % of the textured pixels kept, RMS <= 0.1 Δ, error / mean σ within 1.5.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

import _paths
import cv2
import numpy as np

from microservo.controllers.projection import part_from_pixels
from microservo.cosim.experiments import figure6
from microservo.cosim.loop.focal_stack import acquire_focal_stack, default_z_positions
from microservo.cosim.microscope.camera import Camera
from microservo.cosim.microscope.optics import objective
from microservo.cosim.microscope.scene import file_serration
from microservo.cosim.output.terminal import format_table
from microservo.cosim.vision.depth import (
    INTERPOLATIONS,
    depth_errors,
    depth_from_focus,
    depth_maps,
    stack_model,
    stack_shared,
)
from microservo.cosim.vision.focus import METHODS, _fft_measure, as_stack, focus_measure
from microservo.fmus.stage import StageFMU
from microservo.native import fft_grid

_paths.use_tests_folder()
from reference import depth_from_focus_reference, fft_grid_blas, focus_measure_fft_reference  # noqa: E402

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


def paired_times(cases: dict, runs: int) -> dict:
    """Median seconds of each of ``cases`` (name -> callable), ``runs`` rounds alternating between them."""
    def timed(fn):
        def run():
            t0 = time.perf_counter()
            fn()
            return [time.perf_counter() - t0]
        return run

    got = _paths.alternating({name: timed(fn) for name, fn in cases.items()}, runs)
    return {name: statistics.median(ts) for name, ts in got.items()}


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
    ap.add_argument("--natural", default="tuned,held-out",
                    help="natural-texture parts to measure ('' = none; default tuned,held-out)")
    ap.add_argument("--skip-serration", action="store_true", help="only the natural textures")
    ap.add_argument("--figure6", type=int, default=0, metavar="R",
                    help="also time Figure 6 (R stacks) with the fft measure and with its FFT reference")
    args = ap.parse_args(argv)
    _paths.prepare("portable rows: the fft focus measure's patch grid")
    if args.figure6:
        figure6_against_reference(args.figure6)
    if args.skip_serration:
        return natural(args.natural)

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

    def whole_noise():
        f = focus_measure(fs0.frames, "fft", window_px=WINDOW_PX, optics=optics)
        model = stack_model(fs0.frames, "fft", measures=f, window_px=WINDOW_PX, optics=optics)
        return depth_from_focus(f, fs0.z_encoder_m, "gaussian", method="fft", border_px=WINDOW_PX // 2, **model)

    t_whole = median_time(whole, runs)
    rows.append(["whole depth map: fft + gaussian, contrast mask (goal <= 200 ms)", t_whole * 1e3, t_whole / base])
    t_noise = median_time(whole_noise, runs)
    rows.append(["whole depth map: fft + gaussian, noise mask, σ map, slope correction", t_noise * 1e3,
                 t_noise / base])
    print(f"Timing, {N_FRAMES} frames of 640x480, medians of {runs} runs")
    print(format_table(["step", "median (ms)", "x baseline"], rows))
    print()

    # ---------------------------------------------------------------- the fft grid: compiled beside portable
    f = measures["fft"]

    def fft_measure():
        return focus_measure(fs0.frames, "fft", window_px=WINDOW_PX, optics=optics)

    def fft_measure_portable():
        with _paths.portable(fft_grid):
            return fft_measure()

    if not np.array_equal(fft_measure_portable(), f):
        raise SystemExit("the fft measure differs between the compiled and the portable patch grid")
    t = paired_times({"compiled": fft_measure, "portable": fft_measure_portable,
                      "blas": lambda: _fft_measure(as_stack(fs0.frames), WINDOW_PX, None, optics, None,
                                                   fft_grid_blas)}, runs)
    rows = [["fft focus measure, patch grid by the process's backend", t["compiled"] * 1e3, 1.0],
            ["fft focus measure, portable patch grid (numpy)", t["portable"] * 1e3, t["portable"] / t["compiled"]],
            ["fft focus measure, BLAS products (tests/reference.py fft_grid_blas)", t["blas"] * 1e3,
             t["blas"] / t["compiled"]]]
    print(f"The fft measure's patch grid, compiled ({fft_grid.available() and 'in use' or 'not in use'}) beside "
          f"portable (the same values) and the BLAS products, {N_FRAMES} frames, medians of {runs} alternating "
          f"runs")
    print(format_table(["step", "median (ms)", "x compiled"], rows))
    print(f"compiled vs portable: {t['compiled'] * 1e3:.1f} vs {t['portable'] * 1e3:.1f} ms, "
          f"{t['portable'] / t['compiled']:.2f}x")
    print()

    # ---------------------------------------------------------------- against the plain implementations
    model = stack_model(fs0.frames, "fft", measures=f, window_px=WINDOW_PX, optics=optics)
    kw = dict(method="fft", border_px=WINDOW_PX // 2)
    rows = []
    for label, new, old in (
            ("fft focus measure (separable transform / FFT per patch)",
             lambda: focus_measure(fs0.frames, "fft", window_px=WINDOW_PX, optics=optics),
             lambda: focus_measure_fft_reference(fs0.frames, window_px=WINDOW_PX, optics=optics)),
            ("depth_from_focus gaussian, contrast mask",
             lambda: depth_from_focus(f, fs0.z_encoder_m, "gaussian", **kw),
             lambda: depth_from_focus_reference(f, fs0.z_encoder_m, "gaussian", **kw)),
            ("depth_from_focus gaussian, noise mask, σ map, slope correction",
             lambda: depth_from_focus(f, fs0.z_encoder_m, "gaussian", **kw, **model),
             lambda: depth_from_focus_reference(f, fs0.z_encoder_m, "gaussian", **kw, **model)),
            ("all 3 interpolations, noise mask (depth_maps / 3 x reference)",
             lambda: depth_maps(f, fs0.z_encoder_m, **kw, **model),
             lambda: [depth_from_focus_reference(f, fs0.z_encoder_m, it, **kw, **model) for it in INTERPOLATIONS]),
            ("all 3, depth and reliability only (detail=False, as Figure 6 scores them)",
             lambda: depth_maps(f, fs0.z_encoder_m, **kw, **model, detail=False),
             lambda: [depth_from_focus_reference(f, fs0.z_encoder_m, it, **kw, **model) for it in INTERPOLATIONS]),
            ("stack model of 5 measures (shared draws / per measure)",
             lambda: [stack_model(fs0.frames, m, measures=measures[m], window_px=WINDOW_PX, optics=optics,
                                  shared=sh) for sh in [stack_shared(fs0.frames)] for m in METHODS],
             lambda: [stack_model(fs0.frames, m, measures=measures[m], window_px=WINDOW_PX, optics=optics)
                      for m in METHODS])):
        t = paired_times({"new": new, "old": old}, runs)
        rows.append([label, t["new"] * 1e3, t["old"] * 1e3, t["old"] / t["new"]])
    ref_f = focus_measure_fft_reference(fs0.frames, window_px=WINDOW_PX, optics=optics)
    rel = float(np.max(np.abs(f - ref_f) / np.maximum(ref_f, 1e-30)))
    print("Against the plain implementations in the same process (tests/reference.py; the same maps bit for "
          f"bit; the fft measure within {rel:.2g} relative of its FFT reference), medians of {runs} alternating "
          f"runs")
    print(format_table(["step", "microservo (ms)", "reference (ms)", "reference / microservo"], rows))
    print()

    # ---------------------------------------------------------------- accuracy and repeatability
    rows = []
    for m in METHODS:
        per_stack = [measures[m]] + [focus_measure(fs.frames, m, window_px=WINDOW_PX, optics=optics)
                                     for fs in stacks[1:]]
        for it in INTERPOLATIONS:
            dms = [depth_from_focus(f, fs.z_encoder_m, it, method=m, border_px=WINDOW_PX // 2,
                                    **stack_model(fs.frames, m, measures=f, window_px=WINDOW_PX, optics=optics))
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
    print()
    return natural(args.natural)


def figure6_against_reference(repeats: int, rounds: int = 2) -> None:
    """Figure 6 in this process with the fft measure and with its FFT reference (alternating, ``rounds``
    each after a warm-up of one stack), CPU and wall medians, and the table's largest moves."""
    def reference_measure(stack, method, **kw):
        if method == "fft":
            return focus_measure_fft_reference(stack, **{k: v for k, v in kw.items() if k != "sml_threshold"})
        return focus_measure(stack, method, **kw)

    with tempfile.TemporaryDirectory() as tmp:
        figure6.stack_result(1, False, ("fft",), ("gaussian",))  # warm-up: imports, the scene's raster
        times, tables = {"microservo": [], "reference": []}, {}
        for _ in range(rounds):
            for label in ("microservo", "reference"):
                patch = mock.patch.object(figure6, "focus_measure", reference_measure) if label == "reference" \
                    else mock.patch.object(figure6, "focus_measure", focus_measure)
                with patch:
                    c0, t0 = time.process_time(), time.perf_counter()
                    r = figure6.dfd_experiment(Path(tmp) / label, repeats)
                    times[label].append((time.process_time() - c0, time.perf_counter() - t0))
                tables[label] = r["table"]
    rows = []
    for label in ("microservo", "reference"):
        cpu = statistics.median(t[0] for t in times[label])
        wall = statistics.median(t[1] for t in times[label])
        rows.append([f"dfd_experiment(out, {repeats}), fft measure: {label}", cpu, wall])
    print(f"Figure 6 alone, in-process, medians of {rounds}")
    print(format_table(["run", "CPU (s)", "wall (s)"], rows))
    keys = [k for k, v in tables["microservo"][0].items() if isinstance(v, float)]
    moves = []
    for k in keys:
        d = [abs(a[k] - b[k]) for a, b in zip(tables["microservo"], tables["reference"])]
        rel = [abs(a[k] - b[k]) / abs(b[k]) if b[k] else 0.0 for a, b in zip(tables["microservo"], tables["reference"])]
        moves.append([k, max(d), max(rel)])
    print("How far the table moves (every measure x interpolation; fft rows only can move)")
    print(format_table(["column", "largest |difference|", "largest relative"], moves))
    print()


def natural(parts: str) -> int:
    """The natural-texture table (module docstring)."""
    if not parts:
        return 0

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import natural_textures as nt

    names = [n for p in parts.split(",") for n in (nt.TUNED if p == "tuned" else nt.HELD_OUT)]
    rng = np.random.default_rng(5)
    rows, pooled = [], {}
    for name in names:
        for psf in ("gaussian", "pupil"):
            t0 = time.perf_counter()
            frames, z, truth, clean, o = nt.focal_stack(name, psf, 1, n_frames=16)
            t_render = time.perf_counter() - t0
            delta = o.depth_of_field_m
            floor = float(np.mean(focus_measure(rng.normal(100.0, 2.0, (1,) + clean.shape), "fft",
                                                window_px=WINDOW_PX, optics=o)))
            clean_f = focus_measure(clean[None], "fft", window_px=WINDOW_PX, optics=o)[0]
            inner = np.zeros(clean.shape, bool)
            b = WINDOW_PX // 2
            inner[b:-b, b:-b] = True
            tex = (clean_f >= floor) & inner
            f = focus_measure(frames, "fft", window_px=WINDOW_PX, optics=o)
            t0 = time.perf_counter()
            model = stack_model(frames, "fft", measures=f, window_px=WINDOW_PX, optics=o)
            new = depth_from_focus(f, z, "gaussian", method="fft", border_px=b, **model)
            t_map = time.perf_counter() - t0
            old = depth_from_focus(f, z, "gaussian", method="fft", border_px=b)
            e_new = (new.depth_m - truth)[new.reliable] / delta
            e_old = (old.depth_m - truth)[old.reliable] / delta
            sig = new.sigma_m[new.reliable] / delta
            rms = float(np.sqrt(np.mean(e_new ** 2)))
            key = (nt.PART[name], psf)
            acc = pooled.setdefault(key, {"e": [], "s": [], "kept": 0, "tex": 0, "e_old": [], "kept_old": 0})
            acc["e"].append(e_new)
            acc["s"].append(sig)
            acc["e_old"].append(e_old)
            acc["kept"] += int((new.reliable & tex).sum())
            acc["kept_old"] += int((old.reliable & tex).sum())
            acc["tex"] += int(tex.sum())
            rows.append([name, nt.PART[name], psf, f"{tex.mean():.0%}", f"{(new.reliable & tex).sum() / tex.sum():.1%}",
                         round(rms, 4), round(float(sig.mean()), 4), round(rms / float(sig.mean()), 2),
                         round(rms / float(np.sqrt(np.mean(sig ** 2))), 2),
                         f"{(old.reliable & tex).sum() / tex.sum():.1%}", round(float(np.sqrt(np.mean(e_old ** 2))), 4),
                         round(t_render, 2), round(t_map, 2)])
            print(f"  {name} {psf} done", file=sys.stderr, flush=True)
    print("Natural textures at 100X, 16 frames, σ = 2 grey, fft + gaussian (RMS and σ in units of Δ); "
          "baseline: the contrast mask")
    print(format_table(["texture", "part", "psf", "textured", "kept/textured", "RMS Δ", "mean σ Δ", "RMS/mean σ",
                        "RMS/RMS σ", "baseline kept", "baseline RMS Δ", "render s", "map s"], rows))
    rows = []
    for (part, psf), acc in pooled.items():
        e, s_, eo = np.concatenate(acc["e"]), np.concatenate(acc["s"]), np.concatenate(acc["e_old"])
        rms = float(np.sqrt(np.mean(e ** 2)))
        rows.append([part, psf, f"{acc['kept'] / acc['tex']:.1%}", round(rms, 4), round(float(s_.mean()), 4),
                     round(rms / float(s_.mean()), 2), round(rms / float(np.sqrt(np.mean(s_ ** 2))), 2),
                     f"{acc['kept_old'] / acc['tex']:.1%}", round(float(np.sqrt(np.mean(eo ** 2))), 4)])
    print("pooled per part and PSF")
    print(format_table(["part", "psf", "kept/textured", "RMS Δ", "mean σ Δ", "RMS/mean σ", "RMS/RMS σ",
                        "baseline kept", "baseline RMS Δ"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
