"""The safety layer between the controllers and a real stage: every move checked, logged, or only logged (dry run).

The controllers of this package move a Micro-Manager core only through :class:`SafeStage`:

* **travel limits**: a move whose target lies outside the allowed box (absolute stage
  coordinates, µm, per axis) is refused before anything moves;
* **maximum step**: a move longer than ``max_step_um`` (XY, Euclidean) or
  ``max_z_step_um`` (Z) in one command is refused;
* **the feature**: :meth:`SafeStage.check_features` stops on a lost feature and on an
  error beyond ``diverge_px`` (a diverging loop);
* **dry run**: the commands are logged (:attr:`SafeStage.log`, and the ``microservo.mm``
  logger) with the targets they would reach, and nothing is sent; the limits apply to
  those virtual targets.

A refusal or a stop raises :class:`SafetyStop`; :meth:`SafeStage.stop` then halts the
stages (a real stage may still be moving).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from microservo.errors import InputError, MicroservoError

LOG = logging.getLogger("microservo.mm")
#: Why the safety layer stopped: a target outside the travel, a step too long, a lost feature, a diverging error.
REASONS = ("travel", "step", "lost", "diverged")


class SafetyStop(MicroservoError, RuntimeError):
    """The safety layer refused a move or stopped the loop; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def _range(name, value):
    if value is None:
        return None
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise InputError(f"{name} = {value!r}: must be (min, max) in µm") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise InputError(f"{name} = {value!r}: must be two finite numbers, min < max (µm)")
    return lo, hi


def _positive_or_none(name, value):
    if value is None:
        return None
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{name} = {value!r}: must be a finite number > 0 (or None: no limit)")
    return v


@dataclass(frozen=True)
class SafetyLimits:
    """What :class:`SafeStage` allows (None: no limit).

    Attributes
    ----------
    travel_x_um, travel_y_um, travel_z_um : (min, max) or None
        Allowed absolute stage coordinates, µm.
    max_step_um : float or None
        Longest XY move in one command, µm.
    max_z_step_um : float or None
        Longest Z move in one command, µm.
    stop_on_lost : bool
        Stop when the tracker loses a feature.
    diverge_px : float or None
        Stop when a feature's error exceeds this, px.
    dry_run : bool
        Log the commands, send none.
    """

    travel_x_um: tuple | None = None
    travel_y_um: tuple | None = None
    travel_z_um: tuple | None = None
    max_step_um: float | None = None
    max_z_step_um: float | None = None
    stop_on_lost: bool = True
    diverge_px: float | None = None
    dry_run: bool = False

    def __post_init__(self):
        for name in ("travel_x_um", "travel_y_um", "travel_z_um"):
            object.__setattr__(self, name, _range(name, getattr(self, name)))
        for name in ("max_step_um", "max_z_step_um", "diverge_px"):
            object.__setattr__(self, name, _positive_or_none(name, getattr(self, name)))

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Command:
    """One move the layer sent (``sent``) or, in a dry run, logged; positions in µm, ``t_s`` the caller's time."""

    kind: str
    delta_um: tuple
    target_um: tuple
    sent: bool
    t_s: float | None = None


