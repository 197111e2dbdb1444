"""The master's view of a stage: one velocity command per controlled dof and frame, whatever the stage takes.

The eq. 17 law computes a velocity command ``u(k)`` (m/s, rad/s) per frame. A stage whose
axes take velocities gets ``u(k)`` over the period; a stage whose axes take position
set-points (``[stage] command = "position"``) gets the set-point integrated once per frame,

    s(k) = s(k-1) + u(k) T,        s(-1) = the encoder position at the start,

held over ``[kT, (k+1)T]`` (for an ideal position stage that is eq. 15 itself). Z can
be given a position target of its own (the focus servo). The analysis identifies a
stage through this same drive, so it models the loop that runs.

A command may also take effect inside a period (:meth:`StageDrive.step_frame_timed`, the rig's
readout, computation and jitter): the communication step holding that instant is split there,
the new velocity (or the set-point's increment ``u T``) set at it, and the stage's own PID sees
it at its next tick. The samples are those of the unsplit grid.
"""
from __future__ import annotations

import numpy as np

from microservo.errors import InputError
from microservo.fmus.axes import AXES, AXIS_INDEX
from microservo.fmus.interface import MODE_POSITION, MODE_VELOCITY, Stage, StageSamples


class StageDrive:
    """Velocity commands of ``dofs`` into ``stage``, commanded as ``command`` says (module docstring).

    Parameters
    ----------
    stage : Stage
    dofs : sequence of str
        The axes the servo commands (``controller.dofs``).
    command : {"velocity", "position"}
        How the stage's servoed axes are commanded.
    z_position : bool
        Z takes a position target of its own (:meth:`step_frame`'s ``z_target``).
    """

    def __init__(self, stage: Stage, dofs, command: str = "velocity", z_position: bool = False):
        if command not in stage.commands:
            raise InputError(f"stage.command = {command!r}: {stage.name} takes {' or '.join(stage.commands)} commands")
        if z_position and "position" not in stage.commands:
            raise InputError(f"focus.enabled = true: the focus servo moves Z to position targets, and {stage.name} "
                             "takes velocity commands only")
        missing = [d for d in dofs if d not in stage.axes] + (["z"] if z_position and "z" not in stage.axes else [])
        if missing:
            raise InputError(f"controller.dofs = {list(dofs)!r}: {stage.name} does not move {missing} "
                             f"(its axes: {list(stage.axes)})")
        self.stage, self.command = stage, command
        self.index = [AXIS_INDEX[d] for d in dofs]
        self.v_cmd = np.zeros(len(AXES))
        self.x_target = None
        self.mode = None
        if command == "position" or z_position:
            self.x_target = np.zeros(len(AXES))
            if command == "position":  # every axis holds its encoder position until commanded
                self.x_target[:] = stage.state().x_enc
            mode = [MODE_POSITION if command == "position" else MODE_VELOCITY] * len(AXES)
            if z_position:
                mode[AXIS_INDEX["z"]] = MODE_POSITION
            self.mode = tuple(mode)

    def step_frame(self, T: float, substeps: int, u, z_target: float | None = None) -> StageSamples:
        """Apply ``u`` (one value per dof) over one period ``T`` in ``substeps`` communication steps."""
        if self.command == "position":
            self.x_target[self.index] += np.asarray(u, dtype=float) * T
        else:
            self.v_cmd[:] = 0.0
            self.v_cmd[self.index] = u
        if z_target is not None:
            self.x_target[AXIS_INDEX["z"]] = z_target
        if self.mode is None:
            return self.stage.step_samples(T / substeps, substeps, v_cmd=self.v_cmd)
        return self.stage.step_samples(T / substeps, substeps, v_cmd=self.v_cmd, x_target=self.x_target,
                                       mode=self.mode)

    def _set(self, u, increment: bool, T: float) -> None:
        if self.command == "position":
            if increment:
                self.x_target[self.index] += np.asarray(u, dtype=float) * T
        else:
            self.v_cmd[:] = 0.0
            self.v_cmd[self.index] = u

    def _steps(self, h: float, n: int) -> StageSamples:
        if self.mode is None:
            return self.stage.step_samples(h, n, v_cmd=self.v_cmd)
        return self.stage.step_samples(h, n, v_cmd=self.v_cmd, x_target=self.x_target, mode=self.mode)

    def step_frame_timed(self, T: float, substeps: int, u_start, changes=(), z_target: float | None = None
                         ) -> StageSamples:
        """One period ``T`` in ``substeps`` communication steps, the commands changing inside it.

        ``u_start``: the command in effect at the period's start (already applied: a position
        stage's set-point is not advanced for it). ``changes``: ``(offset_s, u)`` in time order,
        ``0 <= offset_s < T``, each a command taking effect ``offset_s`` after the period's start
        (a position stage's set-point advances by ``u T`` there). The samples are at the ends
        of the ``substeps`` steps, as :meth:`step_frame` records them.
        """
        h = T / substeps
        self._set(u_start, False, T)
        if z_target is not None:
            self.x_target[AXIS_INDEX["z"]] = z_target
        pending = list(changes)
        parts: list[StageSamples] = []
        i = 0
        while i < substeps:
            t0 = i * h
            while pending and pending[0][0] <= t0 + 1e-12 * T:  # at (or rounding-close to) a grid point
                self._set(pending.pop(0)[1], True, T)
            inside = [c for c in pending if c[0] < t0 + h - 1e-12 * T]
            if not inside:  # no change before the next grid point: run to it (or to the step holding the next one)
                nxt = substeps if not pending else min(substeps, int((pending[0][0] + 1e-12 * T) // h))
                n = max(1, nxt - i)
                parts.append(self._steps(h, n))
                i += n
                continue
            t = t0
            for off, u in inside:  # split the step at each change inside it; keep its end sample only
                if off > t:
                    self._steps(off - t, 1)
                self._set(u, True, T)
                pending.pop(0)
                t = off
            parts.append(self._steps(t0 + h - t, 1))
            i += 1
        return _concat(parts)


def _concat(parts: list[StageSamples]) -> StageSamples:
    """One :class:`StageSamples` of successive ones (their last state the last's)."""
    if len(parts) == 1:
        return parts[0]
    cat = {f: np.concatenate([getattr(p, f) for p in parts]) for f in
           ("t_s", "x_true", "x_enc", "v", "following_error", "current", "saturated")}
    return StageSamples(**cat, last=parts[-1].last)
