"""What every stage gives the co-simulation loop: one interface, whichever FMU is behind it.

The built-in StageServo (:class:`microservo.fmus.stage.StageFMU`) and your own FMU mapped onto
the axes (:class:`microservo.fmus.mapped.MappedStage`) both implement :class:`Stage`, so the
master, focal stacks, the focus servo and the thermal hold do not know which they step.

Vectors are per axis in the order of :data:`microservo.fmus.axes.AXES` (X, Y, Z, THETA), SI
units (m, m/s, rad, A). An axis a stage does not have reads 0 (it does not move); a
quantity it does not report reads NaN (current, velocity, following error) or False
(saturation).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from microservo.errors import FMUParameterError
from microservo.fmus.axes import AXES

#: ``mode`` values of :meth:`Stage.step_samples`: the axis takes a velocity, or a position target.
MODE_VELOCITY, MODE_POSITION = 0, 1


@dataclass(frozen=True)
class StageState:
    """Outputs of the stage at one communication point (for a stage with an inner loop: the values at its last tick at or before it).

    Attributes
    ----------
    time : float
        Communication time, s.
    x_true, x_enc, v, following_error, current : numpy.ndarray, shape (4,)
        Per axis X, Y, Z, THETA: true position (m; rad) including thermal growth,
        encoder position (count x count size), velocity (m/s; rad/s), set-point minus
        encoder position, motor current (A).  Read-only views of one buffer.
    saturated : numpy.ndarray of bool, shape (4,)
        Amplifier current or voltage limit active.
    ticks : int
        PID ticks executed since initialization.
    """

    time: float
    x_true: np.ndarray
    x_enc: np.ndarray
    v: np.ndarray
    following_error: np.ndarray
    current: np.ndarray
    saturated: np.ndarray
    ticks: int

    @classmethod
    def _made(cls, *values) -> "StageState":
        """The state of ``values`` in field order, set as the frozen ``__init__`` sets them (without its
        per-field ``object.__setattr__`` calls: a stage makes one per frame)."""
        out = object.__new__(cls)
        out.__dict__.update(zip(_STATE_FIELDS, values))
        return out


@dataclass(frozen=True)
class StageSamples:
    """Outputs of the stage at ``n`` successive communication points (:meth:`StageFMU.step_samples`).

    Attributes
    ----------
    t_s : numpy.ndarray, shape (n,)
        Communication times, s (each the previous plus ``h``, as successive :meth:`StageFMU.step` calls give).
    x_true, x_enc, v, following_error, current : numpy.ndarray, shape (n, 4)
        Per point and axis X, Y, Z, THETA, as in :class:`StageState`. Read-only views of one buffer.
    saturated : numpy.ndarray of bool, shape (n, 4)
    last : StageState
        The state at the last point (``ticks`` included; the other points do not read ticks).
    """

    t_s: np.ndarray
    x_true: np.ndarray
    x_enc: np.ndarray
    v: np.ndarray
    following_error: np.ndarray
    current: np.ndarray
    saturated: np.ndarray
    last: StageState

    @classmethod
    def _made(cls, *values) -> "StageSamples":
        """:meth:`StageState._made` for samples."""
        out = object.__new__(cls)
        out.__dict__.update(zip(_SAMPLES_FIELDS, values))
        return out


_STATE_FIELDS = tuple(StageState.__dataclass_fields__)
_SAMPLES_FIELDS = tuple(StageSamples.__dataclass_fields__)


@dataclass(frozen=True)
class ParameterInfo:
    """One tunable parameter of the model description (start value in its SI unit)."""

    name: str
    value_reference: int
    type: str
    unit: str | None
    start: float | int
    description: str



def one_mode_command(name: str, command: str, own_mode: int, axes, v_cmd, x_target, mode) -> np.ndarray | None:
    """The command (4,) that :meth:`Stage.step_samples`' arguments give a stage whose axes all take one kind of
    command (``command``, mode ``own_mode``): ``x_target`` for position, ``v_cmd`` for velocity, None to keep
    the last. A ``mode`` given must be ``own_mode`` on each of ``axes`` (names); raises
    :class:`~microservo.errors.FMUParameterError` naming the argument otherwise."""
    if mode is not None:
        modes = [int(mode)] * len(AXES) if np.isscalar(mode) else [int(x) for x in mode]
        if len(modes) != len(AXES):
            raise FMUParameterError(f"mode has {len(modes)} entries; allowed {len(AXES)} (X, Y, Z, THETA)", "mode")
        wrong = [a for a in axes if modes[AXES.index(a)] != own_mode]
        if wrong:
            raise FMUParameterError(f"mode = {modes}: {name} takes {command} commands only (stage.command), so axes "
                                    f"{wrong} must be in mode {own_mode}", "mode")
    cmd = x_target if own_mode == MODE_POSITION else v_cmd
    if cmd is None:
        return None
    cmd = np.asarray(cmd, dtype=float)
    if cmd.shape != (len(AXES),):
        what = "x_target" if own_mode == MODE_POSITION else "v_cmd"
        raise FMUParameterError(f"{what} has shape {cmd.shape}; allowed {len(AXES)} values (X, Y, Z, THETA)", what)
    return cmd


class ClosingStage:
    """What every stage class shares: ``with`` closes it, and so does its collection (best effort)."""

    def close(self) -> None:  # pragma: no cover - each stage has its own
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass


@runtime_checkable
class Stage(Protocol):
    """A stage the loop can step (module docstring).

    Attributes
    ----------
    name : str
        What the stage is, for messages ("StageServo", the FMU's model name).
    fmu_file : pathlib.Path
        The .fmu it runs.
    axes : tuple of str
        The axes it moves (a subset of ``AXES``).
    commands : tuple of str
        How its axes are commanded: ``("velocity", "position")`` when each axis takes
        either (``mode`` per axis), or the one it takes.
    has_encoders : bool
        ``x_enc`` is an encoder reading of its own (else it repeats ``x_true``).
    has_thermal_growth : bool
        Its parameters model the lead screws' thermal growth (``dT_amp``, ``tau_thermal``).
    time : float
        The current communication time, s.
    """

    name: str
    fmu_file: Path
    axes: tuple
    commands: tuple
    has_encoders: bool
    has_thermal_growth: bool

    @property
    def time(self) -> float: ...

    def state(self) -> StageState:
        """The outputs now, without stepping."""

    def step_samples(self, h: float, n: int, v_cmd: Sequence[float] | np.ndarray | None = None,
                     x_target: Sequence[float] | np.ndarray | None = None,
                     mode: Sequence[int] | int | None = None) -> StageSamples:
        """``n`` communication steps of ``h`` s with the inputs held: velocity commands ``v_cmd``
        (m/s, rad/s) for axes in :data:`MODE_VELOCITY`, position targets ``x_target`` (m, rad)
        for axes in :data:`MODE_POSITION`; None keeps the last. The outputs after each step."""

    def parameters(self) -> dict:
        """The FMU's parameters: name -> :class:`ParameterInfo` (start values in SI)."""

    def reset(self) -> None:
        """Back to t = 0 with the same parameters, inputs zero."""

    def close(self) -> None:
        """Release the FMU (idempotent)."""
