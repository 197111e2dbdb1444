"""Benchmark: SSD tracker accuracy and speed beside two OpenCV baselines, same frames, one core.

Frames: the camera model (microservo.cosim.microscope.camera) looking at the electrostatic column through
each objective, read noise sigma = 2 grey levels (no shot noise, so sigma is exactly
2), the stage moved by random sub-pixel shifts uniform in +-8 px per axis (seeded).
Five features chosen automatically in frame 0, 16x16 templates. Truth: the
projection (microservo.controllers.projection) of the features' part points at each pose.

Methods, all searching around the frame-0 positions (no prediction of the shift):

* ``ssd+ic-lk``: microservo.cosim.vision.tracker.SSDTracker (matchTemplate in +-8 px, then
  inverse-compositional Lucas-Kanade), the default settings; its LK loop runs in the C kernel
  (microservo.cosim.vision.lk_native) where that gives the Python loop's bits.
* ``ssd+ic-lk, multi-call``: the same tracker with lean_native.enabled = False, the lean path before
  issue 14's sixth pass: the windows smoothed by ``cv2.GaussianBlur``, then the LK kernel, the acceptance
  rule in Python, the search kernel and the LK kernel again, each its own call (lean_native.reference);
  ours runs them in one call of microservo.cosim.vision.lean_native's kernel, reading the windows out of
  the frame (the script checks the positions are the same bits).
* ``ssd+ic-lk, matchTemplate search``: the same tracker with its coarse search on
  ``cv2.matchTemplate``'s single-precision surface (ssd.matchtemplate_search = True), the search
  before issue 14's fifth pass (its double-precision sums, all features in one C call,
  microservo.cosim.vision.ssd_native); the script prints the largest position difference.
* ``ssd+ic-lk, Python LK loop``: the same tracker with lk_native.enabled = False, the reference
  of the kernel (the same positions bit for bit: the script checks it) and the time before it
  (the tracker's lean path, SSDTracker._track_stack_lean, needs the kernel: this is the general path).
* ``matchTemplate+parabola``: cv2.matchTemplate TM_SQDIFF over the same window,
  then a 1-D parabola through the minimum and its neighbours, per axis.
* ``pyrLK``: cv2.calcOpticalFlowPyrLK, 16x16 window, 2 pyramid levels (reach
  > 8 px), called plainly on (frame 0, frame): it builds both pyramids per call
  (OpenCV's Python binding does not take prebuilt pyramids for both images).

Figures: RMS and max position error (px, over all frames, features and both axes)
and the median time per frame for the five features (ms), cv2.setNumThreads(1).
Goals: RMS <= 0.03 px (issue 3), median <= 0.15 ms (issue 14; 0.5 ms in issue 3).

    .venv/bin/python bench/bench_tracker.py [--frames 100] [--seed 0] [--objectives 20X,100X,200X,500X]
"""
from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np

from microservo.controllers.projection import part_from_pixels, project_part_points
from microservo.cosim.microscope.camera import Camera
from microservo.cosim.microscope.optics import objective
from microservo.cosim.microscope.scene import electrostatic_column
from microservo.cosim.output.terminal import format_table
from microservo.cosim.vision import lean_native, lk_native, ssd, ssd_native
from microservo.cosim.vision.tracker import SSDTracker

GOAL_RMS_PX = 0.03
GOAL_MS = 0.15
SHIFT_PX = 8.0
N_FEATURES = 5
TEMPLATE = 16
RADIUS = 8


def make_frames(name: str, n_frames: int, seed: int):
    """Frame 0, the shifted frames, their poses and the optics (seeded)."""
    opt = objective(name)
    cam = Camera(opt, electrostatic_column(seed), seed=seed, read_noise_grey=2.0, full_well_e=None)
    rng = np.random.default_rng(seed)
    pix = np.array(opt.object_pixel_m)
    shifts = rng.uniform(-SHIFT_PX, SHIFT_PX, (n_frames, 2))  # (d_col, d_row) px
    # Image +column is +X_T, image +row is -Y_T (microservo.controllers.projection).
    poses = [np.array([d[0] * pix[0], -d[1] * pix[1], 0.0, 0.0]) for d in shifts]
    f0 = cam.render(np.zeros(4), 0)
    frames = [cam.render(p, k + 1) for k, p in enumerate(poses)]
    return opt, f0, frames, poses


