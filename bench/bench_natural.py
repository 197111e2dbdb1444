"""Benchmark: the tracker on natural textures it was not tuned on, beside OpenCV's pyrLK and findTransformECC.

Textures (bench/natural_textures.py): scikit-image's images, a tuned part (the only one any
setting was ever tried on) and a held-out part, each rendered at 100X with both defocus
PSFs (the Gaussian model and the pupil's OTF, in focus), 8 features chosen in frame 0
(Shi-Tomasi, 16x16 templates), σ = 2 grey levels of noise, 8-bit frames. Conditions:

* ``shift``: known sub-pixel Fourier shifts uniform in ±8 px per axis, a steady lamp;
* ``lamp``: the same shifts under lamp drift and flicker: per frame a gain uniform in
  0.8..1.2, an offset in ±10 grey levels and a spatial gradient of up to ±10 grey levels
  across the frame on each axis;
* ``rot+scale``: rotation uniform in ±10°, scale in ±5 % about the frame centre and
  shifts in ±4 px, under the same lamp (a quintic spline of the band-limited texture);
  the prediction is the truth ±1 px (as from the servo's command), the warp's state
  restarts from the selection every frame;
* ``lost``: half the frames occlude one feature's template with a flat grey patch, a
  quarter shift the whole scene so that one feature's template leaves the frame: the
  count of occluded/outside feature-frames flagged lost, and of those reported as a
  confident position (not lost) more than 1 px from the truth.

Methods, all searching around the frame-0 positions (no prediction) in shift and lamp, from the
true positions (the servo's prediction of its own motion) in lost, and from the truth ±1 px in
rot+scale:

* ``ssd`` / ``zncc``: microservo's SSDTracker with ``match = "ssd"`` (the default) or
  ``"zncc"`` (gain and bias compensated); ``zncc+sim``: with ``warp = "similarity"``;
  ``ssd, portable``: the ``ssd`` tracker on its portable numpy/OpenCV code (the kernels of the frame
  step, the Lucas-Kanade loop and the SSD search portable), in the same process: the same positions
  (checked), its time beside the process's backends;
* ``pyrLK``: cv2.calcOpticalFlowPyrLK, 16x16 window, 2 levels, its status flag;
* ``ECC``: cv2.findTransformECC per feature (MOTION_TRANSLATION; MOTION_AFFINE for
  rot+scale) of the frame-0 16x16 template in a window of ±10 px, started from the
  cv2.matchTemplate TM_CCOEFF_NORMED maximum, gaussFiltSize 1 (its best here), a feature
  lost when it raises or its correlation is under 0.8.

RMS over the feature-frames not flagged lost, both axes, px; ``lost`` the fraction
flagged; time per frame for the 8 features (ms, cv2.setNumThreads(1)). Goal:
held-out RMS <= 0.02 px at σ = 2 with lamp drift, a lost flag where a template leaves
the frame or is occluded.

    .venv/bin/python bench/bench_natural.py [--frames 40] [--seed 0] [--parts tuned,held-out]
        [--psfs gaussian,pupil] [--conditions shift,lamp,rot+scale,lost]

The textures need scikit-image (the project's ``bench`` extra).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _paths  # noqa: E402
from natural_textures import HELD_OUT, PART, TUNED, Renderer  # noqa: E402

from microservo.cosim.output.terminal import format_table  # noqa: E402
from microservo.cosim.vision.tracker import SSDTracker  # noqa: E402
from microservo.native import lk_translation, ssd_search, track_step  # noqa: E402

N_FEATURES = 8
T = 16
HALF = (T - 1) / 2.0
ECC_RADIUS = 10
ECC_MIN_CC = 0.8
GOAL_RMS_PX = 0.02
#: The tracker's kernels, portable in the ``ssd, portable`` rows.
TRACKER_KERNELS = (track_step, lk_translation, ssd_search)
PORTABLE = "ssd, portable"


def ours(match, warp=None, portable=False):
    def run(f0, frames, pts0, preds):
        if portable:
            with _paths.portable(*TRACKER_KERNELS):
                return ours(match, warp)(f0, frames, pts0, preds)
        tr = SSDTracker(match=match, warp=warp)
        tr.select(f0, pts0)
        est, lost, ts = [], [], []
        for f, p in zip(frames, preds):
            if warp is not None:
                tr._angles[:] = 0.0
                tr._scales[:] = 1.0
            t0 = time.perf_counter()
            r = tr.track(f, predicted=p)
            ts.append(time.perf_counter() - t0)
            est.append(r.positions)
            lost.append(r.lost)
        return np.array(est), np.array(lost), ts
    return run


def pyrlk(f0, frames, pts0, preds):
    p0 = pts0.astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.001)
    est, lost, ts = [], [], []
    for f, p in zip(frames, preds):
        t0 = time.perf_counter()
        p1, st, _ = cv2.calcOpticalFlowPyrLK(f0, f, p0, p.astype(np.float32).reshape(-1, 1, 2), winSize=(T, T),
                                             maxLevel=2, criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        ts.append(time.perf_counter() - t0)
        est.append(p1.reshape(-1, 2))
        lost.append(st.ravel() != 1)
    return np.array(est, float), np.array(lost), ts


def ecc(motion):
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-5)

    def run(f0, frames, pts0, preds):
        tl0 = np.round(pts0 - HALF).astype(int)
        tmpls = [f0[y:y + T, x:x + T].astype(np.float32) for x, y in tl0]
        offs = pts0 - (tl0 + HALF)
        est, lost, ts = [], [], []
        for f, pred in zip(frames, preds):
            t0 = time.perf_counter()
            pos = np.full_like(pts0, np.nan)
            bad = np.zeros(len(pts0), bool)
            for i, p in enumerate(pred):
                x0, y0 = (np.round(p - offs[i] - HALF).astype(int) - ECC_RADIUS).tolist()
                size = T + 2 * ECC_RADIUS
                if x0 < 0 or y0 < 0 or x0 + size > f.shape[1] or y0 + size > f.shape[0]:
                    bad[i] = True
                    continue
                win = f[y0:y0 + size, x0:x0 + size].astype(np.float32)
                _, _, _, loc = cv2.minMaxLoc(cv2.matchTemplate(win, tmpls[i], cv2.TM_CCOEFF_NORMED))
                wm = np.array([[1, 0, loc[0]], [0, 1, loc[1]]], np.float32)
                try:
                    cc, wm = cv2.findTransformECC(tmpls[i], win, wm, motion, crit, None, 1)
                except cv2.error:
                    bad[i] = True
                    continue
                centre = wm[:, :2] @ np.array([HALF, HALF]) + wm[:, 2]
                pos[i] = (x0, y0) + centre + wm[:, :2] @ offs[i]
                bad[i] = cc < ECC_MIN_CC
            ts.append(time.perf_counter() - t0)
            est.append(pos)
            lost.append(bad)
        return np.array(est), np.array(lost), ts
    return run


def methods(condition):
    m = [("ssd", ours("ssd")), (PORTABLE, ours("ssd", portable=True)), ("zncc", ours("zncc"))]
    if condition == "rot+scale":
        m = [("zncc (translation)", ours("zncc")), ("zncc+sim", ours("zncc", "similarity"))]
    m.append(("pyrLK", pyrlk))
    m.append(("ECC", ecc(cv2.MOTION_AFFINE if condition == "rot+scale" else cv2.MOTION_TRANSLATION)))
    return m


def make(name, psf, condition, n_frames, seed):
    """Frame 0, the frames, the frame-0 points, the truth and the predictions (all seeded)."""
    r = Renderer(name, psf, seed)
    rng = np.random.default_rng([seed, 15])
    if condition == "rot+scale":
        f0 = r.frame(reflectance=r.warped(0.0, 1.0))
        c = r.centre
        region = (c - 90, c - 90, c + 90, c + 90)  # rotation moves the corners of the frame most
    else:
        f0 = r.frame()
        region = None
    pts = SSDTracker(match="zncc").select(f0, n=N_FEATURES, region=region)
    frames, truth, preds, hidden = [], [], [], []
    for k in range(n_frames):
        lamp = dict(gain=rng.uniform(0.8, 1.2), offset=rng.uniform(-10, 10), gradient=rng.uniform(-10, 10, 2))
        if condition == "shift":
            lamp = {}
        hide = np.zeros(len(pts), bool)
        if condition == "rot+scale":
            a, s, d = np.radians(rng.uniform(-10, 10)), rng.uniform(0.95, 1.05), rng.uniform(-4, 4, 2)
            tru = r.truth(pts, a, s, d)
            frames.append(r.frame(reflectance=r.warped(a, s, d), **lamp))
            preds.append(tru + rng.uniform(-1, 1, tru.shape))
        elif condition == "lost":
            j = int(rng.integers(len(pts)))
            d = rng.uniform(-3, 3, 2)
            kind = k % 4
            occ = None
            if kind in (0, 1):  # occlude feature j's template
                x, y = np.round(pts[j] + d - HALF).astype(int) - 2
                occ = (int(x), int(y), T + 4, T + 4)
                hide[j] = True
            elif kind == 2:  # move feature j's template out of the frame
                gap = np.array([pts[j, 0] + HALF + 4, r.size - 1 - pts[j, 0] + HALF + 4])
                d = np.array([-gap[0] if pts[j, 0] < r.size / 2 else gap[1], 0.0])
                hide[j] = True
            tru = pts + d
            frames.append(r.frame(d, occlude=occ, **lamp))
            preds.append(tru.copy())  # the servo's prediction: it knows the motion it commanded
            # every template that the occluder touches or that reaches outside the frame is hidden
            lo, hi = tru - HALF - 0.5, tru + HALF + 0.5
            hide = (lo < 0).any(axis=1) | (hi > r.size).any(axis=1)
            if occ is not None:
                x, y, w, h = occ
                hide |= (lo[:, 0] < x + w) & (hi[:, 0] > x) & (lo[:, 1] < y + h) & (hi[:, 1] > y)
        else:
            d = rng.uniform(-8, 8, 2)
            tru = pts + d
            frames.append(r.frame(d, **lamp))
            preds.append(pts.copy())
        truth.append(tru)
        hidden.append(hide)
    return f0, frames, pts, np.array(truth), preds, np.array(hidden)


def score(est, lost, truth, hidden, condition):
    err = est - truth
    seen = ~hidden
    ok = seen & ~lost & np.isfinite(err).all(axis=2)
    rms = float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else float("nan")
    out = {"rms": rms, "lost": float((lost & seen).sum() / max(seen.sum(), 1)), "n_err": err[ok]}
    if condition == "lost":
        hid = hidden
        out["flagged"] = float((lost & hid).sum() / max(hid.sum(), 1))
        wrong = hid & ~lost & (np.linalg.norm(np.nan_to_num(err, nan=1e9), axis=2) > 1.0)
        out["confident_wrong"] = int(wrong.sum())
        out["n_hidden"] = int(hid.sum())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parts", default="tuned,held-out")
    ap.add_argument("--psfs", default="gaussian,pupil")
    ap.add_argument("--conditions", default="shift,lamp,rot+scale,lost")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    _paths.prepare("portable rows: the tracker's frame step, Lucas-Kanade loop and SSD search")
    names = [n for p in args.parts.split(",") for n in (TUNED if p == "tuned" else HELD_OUT)]
    print(f"seed {args.seed}, {args.frames} frames per texture, PSF and condition, {N_FEATURES} features "
          f"{T}x{T}, σ = 2 grey, 100X")
    pooled: dict = {}
    times: dict = {}  # method -> seconds per frame, every condition, texture and PSF
    for cond in args.conditions.split(","):
        rows = []
        for name in names:
            for psf in args.psfs.split(","):
                f0, frames, pts, truth, preds, hidden = make(name, psf, cond, args.frames, args.seed)
                got = {}
                for label, fn in methods(cond):
                    est, lost, ts = got[label] = fn(f0, frames, pts, preds)
                    times.setdefault(label, []).extend(ts)
                    if label == PORTABLE and not (np.array_equal(est, got["ssd"][0], equal_nan=True)
                                                  and np.array_equal(lost, got["ssd"][1])):
                        raise SystemExit(f"{cond} {name} {psf}: the portable ssd tracker's positions differ")
                    sc = score(est, lost, truth, hidden, cond)
                    key = (cond, PART[name], psf, label)
                    pooled.setdefault(key, []).append(sc)
                    row = [name, PART[name], psf, label, sc["rms"], sc["lost"], 1e3 * float(np.median(ts))]
                    if cond == "lost":
                        row += [sc["flagged"], sc["confident_wrong"]]
                    rows.append(row)
            print(f"  {cond}: {name} done", file=sys.stderr, flush=True)
        head = ["texture", "part", "psf", "method", "rms_px", "lost", "ms/frame"]
        if cond == "lost":
            head += ["hidden flagged", "confident wrong"]
        print(f"\n[{cond}]")
        print(format_table(head, rows))
    rows = []
    for (cond, part, psf, label), scs in pooled.items():
        e = np.concatenate([s["n_err"] for s in scs])
        rms = float(np.sqrt(np.mean(e ** 2))) if e.size else float("nan")
        row = [cond, part, psf, label, rms, float(np.mean([s["lost"] for s in scs]))]
        row.append(f"{sum(s['n_hidden'] * s['flagged'] for s in scs) / max(sum(s['n_hidden'] for s in scs), 1):.3f}"
                   f" / {sum(s['confident_wrong'] for s in scs)}" if cond == "lost" else "")
        rows.append(row)
    print("\n[pooled per part: RMS over every kept feature-frame]")
    print(format_table(["condition", "part", "psf", "method", "rms_px", "lost", "hidden flagged / confident wrong"],
                       rows))
    held = [r for r in rows if r[1] == "held-out" and r[0] == "lamp" and r[3] == "zncc"]
    if held:
        worst = max(r[4] for r in held)
        print(f"held-out, lamp drift, zncc: worst RMS over the PSFs {worst:.4f} px (goal <= {GOAL_RMS_PX})")
    if "ssd" in times and PORTABLE in times:
        c, p = 1e3 * float(np.median(times["ssd"])), 1e3 * float(np.median(times[PORTABLE]))
        print(f"ssd tracker, compiled vs portable (median over every frame tracked by both): {c:.3f} vs {p:.3f} ms "
              f"per frame, {p / c:.2f}x; the same positions")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
