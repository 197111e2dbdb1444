"""Calibration of the image-to-stage map: the stage moved by known amounts, the features tracked, the map fitted.

What a user does on a real rig before servoing. The stage makes a pattern of small
position moves along each servoed translation axis (read back by its encoders, what a
real rig knows), the SSD tracker follows the features in full frames, and least squares
fits the map from stage displacement to image displacement,

    d_i = A Δ,        A (2 × n) in px/m, one column per axis (x, y),

the same for every feature i (a translation moves every feature alike: eqs. 5, 6 with
the camera's mounting). ``A`` is the controller's Jacobian for
``controller.jacobian = "calibrated"``. Its columns give the object-space pixel size
along each stage axis (1/|A_j|), where the stage's +X appears in the image (the camera's
rotation), whether the map is a reflection relative to the optics' model (a flip) and
the shear between the axes. Moves are kept small (``move_px``) so the tracker finds every
feature whatever the camera's rotation, and return to the start.
"""
from __future__ import annotations

import numpy as np

from microservo.controllers.calibration import describe, fit_image_map
from microservo.controllers.jacobian import stage_jacobian
from microservo.cosim import components
from microservo.cosim.loop.moves import move_and_settle
from microservo.cosim.scenario import Scenario
from microservo.errors import InputError
from microservo.fmus.axes import AXIS_INDEX

#: The translation axes a calibration fits.
CALIBRATED_DOFS = ("x", "y")


def move_pattern(n_dofs: int, step: float) -> np.ndarray:
    """Stage displacements from the start (rows, one column per axis) of the calibration moves:
    out and back along each axis at one and two steps, then along the diagonals; every move
    from the previous position is at most ``step`` per axis."""
    out = [np.zeros(n_dofs)]
    for j in range(n_dofs):
        for s in (1, 2, 1, 0, -1, -2, -1, 0):
            e = np.zeros(n_dofs)
            e[j] = s * step
            out.append(e)
    if n_dofs == 2:
        for s in ((1, 1), (0, 0), (1, -1), (0, 0), (-1, 1), (0, 0), (-1, -1), (0, 0)):
            out.append(np.array(s, float) * step)
    return np.array(out)


def calibrate(scenario: Scenario, *, move_px: float = 4.0) -> dict:
    """Calibrate the scenario's rig (its optics, camera, scene and stage); returns the calibration record.

    ``move_px`` is the size of one move in pixels of the optics' model (the moves are made
    in metres: ``move_px`` times the model's object pixel).
    """
    dofs = tuple(d for d in scenario.controller.dofs if d in CALIBRATED_DOFS)
    if dofs != CALIBRATED_DOFS:
        raise InputError(f"controller.dofs = {list(scenario.controller.dofs)!r}: a calibration moves and fits x "
                         "and y together; include both")
    optics = components.build_optics(scenario)
    scene = components.build_scene(scenario)
    camera = components.build_camera(scenario, optics, scene)
    tracker = components.build_tracker(scenario)
    model = optics.without_mount()
    step_m = move_px * float(min(model.object_pixel_m))
    moves = move_pattern(len(dofs), step_m)
    with components.build_stage(scenario) as stage:
        start = np.array(stage.state().x_enc, dtype=float)
        frames, enc = [], []
        for k, delta in enumerate(moves):
            targets = {d: start[AXIS_INDEX[d]] + delta[j] for j, d in enumerate(dofs)}
            state, _ = move_and_settle(stage, targets)
            frames.append(camera.render(np.array(state.x_true, dtype=float), k))
            enc.append(np.array([state.x_enc[AXIS_INDEX[d]] for d in dofs]))
    points = scenario.features.points_px or None
    x0 = tracker.select(frames[0], points=points, n=scenario.features.count)
    positions = [x0]
    lost = np.zeros(len(x0), bool)
    for frame in frames[1:]:
        res = tracker.track(frame)
        lost |= res.lost
        positions.append(res.positions)
    if lost.any():
        raise InputError(f"features {np.flatnonzero(lost).tolist()} were lost during the calibration moves of "
                         f"{move_px:g} px; choose features with more texture (features.points_px) or smaller moves")
    P = np.array(positions)                          # (K, M, 2) px
    E = np.array(enc) - enc[0]                       # (K, n) m, encoder displacement
    D = P - P[0]                                     # (K, M, 2) image displacement
    A, resid = fit_image_map(E, D)                   # (2, n) px/m, residuals px
    A0 = stage_jacobian(np.array([[(optics.image_size[0] - 1) / 2.0, (optics.image_size[1] - 1) / 2.0]]), model,
                        start, dofs=dofs)
    return {
        "tool": "microservo calibrate",
        "dofs": list(dofs),
        "matrix_px_per_um": (A * 1e-6).tolist(),
        "model_matrix_px_per_um": (A0 * 1e-6).tolist(),
        **describe(A, A0),
        "residual_rms_px": float(np.sqrt(np.mean(np.sum(resid ** 2, axis=1)))),
        "residual_max_px": float(np.max(np.hypot(resid[:, 0], resid[:, 1]))),
        "move_px": move_px,
        "moves_um": (E * 1e6).tolist(),
        "features_px": x0.tolist(),
        "displacements_px": D.tolist(),
        "objective": scenario.optics.objective,
        "seed": scenario.run.seed,
        "scenario": scenario.to_dict(),
    }
