"""Camera render time per frame (medians), compiled beside portable in the same process, and beside the baselines it is built from.

    .venv/bin/python bench/bench_render.py [--frames N] [--repeats R]

Rows: full 640×480 frames at a translation and the default tracker's 5 windows (40×40 px) rendered stacked
(``Camera.render_windows``, the ROI loop's path), each by the process's backends (the window render in
one C call, microservo.native.render_windows, and the noise draws, microservo.native.frame_draws, where
the compiled backend is in use) beside the same frames by the camera's portable numpy/OpenCV code
(``render_windows`` and ``frame_draws`` portable: ``cv2.warpAffine`` / ``cv2.remap`` and a noise pass),
``--repeats`` rounds alternating between the two, the same pixels (checked); then the rotated path, ROI mode
through ``render`` (5 windows of 48×48 px), a height-map scene (the file serration at 100X,
depth-dependent blur), the one-off rasterization of a window (the first frame), a focal stack of the
serration (Z in steps of Δ) against the per-level blend by its definition
(``reference.blend_levels_reference`` of tests/reference.py, the same pixels), and the pupil PSF against
the Gaussian one (``camera.psf``: a new blur level per frame, a cached one, a height-map scene's level
stack). Baselines measured in the same process: ``cv2.warpAffine`` of a 640×480 float32 frame (bilinear)
and ``numpy`` generation of a 640×480 frame of standard normals. At 30 frames/s a real-time factor of 20×
leaves 1.67 ms per frame for everything, 100× leaves 0.33 ms.
"""
from __future__ import annotations

import argparse
import functools
import itertools
import statistics
import time

import _paths
import cv2
import numpy as np

from microservo.cosim.microscope.camera import Camera
from microservo.cosim.microscope.optics import objective
from microservo.cosim.microscope.scene import electrostatic_column, file_serration
from microservo.cosim.vision.tracker import SSDTracker
from microservo.native import frame_draws, render_windows

_paths.use_tests_folder()
from reference import blend_levels_reference  # noqa: E402  (tests/reference.py)

#: The camera's kernels the portable rows switch off.
CAMERA_KERNELS = (render_windows, frame_draws)
#: Frame indices not yet drawn (the camera keeps a frame's noise draws: each timed frame is a new one).
_frame_numbers = itertools.count(1)


def median_ms(fn, n):
    ts = []
    for k in range(n):
        t0 = time.perf_counter()
        fn(k)
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def frame_times(render, n):
    """Seconds of ``render(k, frame_index)`` for ``k < n``, each at a new frame index; and the
    ``(k, frame_index, pixels)`` of the first three."""
    ts, kept = [], []
    for k in range(n):
        j = next(_frame_numbers)
        t0 = time.perf_counter()
        f = render(k, j)
        ts.append(time.perf_counter() - t0)
        if k < 3:
            kept.append((k, j, f))
    return ts, kept


