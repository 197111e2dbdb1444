"""Benchmark: SSD tracker accuracy and speed, compiled beside portable, and beside two OpenCV baselines, same frames, one core.

Frames: the camera model (microservo.cosim.microscope.camera) looking at the electrostatic column through
each objective, read noise sigma = 2 grey levels (no shot noise, so sigma is exactly
2), the stage moved by random sub-pixel shifts uniform in +-8 px per axis (seeded).
Five features chosen automatically in frame 0, 16x16 templates. Truth: the
projection (microservo.controllers.projection) of the features' part points at each pose.

Methods, all searching around the frame-0 positions (no prediction of the shift), in the same process,
the rounds interleaved:

* ``ssd+ic-lk (ours)``: microservo.cosim.vision.tracker.SSDTracker (coarse SSD search in +-8 px, then
  inverse-compositional Lucas-Kanade), the default settings, with the process's backends: where the
  compiled one is in use, the whole frame step in one C call (microservo.native.track_step), reading the
  windows out of the frame.
* ``ssd+ic-lk, separate kernel calls``: the same tracker with the frame step's portable body
  (``track_step`` portable): the windows smoothed by ``cv2.GaussianBlur``, the Lucas-Kanade kernel
  (microservo.native.lk_translation), the acceptance rule in Python, the search kernel
  (microservo.native.ssd_search) and the Lucas-Kanade kernel again, each its own call.
* ``ssd+ic-lk, portable LK loop``: also the Lucas-Kanade loop in numpy/OpenCV (``lk_translation``
  portable), the search still compiled.
* ``ssd+ic-lk, portable``: the tracker's portable code throughout (``track_step``, ``lk_translation`` and
  ``ssd_search`` portable): the reference of the compiled path. The script checks that all four give
  the same positions bit for bit.
* ``ssd+ic-lk, matchTemplate search``: the separate-calls path with its coarse search on
  ``cv2.matchTemplate``'s single-precision surface (:func:`microservo.cosim.vision.ssd.
  coarse_minimum_matchtemplate` of each feature, patched in here for ``ssd.coarse_minima``) instead of
  the double-precision sums of the tracker's search; the script prints the largest position difference.
* ``matchTemplate+parabola``: cv2.matchTemplate TM_SQDIFF over the same window,
  then a 1-D parabola through the minimum and its neighbours, per axis.
* ``pyrLK``: cv2.calcOpticalFlowPyrLK, 16x16 window, 2 pyramid levels (reach
  > 8 px), called plainly on (frame 0, frame): it builds both pyramids per call
  (OpenCV's Python binding does not take prebuilt pyramids for both images).

Figures: RMS and max position error (px, over all frames, features and both axes)
and the median time per frame for the five features (ms), cv2.setNumThreads(1).
Goals: RMS <= 0.03 px, median <= 0.15 ms per frame.

    .venv/bin/python bench/bench_tracker.py [--frames 100] [--seed 0] [--objectives 20X,100X,200X,500X] [--repeats 3]
"""
from __future__ import annotations

import argparse
import statistics
import time
from unittest import mock

import _paths
import cv2
import numpy as np

from microservo.controllers.projection import part_from_pixels, project_part_points
from microservo.cosim.microscope.camera import Camera
from microservo.cosim.microscope.optics import objective
from microservo.cosim.microscope.scene import electrostatic_column
from microservo.cosim.output.terminal import format_table
from microservo.cosim.vision import ssd
from microservo.cosim.vision.tracker import SSDTracker
from microservo.native import lk_translation, ssd_search, track_step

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


def matchtemplate_minima(patches, templates, which, border_px):
    """:func:`ssd.coarse_minima`'s answer by ``cv2.matchTemplate``'s surface: each feature's
    :func:`ssd.coarse_minimum_matchtemplate` (the template centres, (M, 2))."""
    which = np.asarray(which, dtype=np.int64).reshape(-1)
    return np.array([ssd.coarse_minimum_matchtemplate(p, templates[i], border_px)
                     for p, i in zip(patches, which.tolist())], dtype=float).reshape(-1, 2)


def _ours_with(*wrappers, search=None):
    """run_ours with the kernels ``wrappers`` on their portable bodies (and ``ssd.coarse_minima`` replaced
    by ``search``, where given) for the call."""
    def run(f0, frames, pts0):
        with _paths.portable(*wrappers):
            if search is None:
                return run_ours(f0, frames, pts0)
            with mock.patch.object(ssd, "coarse_minima", search):
                return run_ours(f0, frames, pts0)
    return run