def truth_px(opt, pts0, poses):
    part = part_from_pixels(pts0, np.zeros(4), opt.magnification, opt.pixel_pitch_m, opt.image_size)
    return np.array([project_part_points(part, p, opt.magnification, opt.pixel_pitch_m, opt.image_size)[0]
                     for p in poses])


def run_ours(f0, frames, pts0):
    tr = SSDTracker(template_size=TEMPLATE, search_radius_px=RADIUS)
    tr.select(f0, pts0)
    out, ts = [], []
    for f in frames:
        t0 = time.perf_counter()
        r = tr.track(f, predicted=pts0)
        ts.append(time.perf_counter() - t0)
        out.append(r.positions)
    return np.array(out), ts


def _ours_with(module, flag: str, value: bool):
    """run_ours with ``module.flag`` set to ``value`` for the call (a reference path of the tracker)."""
    def run(f0, frames, pts0):
        before = getattr(module, flag)
        setattr(module, flag, value)
        try:
            return run_ours(f0, frames, pts0)
        finally:
            setattr(module, flag, before)
    return run


run_ours_multicall = _ours_with(lean_native, "enabled", False)
run_ours_matchtemplate = _ours_with(ssd, "matchtemplate_search", True)
run_ours_python_lk = _ours_with(lk_native, "enabled", False)


def _parabola(a, b, c):
    den = a - 2 * b + c
    return 0.5 * (a - c) / den if den > 0 else 0.0


def run_parabola(f0, frames, pts0):
    h = (TEMPLATE - 1) / 2.0
    tl0 = np.round(pts0 - h).astype(int)
    tmpls = [f0[y:y + TEMPLATE, x:x + TEMPLATE].copy() for x, y in tl0]
    offs = pts0 - (tl0 + h)
    out, ts = [], []
    for f in frames:
        t0 = time.perf_counter()
        pos = np.empty_like(pts0)
        for i, (x, y) in enumerate(tl0):
            x0, y0 = x - RADIUS - 1, y - RADIUS - 1
            win = f[y0:y0 + TEMPLATE + 2 * RADIUS + 2, x0:x0 + TEMPLATE + 2 * RADIUS + 2]
            s = cv2.matchTemplate(win, tmpls[i], cv2.TM_SQDIFF)
            _, _, (j, k), _ = cv2.minMaxLoc(s[1:-1, 1:-1])
            j, k = j + 1, k + 1
            dx = _parabola(s[k, j - 1], s[k, j], s[k, j + 1])
            dy = _parabola(s[k - 1, j], s[k, j], s[k + 1, j])
            pos[i] = (x0 + j + dx + h + offs[i, 0], y0 + k + dy + h + offs[i, 1])
        ts.append(time.perf_counter() - t0)
        out.append(pos)
    return np.array(out), ts


def run_klt(f0, frames, pts0):
    win, levels = (TEMPLATE, TEMPLATE), 2
    p0 = pts0.astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.001)
    out, ts = [], []
    for f in frames:
        t0 = time.perf_counter()
        p1, st, _ = cv2.calcOpticalFlowPyrLK(f0, f, p0, None, winSize=win, maxLevel=levels, criteria=crit)
        ts.append(time.perf_counter() - t0)
        out.append(np.where(st.reshape(-1, 1) == 1, p1.reshape(-1, 2), np.nan))
    return np.array(out, dtype=float), ts