@dataclass
class SafeStage:
    """The moves of one controller on ``core`` (module docstring)."""

    core: object
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    log: list = field(default_factory=list)

    def __post_init__(self):
        self._virtual_xy = None  # dry run: where the commands so far would have put the stages
        self._virtual_z = None

    # ---------------------------------------------------------------- positions

    def xy_um(self) -> tuple[float, float]:
        """The XY position (µm): the stage's, or in a dry run where the logged commands would have put it."""
        if self.limits.dry_run and self._virtual_xy is not None:
            return self._virtual_xy
        x, y = self.core.getXYPosition()
        return float(x), float(y)

    def z_um(self) -> float:
        """The focus position (µm), real or (dry run) virtual."""
        if self.limits.dry_run and self._virtual_z is not None:
            return self._virtual_z
        return float(self.core.getPosition())

    # ---------------------------------------------------------------- moves

    def _check_travel(self, target, axes) -> None:
        for v, a in zip(target, axes):
            lim = getattr(self.limits, f"travel_{a}_um")
            if lim is not None and not lim[0] <= v <= lim[1]:
                where = ", ".join(f"{b} = {w:.3f}" for w, b in zip(target, axes))
                raise SafetyStop("travel", f"refused: the move to {where} µm leaves the travel limit {a} "
                                           f"{lim[0]:g} .. {lim[1]:g} µm (nothing moved)")

    def move_xy_relative(self, dx_um: float, dy_um: float, t_s: float | None = None) -> tuple[float, float]:
        """Move XY by ``(dx_um, dy_um)`` and wait until it is there; returns the target (µm)."""
        d = np.array([dx_um, dy_um], dtype=float)
        if not np.all(np.isfinite(d)):
            raise SafetyStop("step", f"refused: the XY move ({dx_um}, {dy_um}) µm is not finite (nothing moved)")
        step = float(np.hypot(*d))
        if self.limits.max_step_um is not None and step > self.limits.max_step_um:
            raise SafetyStop("step", f"refused: the XY move of {step:.3f} µm exceeds the maximum step "
                                     f"{self.limits.max_step_um:g} µm per command (nothing moved)")
        x, y = self.xy_um()
        target = (x + float(d[0]), y + float(d[1]))
        self._check_travel(target, ("x", "y"))
        if self.limits.dry_run:
            self._virtual_xy = target
            LOG.info("dry run: setRelativeXYPosition(%.4f, %.4f) -> (%.4f, %.4f) µm", d[0], d[1], *target)
        else:
            self.core.setRelativeXYPosition(float(d[0]), float(d[1]))
            self.core.waitForDevice(self.core.getXYStageDevice())
        self.log.append(Command("xy", (float(d[0]), float(d[1])), target, not self.limits.dry_run, t_s))
        return target

    def move_xy_to(self, x_um: float, y_um: float, t_s: float | None = None) -> tuple[float, float]:
        """Move XY to ``(x_um, y_um)`` (a relative move from where it is, checked alike)."""
        x, y = self.xy_um()
        return self.move_xy_relative(float(x_um) - x, float(y_um) - y, t_s)

    def move_z_relative(self, dz_um: float, t_s: float | None = None) -> float:
        """Move the focus drive by ``dz_um`` and wait until it is there; returns the target (µm)."""
        dz = float(dz_um)
        if not math.isfinite(dz):
            raise SafetyStop("step", f"refused: the Z move {dz_um} µm is not finite (nothing moved)")
        if self.limits.max_z_step_um is not None and abs(dz) > self.limits.max_z_step_um:
            raise SafetyStop("step", f"refused: the Z move of {abs(dz):.3f} µm exceeds the maximum step "
                                     f"{self.limits.max_z_step_um:g} µm per command (nothing moved)")
        target = self.z_um() + dz
        self._check_travel((target,), ("z",))
        if self.limits.dry_run:
            self._virtual_z = target
            LOG.info("dry run: setRelativePosition(%.4f) -> %.4f µm", dz, target)
        else:
            self.core.setRelativePosition(dz)
            self.core.waitForDevice(self.core.getFocusDevice())
        self.log.append(Command("z", (dz,), (target,), not self.limits.dry_run, t_s))
        return target

    def move_z_to(self, z_um: float, t_s: float | None = None) -> float:
        """Move the focus drive to ``z_um`` (relative from where it is, checked alike)."""
        return self.move_z_relative(float(z_um) - self.z_um(), t_s)

    # ---------------------------------------------------------------- the feature

    def check_features(self, lost, worst_error_px: float, t_s: float | None = None) -> None:
        """Stop on a lost feature or a diverging error (:class:`SafetyStop`)."""
        lost = np.asarray(lost, dtype=bool)
        at = "" if t_s is None else f" at t = {t_s:.3f} s"
        if self.limits.stop_on_lost and lost.any():
            raise SafetyStop("lost", f"feature(s) {np.flatnonzero(lost).tolist()} lost{at}; stage stopped")
        d = self.limits.diverge_px
        if d is not None and not worst_error_px <= d:
            raise SafetyStop("diverged", f"feature error {worst_error_px:.1f} px exceeds {d:g} px{at}; "
                                         "stage stopped")

    def stop(self) -> None:
        """Halt the XY stage and the focus drive (nothing in a dry run)."""
        if self.limits.dry_run:
            return
        for label in (self.core.getXYStageDevice(), self.core.getFocusDevice()):
            if label:
                self.core.stop(label)