def compiled_and_portable(label, render, n, repeats):
    """Median ms per frame of ``render(k, frame_index)`` by the process's backends and by the camera's
    portable code (``repeats`` rounds, alternating); SystemExit where a frame's pixels differ between them."""
    kept = []

    def compiled():
        ts, got = frame_times(render, n)
        kept.extend(got)
        return ts

    def portable():
        with _paths.portable(*CAMERA_KERNELS):
            return frame_times(render, n)[0]

    times = _paths.alternating({"compiled": compiled, "portable": portable}, repeats)
    with _paths.portable(*CAMERA_KERNELS):
        for k, j, f in kept:
            if not np.array_equal(render(k, j), f):
                raise SystemExit(f"{label}: frame {j} differs between the compiled and the portable path")
    return 1e3 * statistics.median(times["compiled"]), 1e3 * statistics.median(times["portable"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200, help="frames per measurement (200)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="rounds of the compiled and the portable path, alternating (3)")
    args = ap.parse_args(argv)
    n = args.frames
    _paths.prepare("portable rows: the window render and the noise draws (the camera's numpy/OpenCV code)")
    rows = []
    pairs = []  # (label, compiled ms, portable ms)

    raster = np.random.default_rng(0).random((1200, 1500), dtype=np.float32)
    m = np.array([[1.0, 0.0, 100.37], [0.0, 1.0, 200.61]])
    rows.append(("baseline: cv2.warpAffine 640x480 float32 bilinear",
                 median_ms(lambda k: cv2.warpAffine(raster, m, (640, 480), flags=cv2.INTER_LINEAR
                                                    | cv2.WARP_INVERSE_MAP), n)))
    rng = np.random.default_rng(0)
    rows.append(("baseline: numpy standard_normal 640x480 float32",
                 median_ms(lambda k: rng.standard_normal((480, 640), dtype=np.float32), n)))

    col = electrostatic_column()
    rois = [(60 + 110 * i, 100 + 50 * i, 48, 48) for i in range(5)]
    for name in ("20X", "500X"):
        cam = Camera(objective(name), col, seed=1)
        px = cam.object_pixel_m[0]
        t0 = time.perf_counter()
        cam.render((0.0, 0.0, 0.0, 0.0), 0)
        rows.append((f"{name} first frame (rasterize window {cam._refl.shape[1]}x{cam._refl.shape[0]})",
                     1e3 * (time.perf_counter() - t0)))
        # sub-pixel stage motion inside the cached window, as in a servo run
        pose = lambda k: (0.013 * k * px, -0.007 * k * px, 0.0, 0.0)  # noqa: E731
        c, p = compiled_and_portable(f"{name} full frame", lambda k, j: cam.render(pose(k), j), n, args.repeats)
        pairs.append((f"{name} full frame, translation", c, p))
        # the default scenario's tracker windows (5 features, 16 px templates, +-8 px), stacked
        tr = SSDTracker(template_size=16, search_radius_px=8)
        tr.select(cam.render((0.0, 0.0, 0.0, 0.0), 0), n=5)
        wins = tr.window_array(tr.positions)
        side = int(wins[0, 2])
        c, p = compiled_and_portable(f"{name} render_windows", lambda k, j: cam.render_windows(pose(k), j, wins),
                                     n, args.repeats)
        pairs.append((f"{name} render_windows 5 x {side}x{side}, translation", c, p))
        rows.append((f"{name} full frame, translation", pairs[-2][1]))
        rows.append((f"{name} render_windows 5 x {side}x{side}, translation", pairs[-1][1]))
        rows.append((f"{name} ROI 5 x 48x48 through render(), translation",
                     median_ms(lambda k: cam.render(pose(k), next(_frame_numbers), rois=rois), n)))
        rows.append((f"{name} full frame, rotated 0.02 rad",
                     median_ms(lambda k: cam.render((*pose(k)[:3], 0.02), next(_frame_numbers)), n)))
        rows.append((f"{name} ROI 5 x 48x48, rotated 0.02 rad",
                     median_ms(lambda k: cam.render((*pose(k)[:3], 0.02), next(_frame_numbers), rois=rois), n)))
        rows.append((f"{name} full frame, defocused by Δ (cached level)",
                     median_ms(lambda k: cam.render((*pose(k)[:2], cam.optics.depth_of_field_m, 0.0),
                                                    next(_frame_numbers)), n)))

    # a focal stack of the serration (Z in steps of Δ, as Figure 6), its blur levels made by a first
    # sweep through it: the blend of the levels against the per-level blend by its definition
    d100 = objective("100X").depth_of_field_m
    stack_z = [-235e-6 + k * d100 for k in range(30)]
    for label, ref in (("", False), (" (per-level blend, tests/reference.py)", True)):
        cam = Camera(objective("100X"), file_serration(), seed=1)
        if ref:
            cam._blend_levels = functools.partial(blend_levels_reference, cam)
        for k, z in enumerate(stack_z):
            cam.render((0.0, 0.0, z, 0.0), k)
        rows.append((f"100X serration, focal stack frame (30 x Δ){label}",
                     median_ms(lambda k: cam.render((0.0, 0.0, stack_z[k % 30], 0.0), k), 60)))
        rows.append((f"100X serration, focal stack frame, rotated 0.02 rad{label}",
                     median_ms(lambda k: cam.render((0.0, 0.0, stack_z[k % 30], 0.02), k), 30)))
    ser = Camera(objective("100X"), file_serration(), seed=1)
    ser.render((0.0, 0.0, -110e-6, 0.0), 0)
    rows.append(("100X serration (height map), full frame",
                 median_ms(lambda k: ser.render((0.0, 0.0, -110e-6 + 1e-7 * k, 0.0), k), max(n // 10, 5))))
    rows.append(("100X serration (height map), ROI 5 x 48x48",
                 median_ms(lambda k: ser.render((0.0, 0.0, -110e-6 + 1e-7 * k, 0.0), k, rois=rois), n)))

    # the pupil PSF against the Gaussian one: a new blur level per frame (a focal stack through Z), a
    # cached level (a servo holding Z), and the height-map scene's first frame (its whole level stack)
    d = objective("100X").depth_of_field_m
    k_new = max(n // 20, 5)
    for psf in ("gaussian", "pupil"):
        cam = Camera(objective("100X"), col, seed=1, psf=psf)
        cam.render((0.0, 0.0, 0.0, 0.0), 0)
        rows.append((f"100X {psf} PSF: new blur level each frame (focal stack, steps of Δ/7)",
                     median_ms(lambda k: cam.render((0.0, 0.0, (k + 1) * d / 7, 0.0), k), k_new)))
        rows.append((f"100X {psf} PSF: cached level (Z held)",
                     median_ms(lambda k: cam.render((1e-9 * k, 0.0, d, 0.0), k), n)))
        hs = Camera(objective("100X"), file_serration(), seed=1, psf=psf)
        t0 = time.perf_counter()
        hs.render((0.0, 0.0, -110e-6, 0.0), 0)
        rows.append((f"100X {psf} PSF: serration first frame (its blur-level stack)", 1e3 * (time.perf_counter() - t0)))
        rows.append((f"100X {psf} PSF: serration next frames",
                     median_ms(lambda k: hs.render((0.0, 0.0, -110e-6 + 1e-7 * k, 0.0), k), max(n // 10, 5))))

    width = max(len(r[0]) for r in rows + pairs)
    print(f"{'measurement':<{width}}  median ms/frame")
    for label, ms in rows:
        print(f"{label:<{width}}  {ms:10.3f}")
    print()
    print(f"compiled vs portable, the same frames, {args.repeats} round(s) of {n} frames each, alternating")
    print(f"{'measurement':<{width}}  {'compiled ms':>11}  {'portable ms':>11}  {'portable/compiled':>17}")
    for label, c, p in pairs:
        print(f"{label:<{width}}  {c:11.3f}  {p:11.3f}  {p / c:16.2f}x")


if __name__ == "__main__":
    main()
