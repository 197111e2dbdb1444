"""Depth from focus in co-simulation: a scenario's focal stack, its ground truth, and its depth map against it.

Acquisition (:func:`acquire_scenario_stack`)
    The scenario's parts -- objective ``[optics]``, scene ``[scene]``, camera noise
    ``[camera]`` seeded by ``run.seed``, the stage FMU with ``[stage]`` parameters --
    and :func:`microservo.cosim.loop.focal_stack.acquire_focal_stack`: the FMU's Z
    position move to each z of the ``[dfd]`` stack (X, Y, THETA held at 0), a frame at
    the true pose, the encoder z recorded. The depth map uses the **encoder** z (what a
    real system knows).

Ground truth (:func:`truth_stage_z`)
    A part point at height h is in focus when the stage is at ``Z = focus_z - h``
    (:mod:`microservo.cosim.vision.depth`); the truth of pixel (column, row) is that Z
    for the part point the pixel sees (:func:`microservo.controllers.projection.part_from_pixels`),
    with h read from the scene's height map (0 for flat scenes).

Stack placement (``[dfd] z_start_um = "auto"``)
    The stack is centred on the range of in-focus stage z over the field of view.
"""
from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np

from microservo.controllers.projection import is_mounted, part_from_pixels
from microservo.cosim import components
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.loop.focal_stack import acquire_focal_stack
from microservo.cosim.output.depth_map import write_depth_outputs
from microservo.cosim.output.files import atomic_write_bytes, atomic_write_text, write_json
from microservo.cosim.output.images import write_frames
from microservo.cosim.vision.depth import depth_errors, depth_from_stack, uniform_z_positions
from microservo.errors import InputError


def truth_stage_z(optics, scene, pose, focus_z_m: float = 0.0) -> np.ndarray:
    """Stage z of best focus per pixel (metres, (H, W)): ``focus_z - h(part point of the pixel)``.

    ``pose`` is the stage pose (X, Y, Z, theta) of the frame; Z does not change which
    part point a pixel sees (scaled orthographic projection), X, Y and theta do.
    """
    w, h = optics.image_size
    cols, rows = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    pp = part_from_pixels(np.stack([cols, rows], -1), pose, optics.magnification, optics.pixel_pitch_m,
                          optics.image_size, **optics.mount)
    if not scene.has_height:
        return np.full((h, w), float(focus_z_m))
    if hasattr(scene, "height_at"):
        height = scene.height_at(pp[..., 0], pp[..., 1])
    else:  # any scene: its raster at every pixel's part point (a 2x2 raster per pixel would be slow; use the grid)
        x0, y0 = pp[0, 0]
        dx = float(pp[0, 1, 0] - pp[0, 0, 0])
        dy = float(pp[0, 0, 1] - pp[1, 0, 1])
        if abs(float(pose[3])) > 0 or is_mounted(**optics.mount) or dx <= 0 or dy <= 0:
            raise InputError("ground truth for a rotated pose, or a camera turned or mirrored on its mount, needs "
                             "a scene with height_at(x, y)")
        _, height = scene.raster((dx, dy), (float(x0), float(y0)), (h, w))
        height = np.zeros((h, w)) if height is None else height
    return float(focus_z_m) - np.asarray(height, dtype=float)


def stack_z_positions(scenario, optics, truth_m, z_offset_m: float = 0.0) -> np.ndarray:
    """Stage z of each frame (metres) from the ``[dfd]`` section (module docstring)."""
    d = scenario.dfd
    step_m = optics.depth_of_field_m if d.step_um == "delta" else float(d.step_um) * 1e-6
    if not (np.isfinite(step_m) and step_m > 0):
        raise InputError(f"dfd.step_um = {d.step_um!r}: the step must be 'delta' or a number > 0 µm")
    if d.z_start_um == "auto":
        centre = 0.5 * (float(np.min(truth_m)) + float(np.max(truth_m)))
        start = centre - 0.5 * (d.n_frames - 1) * step_m
    else:
        start = float(d.z_start_um) * 1e-6
    return uniform_z_positions(d.n_frames, step_m, start + float(z_offset_m))


