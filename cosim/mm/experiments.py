"""``servo-mm``, ``calibrate --mm`` and ``dfd --mm``: the scenario's experiments through a simulated Micro-Manager core.

Each builds the scenario's co-simulated microscope as a core (:func:`microservo.cosim.mm.core.sim_core`),
runs the controller of this package on it exactly as on a rig's core, and writes what the
native command writes, the simulation's ground truth included:

* :func:`run_servo_mm`: :func:`microservo.cosim.mm.servo.servo_core` with the native
  master's controller map (:func:`microservo.cosim.mm.servo.controller_image_map`:
  ``controller.jacobian``, so a turned or mirrored camera servoed with the model map fails
  as it does natively, and the message says why); the ground truth is the projection with
  the camera's mount at the poses the frames were rendered at. The frame rows and
  the stage FMU's record become a :class:`microservo.cosim.loop.record.Run`, so
  summary.json, vision.csv, stage.csv, scenario.toml and step_response.png are those of
  ``microservo run``. summary.json gains a ``"micromanager"`` block (the measured
  frame-to-frame latency, the commands, the safety limits) and commands.csv lists every
  move sent (or, dry run, logged).
* :func:`calibrate_mm`: :func:`microservo.cosim.mm.calibration.calibrate_core`, stated
  against the optics' datasheet map (camera square on the stage), with the simulated
  core's true affine beside the fitted one.
* :func:`acquire_stack_mm`: the ``[dfd]`` stack by :func:`microservo.cosim.mm.focal_stack.mda_z_stack`,
  for :func:`microservo.cosim.experiments.dfd.run_dfd_scenario`; the MDA writes mda.ome.tiff.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from microservo.controllers.jacobian import stage_jacobian
from microservo.controllers.projection import image_centre_px, is_mounted
from microservo.cosim import components
from microservo.cosim.experiments.calibration import CALIBRATED_DOFS
from microservo.cosim.experiments.dfd import run_dfd_scenario, stack_z_positions, truth_stage_z
from microservo.cosim.loop.record import Run, VisionSeries
from microservo.cosim.mm.calibration import calibrate_core
from microservo.cosim.mm.core import sim_core
from microservo.cosim.mm.extra import installed_versions
from microservo.cosim.mm.focal_stack import mda_z_stack
from microservo.cosim.mm.servo import ServoRecord, controller_image_map, servo_core
from microservo.cosim.output.files import atomic_write_text, write_csv, write_json
from microservo.cosim.output.run import RunResult, summarize, timings, write_run
from microservo.errors import InputError

#: The MDA's own file of a ``dfd --mm`` stack.
MDA_STACK = "mda.ome.tiff"


def run_from_record(rec: ServoRecord, scope, scenario) -> Run:
    """The :class:`~microservo.cosim.loop.record.Run` of a servo record on the simulated core ``scope``
    (the true feature positions from the poses its frames were rendered at)."""
    poses = np.array([scope.frames[i].pose for i in rec.frame_index])
    part = scope.part_points_m(rec.x0_px, poses[0])
    vision = VisionSeries(rec.t_s, rec.features_px, scope.true_pixels(part, poses), rec.error_px, rec.residual,
                          rec.lost, rec.command)
    timings = dict(rec.costs_s, loop_s=rec.loop_s)
    return Run(scenario, rec.status, rec.message, vision, scope.recorder.stage_series(), rec.desired_px,
               rec.step_vector_px, scope.offset_m, part, scope.optics, timings)


def micromanager_summary(rec: ServoRecord, core) -> dict:
    """The ``"micromanager"`` block of a servo run's summary.json."""
    sent = [c for c in rec.commands if c.sent]
    return {"core": type(core).__name__, "versions": installed_versions(), "timestamps": rec.timestamps,
            "latency": rec.latency(), "dry_run": rec.dry_run, "commands_sent": len(sent),
            "commands_logged": len(rec.commands), "safety": rec.limits.to_dict(),
            "image_map_px_per_um": (rec.image_map_px_per_m * 1e-6).tolist(),
            "pixel_size_affine_um_per_px": [float(v) for v in core.getPixelSizeAffine()],
            "meaning": "the visual servo on a Micro-Manager core: frames by snapImage/getImage, commands sent as "
                       "relative XY moves of u T through the safety layer"}


def write_commands(rec: ServoRecord, path) -> Path:
    """commands.csv: every move the safety layer sent or (dry run) logged, µm."""
    rows = [[i, "" if c.t_s is None else float(c.t_s), c.kind, *c.delta_um, *c.target_um, int(c.sent)]
            for i, c in enumerate(rec.commands) if c.kind == "xy"]
    return write_csv(path, ["command", "frame_t_s", "kind", "dx_um", "dy_um", "target_x_um", "target_y_um", "sent"],
                     rows)


