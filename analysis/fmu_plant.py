"""The design's stage FMU stepped as the master steps it: the plant of the analysis' simulated steps.

The linear stage models (:mod:`microservo.analysis.stage_model`, :mod:`microservo.analysis.identify`)
leave out what the FMU does between and beyond its PID ticks: a command reaches the PID at the next
tick of the FMU's own grid and the reported state is that of the last tick (73.3 ticks a frame, so the
phase cycles over three frames), Coulomb friction, encoder counts, the set-point's clamp and slew, the
current and voltage limits. Each is a fraction of a micrometre in a step's transient, which is most of a
pixel at 500X; a settling time read at the 2 % band moves by several frames when a lightly damped
response grazes the band.

:func:`microservo.analysis.robust.simulate_step` therefore steps the FMU itself, through the master's
drive (:class:`microservo.cosim.loop.drive.StageDrive`, the same command timing), when the design has
stage dynamics; the camera is ideal there (features at ``x = J p``), the tracker exact or with its
measured noise (:mod:`microservo.analysis.tracker_noise`, the ``noise_px`` of ``simulate_step``). The poles, margins and the LTI step response stay python-control's, on the linear models.
"""
from __future__ import annotations

import numpy as np

from microservo.analysis.design import DesignInputs
from microservo.analysis.design_stage import stage_scenario
from microservo.controllers.law import limit_velocity
from microservo.cosim import components
from microservo.cosim.loop.drive import StageDrive
from microservo.fmus.axes import AXIS_INDEX


class FmuPlant:
    """The stage FMU of ``design`` (its scenario's stage, or the built-in one with ``stage_params``).

    Positions are of the controlled dofs relative to the start (m, rad). Use as a context manager, or
    call :meth:`close`: the FMU instance is released there.
    """

    def __init__(self, design: DesignInputs):
        sc = stage_scenario(design)
        self.stage = components.build_stage(sc)
        try:
            self.drive = StageDrive(self.stage, design.dofs, sc.stage.command)
            self.index = [AXIS_INDEX[d] for d in design.dofs]
            self._x0 = np.asarray(self.stage.state().x_true, dtype=float)[self.index]
        except Exception:
            self.stage.close()
            raise
        self._x = self._x0.copy()
        self.substeps = int(sc.run.stage_samples_per_frame)
        v = sc.controller.v_max_mm_s * 1e-3  # as components.velocity_limits: none for THETA
        self.v_max = np.array([v if d != "theta" else np.inf for d in design.dofs])

    def positions(self) -> np.ndarray:
        """The controlled dofs' true positions relative to the start (m, rad)."""
        return self._x - self._x0

    def limit(self, u) -> np.ndarray:
        """The law's velocity limit (``controller.v_max_mm_s``, the whole vector scaled), as the master applies it."""
        return limit_velocity(u, self.v_max)

    def advance(self, T: float, u_start, changes) -> None:
        """One period ``T``: ``u_start`` in effect at its start, ``changes`` ``(offset_s, u)`` inside it."""
        samples = self.drive.step_frame_timed(T, self.substeps, np.asarray(u_start, dtype=float), changes)
        self._x = np.asarray(samples.last.x_true, dtype=float)[self.index]

    def close(self) -> None:
        self.stage.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