def acquire_scenario_stack(scenario, *, z_offset_m: float = 0.0, progress: bool = False):
    """The ``[dfd]`` focal stack of ``scenario`` in co-simulation, and its ground truth.

    Returns ``(stack, truth_m, optics)``: a :class:`microservo.cosim.loop.focal_stack.FocalStack`
    (frames (K, H, W) of the camera's bit depth, encoder and true z), the per-pixel stage z of best focus
    (metres, (H, W)) and the objective.
    """
    sc = scenario
    optics = components.build_optics(sc)
    scene = components.build_scene(sc)
    if sc.dfd.window_px > min(optics.image_size):
        raise InputError(f"dfd.window_px = {sc.dfd.window_px}: larger than the "
                         f"{optics.image_size[0]}x{optics.image_size[1]} px image")
    camera = components.build_camera(sc, optics, scene)
    truth = truth_stage_z(optics, scene, (0.0, 0.0, 0.0, 0.0), camera.focus_z_m)
    z = stack_z_positions(sc, optics, truth, z_offset_m)
    with components.build_stage(sc) as stage:
        stack = acquire_focal_stack(stage, camera, z)
    return stack, truth, optics


def depth_accuracy(dm, truth_m, delta_m: float) -> dict:
    """Ground-truth comparison of a depth map over its reliable pixels (µm at this edge)."""
    e = depth_errors(dm.depth_m, truth_m, dm.reliable)
    um = 1e6
    return {"n_px": e["n"], "coverage": dm.coverage, "rms_error_um": e["rms_m"] * um,
            "rms_error_dof": e["rms_m"] / delta_m, "bias_um": e["bias_m"] * um,
            "median_abs_error_um": e["median_abs_m"] * um, "p95_abs_error_um": e["p95_abs_m"] * um,
            "depth_of_field_um": delta_m * um,
            "meaning": "error = depth - truth over reliable pixels, stage z of best focus; truth from the scene's "
                       "height map: z = focus_z - h"}


def run_dfd_scenario(scenario, out_dir, *, save_stack: bool = False, progress: bool = False, acquire=None,
                     source: str = "co-simulation") -> dict:
    """``microservo dfd SCENARIO.toml``: acquire, map, compare with the truth, write the files.

    ``acquire(scenario, progress=...) -> (stack, truth_m, optics)`` replaces
    :func:`acquire_scenario_stack` (e.g. a Micro-Manager MDA); ``source`` names it in summary.json.

    Writes ``depth_um.npy``, ``depth.png``, ``summary.json`` (:func:`microservo.cosim.vision.depth.write_depth_outputs`,
    with a ``"truth"`` block), ``truth_um.npy`` (the true stage z of best focus, µm relative to
    the first frame, like ``depth_um.npy``), ``scenario.toml`` and, with ``save_stack``,
    ``stack.tif`` (multi-page) and ``z_um.txt`` (encoder z per frame), which
    ``microservo dfd --stack stack.tif --z-list z_um.txt`` reads back.
    """
    start = time.perf_counter()
    d = scenario.dfd
    stack, truth, optics = (acquire or acquire_scenario_stack)(scenario, progress=progress)
    t_acq = time.perf_counter() - start
    dm = depth_from_stack(stack.frames, stack.z_encoder_m, optics=optics, method=d.measure,
                          interpolation=d.interpolation, window_px=d.window_px, min_confidence=d.min_confidence)
    acc = depth_accuracy(dm, truth, optics.depth_of_field_m)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    z0 = float(stack.z_encoder_m[0])
    buf = io.BytesIO()
    np.save(buf, ((truth - z0) * 1e6).astype(np.float64))
    atomic_write_bytes(out / "truth_um.npy", buf.getvalue())
    files = {"truth_um": "truth_um.npy", "scenario": "scenario.toml"}
    if save_stack:
        write_frames(out / "stack.tif", list(stack.frames), bit_depth=scenario.camera.bit_depth)
        atomic_write_text(out / "z_um.txt", "# encoder z of each frame, µm (microservo dfd --z-list)\n"
                          + "\n".join(f"{v * 1e6:.4f}" for v in stack.z_encoder_m) + "\n")
        files.update(stack="stack.tif", z_list="z_um.txt")
    atomic_write_text(out / "scenario.toml", scenario_mod.dumps(scenario))
    step_m = float(np.median(np.diff(stack.meta["z_requested_m"])))  # the commanded step (encoder z is quantized)
    summary = write_depth_outputs(
        dm, out, method=d.measure, window_px=d.window_px, step_m=step_m, seed=scenario.run.seed,
        extra={"source": source, "objective": scenario.optics.objective, "scene": scenario.scene.name,
               "border_px": d.window_px // 2, "depth_of_field_um": optics.depth_of_field_m * 1e6,
               "in_focus_range_um": [float((truth.min() - z0) * 1e6), float((truth.max() - z0) * 1e6)],
               "z_encoder_um": (stack.z_encoder_m * 1e6).tolist(), "truth": acc,
               }, truth_m=truth)
    summary["files"].update(files)
    write_json(out / "summary.json", summary)
    write_json(out / "timings.json", {"acquisition_s": t_acq, "wall_time_s": time.perf_counter() - start})
    return summary