MT_SEARCH = "ssd+ic-lk, matchTemplate search"
MULTI = "ssd+ic-lk, multi-call"
METHODS = [("ssd+ic-lk (ours)", run_ours), (MULTI, run_ours_multicall), (MT_SEARCH, run_ours_matchtemplate),
           ("ssd+ic-lk, Python LK loop", run_ours_python_lk),
           ("matchTemplate+parabola", run_parabola), ("pyrLK", run_klt)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--objectives", default="20X,100X,200X,500X")
    ap.add_argument("--repeats", type=int, default=3, help="timing passes over the frames (medians pooled)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    import os

    print(f"load average {os.getloadavg()[0]:.2f}; seed {args.seed}, {args.frames} frames per objective, shifts uniform +-{SHIFT_PX:g} px, "
          f"sigma = 2 grey, {N_FEATURES} features {TEMPLATE}x{TEMPLATE}, cv2 threads = {cv2.getNumThreads()}")
    rows = []
    same_mt = {}  # objective -> largest position difference from the matchTemplate search (px)
    for name in args.objectives.split(","):
        opt, f0, frames, poses = make_frames(name, args.frames, args.seed)
        pts0 = SSDTracker(template_size=TEMPLATE, search_radius_px=RADIUS).select(f0, n=N_FEATURES)
        truth = truth_px(opt, pts0, poses)
        times = {label: [] for label, _ in METHODS}
        ests = {}
        for _ in range(args.repeats):  # methods interleaved, so a change of load hits them alike;
            for label, fn in METHODS:  # each pass is the same frames, so errors repeat
                ests[label], ts = fn(f0, frames, pts0)
                times[label] += ts
        a, b = ests["ssd+ic-lk (ours)"], ests["ssd+ic-lk, Python LK loop"]
        if not np.array_equal(a, b, equal_nan=True):
            raise SystemExit(f"{name}: the C kernel's positions differ from the Python loop's")
        if not np.array_equal(a, ests[MULTI], equal_nan=True):
            raise SystemExit(f"{name}: the lean kernel's positions differ from the multi-call path's")
        same_mt[name] = float(np.nanmax(np.abs(a - ests[MT_SEARCH])))
        for label, _ in METHODS:
            est = ests[label]
            err = est - truth
            ok = np.isfinite(err).all(axis=(1, 2))
            rms = float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else float("nan")
            rows.append([name, label, rms, float(np.nanmax(np.abs(err))), int((~ok).sum()),
                         1e3 * float(np.median(times[label]))])
    print(format_table(["objective", "method", "rms_err_px", "max_err_px", "frames_failed", "median_ms/frame"], rows))
    ours = [r for r in rows if r[1] == "ssd+ic-lk (ours)"]
    ref = [r for r in rows if r[1] == "ssd+ic-lk, Python LK loop"]
    mt = [r for r in rows if r[1] == MT_SEARCH]
    multi = [r for r in rows if r[1] == MULTI]
    worst_rms, worst_ms = max(r[2] for r in ours), max(r[5] for r in ours)
    ratio = statistics.median(m[5] / o[5] for m, o in zip(mt, ours))
    print(f"ours: worst RMS {worst_rms:.4f} px (goal <= {GOAL_RMS_PX}), worst median {worst_ms:.3f} ms "
          f"(goal <= {GOAL_MS}); with the Python LK loop {max(r[5] for r in ref):.3f} ms, the same positions; "
          f"{lk_native.status()}")
    print(f"the multi-call path (before the sixth pass): {max(r[5] for r in multi):.3f} ms worst, ours "
          f"{statistics.median(m[5] / o[5] for m, o in zip(multi, ours)):.2f}x faster (median over objectives), "
          f"the same positions; lean kernel: {lean_native.status()}")
    print(f"the matchTemplate search (before the fifth pass): {max(r[5] for r in mt):.3f} ms worst, ours {ratio:.2f}x "
          f"faster (median over objectives); largest position difference {max(same_mt.values()):.3g} px; "
          f"SSD search: {ssd_native.status()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
