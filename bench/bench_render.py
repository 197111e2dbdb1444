"""Camera render time per frame (medians), beside the baselines it is built from.

    .venv/bin/python bench/bench_render.py [--frames N]

Rows: full 640×480 frames (translation path, through the render kernel where it gives the camera's
bits, beside the same frames by the Python path in the same process; rotated path), ROI mode (5 windows of
48×48 px), a height-map scene (the file serration at 100X, depth-dependent blur),
the one-off rasterization of a window (the first frame), a focal stack of the serration (Z in
steps of Δ) against the previous per-level blend kept as the reference (``_blend_levels_reference``,
the same pixels), and the pupil PSF against the
Gaussian one (``camera.psf``: a new blur level per frame, a cached one, a height-map
scene's level stack). Baselines measured in
the same process: ``cv2.warpAffine`` of a 640×480 float32 frame (bilinear) and
``numpy`` generation of a 640×480 frame of standard normals. At 30 frames/s a
real-time factor of 20× leaves 1.67 ms per frame for everything, 100× leaves 0.33 ms.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import cv2
import numpy as np

from microservo.cosim.microscope import render_native
from microservo.cosim.microscope.camera import Camera
from microservo.cosim.microscope.optics import objective
from microservo.cosim.microscope.scene import electrostatic_column, file_serration


def median_ms(fn, n):
    ts = []
    for k in range(n):
        t0 = time.perf_counter()
        fn(k)
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200, help="frames per measurement (200)")
    args = ap.parse_args(argv)
    n = args.frames
    rows = []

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
        rows.append((f"{name} full frame, translation", median_ms(lambda k: cam.render(pose(k), k), n)))
        render_native.enabled = False  # the same frames by render()'s Python path (warpAffine, noise pass)
        rows.append((f"{name} full frame, translation, Python path (before issue 14's seventh pass)",
                     median_ms(lambda k: cam.render(pose(k), k), n)))
        render_native.enabled = True
        rows.append((f"{name} ROI 5 x 48x48, translation", median_ms(lambda k: cam.render(pose(k), k, rois=rois), n)))
        rows.append((f"{name} full frame, rotated 0.02 rad",
                     median_ms(lambda k: cam.render((*pose(k)[:3], 0.02), k), n)))
        rows.append((f"{name} ROI 5 x 48x48, rotated 0.02 rad",
                     median_ms(lambda k: cam.render((*pose(k)[:3], 0.02), k, rois=rois), n)))
        rows.append((f"{name} full frame, defocused by Δ (cached level)",
                     median_ms(lambda k: cam.render((*pose(k)[:2], cam.optics.depth_of_field_m, 0.0), k), n)))

    # a focal stack of the serration (Z in steps of Δ, as Figure 6), its blur levels made by a first pass:
    # the blend of the levels (issue 14) against the previous per-level blend kept as the reference
    d100 = objective("100X").depth_of_field_m
    stack_z = [-235e-6 + k * d100 for k in range(30)]
    for label, ref in (("", False), (" (reference blend, before issue 14)", True)):
        cam = Camera(objective("100X"), file_serration(), seed=1)
        if ref:
            cam._blend_levels = cam._blend_levels_reference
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

    width = max(len(r[0]) for r in rows)
    print(f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(f"{'measurement':<{width}}  median ms/frame")
    for label, ms in rows:
        print(f"{label:<{width}}  {ms:10.3f}")


if __name__ == "__main__":
    main()