def run_servo_mm(scenario, out_dir=None, *, limits=None, plots: bool = True, progress: bool = False) -> RunResult:
    """``microservo servo-mm``: the scenario's step on a simulated core; writes ``out_dir`` (module docstring)."""
    start = time.perf_counter()
    with sim_core(scenario, start_jitter=True, record_stage=True) as core:
        scope = core.microscope
        o = scope.optics
        rec = servo_core(core, scenario, limits=limits, image_map_px_per_m=controller_image_map(scenario, o),
                         progress=progress)
        if rec.status != "ok" and scenario.controller.jacobian == "model" and is_mounted(**o.mount):
            rec = dataclasses.replace(rec, message=f"{rec.message}; {components.mount_sentence(o)}")
        run = run_from_record(rec, scope, scenario)
        mm = micromanager_summary(rec, core)
    timing = timings(run, wall_time_s=time.perf_counter() - start)
    summary = summarize(run)
    summary["micromanager"] = mm
    if out_dir is not None:
        write_run(run, out_dir, summary, timing, plots=plots)
        write_commands(rec, Path(out_dir) / "commands.csv")
    return RunResult(run, summary, timing)


def model_image_map(optics) -> np.ndarray:
    """The datasheet's image map (px/m, 2 × 2): the optics with the camera square on the stage."""
    model = optics.without_mount()
    centre = np.array([image_centre_px(model.image_size)])
    return stage_jacobian(centre, model, np.zeros(4), dofs=CALIBRATED_DOFS)


def calibrate_mm(scenario, *, move_px: float = 4.0) -> dict:
    """``microservo calibrate --mm``: the calibration through a simulated core (module docstring)."""
    dofs = tuple(d for d in scenario.controller.dofs if d in CALIBRATED_DOFS)
    if dofs != CALIBRATED_DOFS:
        raise InputError(f"controller.dofs = {list(scenario.controller.dofs)!r}: a calibration moves and fits x "
                         "and y together; include both")
    with sim_core(scenario, start_jitter=False) as core:
        scope = core.microscope
        A0 = model_image_map(scope.optics)
        move_um = move_px * 1e6 / float(np.max(np.linalg.norm(A0, axis=0)))
        record = calibrate_core(core, scenario, move_um=move_um, model_px_per_m=A0)
        true_affine = list(scope.pixel_affine)
    record.update(move_px=move_px, true_affine_um_per_px=true_affine, objective=scenario.optics.objective,
                  seed=scenario.run.seed, scenario=scenario.to_dict())
    return record


def acquire_stack_mm(scenario, *, output=None, progress: bool = False):
    """The ``[dfd]`` focal stack by an MDA on a simulated core, its truth and optics
    (as :func:`microservo.cosim.experiments.dfd.acquire_scenario_stack`); ``output`` goes to the MDA runner."""
    with sim_core(scenario, start_jitter=False) as core:
        scope = core.microscope
        o = scope.optics
        if scenario.dfd.window_px > min(o.image_size):
            raise InputError(f"dfd.window_px = {scenario.dfd.window_px}: larger than the {o.image_size[0]}x"
                             f"{o.image_size[1]} px image")
        cam = scope.camera
        truth = truth_stage_z(cam.optics, scope.scene, (0.0, 0.0, 0.0, 0.0), cam.focus_z_m)
        z_m = stack_z_positions(scenario, o, truth)
        stack = mda_z_stack(core, z_m * 1e6, output=output)
    return stack, truth, o


def run_dfd_mm(scenario, out_dir, *, save_stack: bool = False, progress: bool = False) -> dict:
    """``microservo dfd SCENARIO.toml --mm``: the depth map of an MDA z-stack on a simulated core;
    writes what ``microservo dfd SCENARIO.toml`` writes, the MDA's mda.ome.tiff and z_um.txt (the encoder z of
    its frames: ``microservo dfd --stack mda.ome.tiff --z-list z_um.txt`` reads them back)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = run_dfd_scenario(
        scenario, out, save_stack=save_stack, progress=progress, source="Micro-Manager MDA (simulated core)",
        acquire=lambda sc, progress=False: acquire_stack_mm(sc, output=out / MDA_STACK, progress=progress))
    if "z_list" not in summary["files"]:
        atomic_write_text(out / "z_um.txt", "# encoder z of each frame, µm (microservo dfd --z-list)\n"
                          + "\n".join(f"{v:.4f}" for v in summary["z_encoder_um"]) + "\n")
        summary["files"]["z_list"] = "z_um.txt"
    summary["files"]["mda_stack"] = MDA_STACK
    write_json(out / "summary.json", summary)
    return summary
