"""Point-to-point moves through any stage: position targets held until the encoders settle on them.

What a real acquisition does between frames (a focal stack's Z steps, a calibration's X/Y
moves): command the stage's axes to position targets, the other axes held where their
encoders are, and poll until settled.
"""
from __future__ import annotations

import numpy as np

from microservo.errors import AcquisitionError, InputError
from microservo.fmus.axes import AXES, AXIS_INDEX
from microservo.fmus.interface import MODE_POSITION, Stage, StageState


def move_and_settle(stage: Stage, targets_m: dict, *, settle_tol_m: float = 0.25e-6, poll_s: float = 1e-3,
                    settle_polls: int = 3, timeout_s: float = 2.0) -> tuple[StageState, float]:
    """Move the axes of ``targets_m`` (axis name -> position, m or rad) there and step until settled.

    Every axis is put in position mode: the named ones go to their targets, the others hold
    their encoder positions at the start. Settled means ``|target - x_enc| <= settle_tol_m``
    and, where the stage reports it, ``|following_error| <= settle_tol_m``, for every named
    axis at ``settle_polls`` consecutive communication points ``poll_s`` apart. Returns
    ``(state, elapsed_s)``; raises :class:`AcquisitionError` after ``timeout_s`` of
    simulated time.
    """
    if "position" not in stage.commands:
        raise InputError(f"{stage.name} takes velocity commands only: moves to positions (focal stacks, "
                         "calibration) need a stage that takes position set-points")
    missing = [a for a in targets_m if a not in stage.axes]
    if missing:
        raise InputError(f"{stage.name} does not move {missing} (its axes: {list(stage.axes)})")
    target = np.array(stage.state().x_enc, dtype=float)
    idx = [AXIS_INDEX[a] for a in targets_m]
    for a, v in targets_m.items():
        target[AXIS_INDEX[a]] = float(v)
    n_max = max(1, int(np.ceil(timeout_s / poll_s)))
    ok = 0
    state = stage.step_samples(poll_s, 1, x_target=target, mode=MODE_POSITION).last
    for n in range(1, n_max + 1):
        err = np.abs(target[idx] - state.x_enc[idx])
        fe = np.abs(state.following_error[idx])
        settled = bool(np.all(err <= settle_tol_m) and np.all(~(fe > settle_tol_m)))  # NaN: not reported
        ok = ok + 1 if settled else 0
        if ok >= settle_polls:
            return state, n * poll_s
        state = stage.step_samples(poll_s, 1).last
    where = ", ".join(f"{AXES[i]} at {state.x_enc[i] * 1e6:.3f} µm (target {target[i] * 1e6:.3f})" for i in idx)
    raise AcquisitionError(f"{stage.name} did not settle within {timeout_s:g} s: {where}, "
                           f"tolerance {settle_tol_m * 1e6:.3f} µm")
