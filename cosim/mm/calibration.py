"""Calibration through any Micro-Manager core: known XY moves, the features tracked, the image map and the affine fitted.

The routine of :mod:`microservo.cosim.experiments.calibration` on a core: the XY stage
makes the same pattern of small moves (:func:`~microservo.cosim.experiments.calibration.move_pattern`,
out and back along each axis and the diagonals, ending at the start) through the safety
layer, a frame is snapped after each, the SSD tracker follows the features, and least
squares fits ``d = J Δ`` (:func:`microservo.controllers.calibration.fit_image_map`) from
the positions the stage reports back. The record is a ``calibration.json`` record
(:mod:`microservo.cosim.output.calibration_file`) plus the Micro-Manager affine
``A = -J⁻¹`` (:mod:`microservo.cosim.mm.affine`), which ``apply=True`` sets on the core's
current pixel-size preset. Pixel size, rotation, flip and shear are stated relative to a
model map: by default Micro-Manager's unturned camera of the core's pixel size.
"""
from __future__ import annotations

import numpy as np

from microservo.controllers.calibration import describe, fit_image_map
from microservo.cosim import components
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.experiments.calibration import move_pattern
from microservo.cosim.mm.affine import affine_from_image_map, affine_pixel_size_um, image_map_from_affine
from microservo.cosim.mm.frames import FrameSource, frame_bit_depth
from microservo.cosim.mm.safety import SafeStage, SafetyLimits
from microservo.errors import InputError


def calibrate_core(core, scenario=None, *, move_um: float | None = None, move_px: float = 4.0,
                   model_px_per_m=None, limits: SafetyLimits | None = None, apply: bool = False) -> dict:
    """Calibrate the image map of ``core`` (module docstring); returns the record.

    Parameters
    ----------
    core : pymmcore_plus.CMMCorePlus
    scenario : Scenario, optional
        Its ``[features]`` (points or count, template and search sizes) pick and track the
        features; default: the defaults.
    move_um : float, optional
        One move, µm; default ``move_px`` pixels of the core's pixel size.
    model_px_per_m : (2, 2), optional
        The model map the rotation, flip and pixel sizes are stated against (px/m).
    limits : SafetyLimits, optional
        Travel and step limits of the moves (a dry run cannot calibrate).
    apply : bool
        Set the fitted pixel size and affine on the core's current pixel-size preset.
    """
    sc = scenario_mod.load(None) if scenario is None else scenario
    limits = SafetyLimits() if limits is None else limits
    if limits.dry_run:
        raise InputError("calibration: a dry run moves nothing, so there is nothing to fit; calibrate with moves")
    ps = float(core.getPixelSizeUm())
    if move_um is None:
        if not ps > 0:
            raise InputError("calibration: the core has no pixel size; give the move in µm (move_um)")
        move_um = move_px * ps
    if not (np.isfinite(move_um) and move_um > 0):
        raise InputError(f"move_um = {move_um!r}: must be a finite length > 0 µm")
    if model_px_per_m is None:
        model_px_per_m = image_map_from_affine((ps, 0.0, 0.0, 0.0, ps, 0.0)) if ps > 0 else None
    safe = SafeStage(core, limits)
    depth = frame_bit_depth(core, sc)  # the core's camera's, unless the scenario states its own
    source = FrameSource(core, depth)
    tracker = components.build_tracker(sc, depth)
    moves_um = move_pattern(2, float(move_um))
    start = np.array(safe.xy_um())
    frames, pos = [], []
    for delta in moves_um:
        safe.move_xy_to(*(start + delta))
        frames.append(source.snap().image)
        pos.append(safe.xy_um())
    region = _in_view_region(frames[0].shape, moves_um, ps if ps > 0 else move_um / move_px, tracker)
    x0 = tracker.select(frames[0], points=sc.features.points_px or None, n=sc.features.count, region=region)
    positions, lost = [x0], np.zeros(len(x0), bool)
    for frame in frames[1:]:
        res = tracker.track(frame)
        lost |= res.lost
        positions.append(res.positions)
    if lost.any():
        raise InputError(f"features {np.flatnonzero(lost).tolist()} were lost during the calibration moves of "
                         f"{move_um:g} µm; choose features with more texture (features.points_px) or smaller moves")
    P = np.array(positions)
    E = (np.array(pos) - pos[0]) * 1e-6   # (K, 2) m, as the stage reports them
    D = P - P[0]
    A, resid = fit_image_map(E, D)
    affine = affine_from_image_map(A)
    record = {
        "tool": "microservo calibrate --mm",
        "dofs": ["x", "y"],
        "matrix_px_per_um": (A * 1e-6).tolist(),
        "model_matrix_px_per_um": None if model_px_per_m is None else (np.asarray(model_px_per_m) * 1e-6).tolist(),
        **(describe(A, model_px_per_m) if model_px_per_m is not None else {}),
        "affine_um_per_px": list(affine),
        "affine_pixel_size_um": affine_pixel_size_um(affine),
        "core_affine_before": [float(v) for v in core.getPixelSizeAffine()],
        "residual_rms_px": float(np.sqrt(np.mean(np.sum(resid ** 2, axis=1)))),
        "residual_max_px": float(np.max(np.hypot(resid[:, 0], resid[:, 1]))),
        "move_um": float(move_um),
        "moves_um": (E * 1e6).tolist(),
        "features_px": x0.tolist(),
        "displacements_px": D.tolist(),
    }
    if apply:
        cfg = core.getCurrentPixelSizeConfig()
        if not cfg:
            raise InputError("calibration: apply=True needs a current pixel-size preset on the core")
        core.setPixelSizeUm(cfg, record["affine_pixel_size_um"])
        core.setPixelSizeAffine(cfg, list(affine))
        record["applied_to_preset"] = cfg
    return record


def _in_view_region(shape, moves_um, um_per_px: float, tracker) -> tuple[float, float, float, float]:
    """``(x0, y0, x1, y1)`` px of frame 0 where a feature stays in view, with its window, through every move of
    the pattern: the frame less, on each side, the largest move (in px, any direction: the camera's turn is
    what the calibration finds) and the window's half. A selection there keeps every feature trackable."""
    h, w = shape
    reach = float(np.max(np.hypot(*np.asarray(moves_um, dtype=float).T))) / um_per_px
    margin = reach + tracker.template_size / 2 + tracker.search_radius_px + 4
    return (margin, margin, w - 1 - margin, h - 1 - margin)