run_ours_calls = _ours_with(track_step)
run_ours_portable_lk = _ours_with(track_step, lk_translation)
run_ours_portable = _ours_with(track_step, lk_translation, ssd_search)
run_ours_matchtemplate = _ours_with(track_step, search=matchtemplate_minima)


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


OURS = "ssd+ic-lk (ours)"
CALLS = "ssd+ic-lk, separate kernel calls"
PORTABLE_LK = "ssd+ic-lk, portable LK loop"
PORTABLE = "ssd+ic-lk, portable"
MT_SEARCH = "ssd+ic-lk, matchTemplate search"
METHODS = [(OURS, run_ours), (CALLS, run_ours_calls), (PORTABLE_LK, run_ours_portable_lk),
           (PORTABLE, run_ours_portable), (MT_SEARCH, run_ours_matchtemplate),
           ("matchTemplate+parabola", run_parabola), ("pyrLK", run_klt)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--objectives", default="20X,100X,200X,500X")
    ap.add_argument("--repeats", type=int, default=3, help="timing rounds over the frames (medians pooled)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)

    _paths.prepare("portable rows: the tracker's frame step (separate kernel calls), and the Lucas-Kanade "
                   "loop and the SSD search with it")
    print(f"seed {args.seed}, {args.frames} frames per objective, shifts "
          f"uniform +-{SHIFT_PX:g} px, sigma = 2 grey, {N_FEATURES} features {TEMPLATE}x{TEMPLATE}, cv2 threads = "
          f"{cv2.getNumThreads()}, {args.repeats} timing round(s)")
    rows = []
    same_mt = {}  # objective -> largest position difference from the matchTemplate search (px)
    for name in args.objectives.split(","):
        opt, f0, frames, poses = make_frames(name, args.frames, args.seed)
        pts0 = SSDTracker(template_size=TEMPLATE, search_radius_px=RADIUS).select(f0, n=N_FEATURES)
        truth = truth_px(opt, pts0, poses)
        ests = {}

        def case(label, fn):
            def run():
                ests[label], ts = fn(f0, frames, pts0)
                return ts
            return run

        # methods interleaved (reversed every other round), so a change of load hits them alike; each
        # round is the same frames, so errors repeat
        times = _paths.alternating({label: case(label, fn) for label, fn in METHODS}, args.repeats)
        a = ests[OURS]
        for label in (CALLS, PORTABLE_LK, PORTABLE):
            if not np.array_equal(a, ests[label], equal_nan=True):
                raise SystemExit(f"{name}: the positions of {label!r} differ from those of {OURS!r}")
        same_mt[name] = float(np.nanmax(np.abs(a - ests[MT_SEARCH])))
        for label, _ in METHODS:
            est = ests[label]
            err = est - truth
            ok = np.isfinite(err).all(axis=(1, 2))
            rms = float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else float("nan")
            rows.append([name, label, rms, float(np.nanmax(np.abs(err))), int((~ok).sum()),
                         1e3 * float(np.median(times[label]))])
    print(format_table(["objective", "method", "rms_err_px", "max_err_px", "frames_failed", "median_ms/frame"], rows))
    by = {label: [r for r in rows if r[1] == label] for label, _ in METHODS}
    ours = by[OURS]

    def ratio(label):  # median over the objectives of (its median / ours)
        return statistics.median(m[5] / o[5] for m, o in zip(by[label], ours))

    worst_rms, worst_ms = max(r[2] for r in ours), max(r[5] for r in ours)
    print(f"ours: worst RMS {worst_rms:.4f} px (goal <= {GOAL_RMS_PX}), worst median {worst_ms:.3f} ms per frame "
          f"(goal <= {GOAL_MS})")
    print(f"compiled vs portable: {worst_ms:.3f} vs {max(r[5] for r in by[PORTABLE]):.3f} ms per frame worst, "
          f"ours {ratio(PORTABLE):.2f}x faster (median over objectives), the same positions")
    print(f"separate kernel calls: {max(r[5] for r in by[CALLS]):.3f} ms worst, ours {ratio(CALLS):.2f}x faster; "
          f"portable LK loop: {max(r[5] for r in by[PORTABLE_LK]):.3f} ms worst, ours {ratio(PORTABLE_LK):.2f}x "
          f"faster; the same positions")
    print(f"the matchTemplate search: {max(r[5] for r in by[MT_SEARCH]):.3f} ms worst, ours {ratio(MT_SEARCH):.2f}x "
          f"faster (median over objectives); largest position difference {max(same_mt.values()):.3g} px")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
