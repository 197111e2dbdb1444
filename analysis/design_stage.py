"""The stage model of a design: the built-in stage's PID loop, an identified model, or the ideal integrator."""
from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np

from microservo.analysis import models, stage_model
from microservo.analysis.design import DesignInputs
from microservo.analysis.identify import identified_stage
from microservo.cosim import scenario as scenario_mod
from microservo.errors import InputError

#: ``DesignInputs.stage_model``: "auto" (the physical model for the built-in StageServo taking velocity
#: commands, else identified), "physical" (:mod:`microservo.analysis.stage_model`, the built-in
#: StageServo in velocity mode only) or "identified" (:mod:`microservo.analysis.identify`).
STAGE_MODELS = ("auto", "physical", "identified")


@dataclass(frozen=True)
class StageModel:
    """The per-axis stage models of a design (a sequence of them, as :mod:`microservo.analysis.models` takes).

    Attributes
    ----------
    kind : str
        "physical" (:mod:`microservo.analysis.stage_model`) or "identified" (:mod:`microservo.analysis.identify`).
    dofs : tuple of str
    systems : tuple of control.LTI
        One per dof: velocity command (m/s, rad/s) -> true position (m, rad), ``dt = T``.
    identification : microservo.analysis.identify.StageIdentification or None
        The identification behind an identified model.
    """

    kind: str
    dofs: tuple
    systems: tuple
    identification: object = None

    def __iter__(self):
        return iter(self.systems)

    def __len__(self) -> int:
        return len(self.systems)

    def __getitem__(self, i):
        return self.systems[i]

    @property
    def label(self) -> str:
        """What the model is, in words (``figures()["stage_model"]``)."""
        if self.kind == "physical":
            return "stage PID loop (FMU parameters)"
        if self.kind == "ideal":  # the ideal integrator with a fractional delay (delayed_stage)
            return "ideal integrator T/(z-1)"
        i = self.identification
        return f"identified from the stage's response ({i.stage_name}, {i.command} commands)"

    def summary(self) -> dict:
        """JSON-ready: the kind and, per axis, the model's order and (identified) orders, NRMSE, seeds."""
        out = {"kind": self.kind, "label": self.label, "axes": {}}
        for d, sys in zip(self.dofs, self.systems):
            out["axes"][d] = {"states": int(control.ss(sys).nstates)}
        if self.identification is not None:
            ident = self.identification.summary()
            out.update({k: v for k, v in ident.items() if k != "axes"})
            for d in self.dofs:
                out["axes"][d].update(ident["axes"][d])
        return out


def stage_model_kind(design: DesignInputs) -> str:
    """"physical" or "identified": ``design.stage_model`` with "auto" resolved (:data:`STAGE_MODELS`).

    Raises
    ------
    InputError
        An unknown choice, or "physical" for a stage the physical model does not describe.
    """
    sc = design.scenario
    own_fmu = bool(sc is not None and (sc.stage.fmu or sc.stage.ssp))
    command = sc.stage.command if sc is not None else "velocity"
    if design.stage_model not in STAGE_MODELS:
        raise InputError(f"stage model {design.stage_model!r}: must be one of {', '.join(STAGE_MODELS)}")
    if design.stage_model == "auto":
        return "identified" if own_fmu or command != "velocity" else "physical"
    if design.stage_model == "physical" and (own_fmu or command != "velocity"):
        what = (f"stage.ssp = {sc.stage.ssp!r}" if own_fmu and sc.stage.ssp else f"stage.fmu = {sc.stage.fmu!r}"
                if own_fmu else f"stage.command = {command!r}")
        raise InputError(f"stage model 'physical': it models the built-in StageServo taking velocity commands, "
                         f"not {what}; use 'identified' (or 'auto')")
    return design.stage_model


def stage_for(design: DesignInputs) -> StageModel | None:
    """The stage model of a design (None for the ideal integrator), as :func:`stage_model_kind` chooses.

    Physical: :func:`microservo.analysis.stage_model.discrete_stage_models` of ``stage_params``.
    Identified: :func:`microservo.analysis.identify.identified_stage` of the design's stage at
    ``T`` through the master's drive, with the defaults of that module (seed 1; travel
    ``identify.DEFAULT_TRAVEL``; speed budget the built-in stage's ``<axis>.v_max`` with the
    overrides, else that module's rule), identified once per process for each (FMU file
    content, parameters, mapping, command, dofs, T).
    """
    if not design.stage_dynamics:
        return None
    dofs = tuple(design.dofs)
    if stage_model_kind(design) == "physical":
        systems = stage_model.discrete_stage_models(design.T_s, dofs, design.stage_params)
        return StageModel("physical", dofs, tuple(systems))
    ident = identified_stage(stage_scenario(design), dofs, design.T_s)
    return StageModel("identified", dofs, ident.systems, ident)


def stage_scenario(design: DesignInputs):
    """The scenario whose stage a design identifies (the default one with ``stage_params`` if it has none)."""
    if design.scenario is not None:
        return design.scenario
    return scenario_mod.load(None).replace(stage__params=dict(design.stage_params))


def delayed_stage(design: DesignInputs, stage, tau_s: float):
    """The stage of a design with its command delayed by ``tau_s`` (s): ``(stage, whole_frames)``.

    ``tau_s = (d + alpha) T``: ``d`` whole frames (returned, for :func:`models.servo_loop`'s shift
    register) and the fraction ``alpha`` inside the stage model. The physical model: the modified
    z-transform of its continuous PID loop with the hold starting ``alpha T`` (plus its PID tick)
    late, exact for that model (:func:`microservo.analysis.stage_model.discrete_stage`). An identified
    model or the ideal integrator: the held command split at ``alpha T``,
    ``G(z) ((1 - alpha) + alpha z^-1)`` (:func:`models.split_hold`), exact for the integrator.
    """
    T = design.T_s
    whole = int(math.floor(tau_s / T + 1e-9))
    alpha = max(0.0, tau_s / T - whole)
    if alpha < 1e-9:
        return stage, whole
    if isinstance(stage, StageModel) and stage.kind == "physical":
        params = stage_model.fmu_parameters(design.stage_params)
        ticks = stage_model.INPUT_DELAY_TICKS + alpha * T * params["pid_rate_hz"]
        if ticks / params["pid_rate_hz"] >= T:  # the PID tick carries the hold into the next frame
            whole, ticks = whole + 1, ticks - T * params["pid_rate_hz"]
        systems = tuple(stage_model.discrete_stage(T, a, params, ticks) for a in stage.dofs)
        return StageModel("physical", stage.dofs, systems), whole
    base = [models.ideal_stage(T)] * len(design.dofs) if stage is None else list(stage)
    systems = tuple(models.split_hold(g, alpha) for g in base)
    if stage is None:
        return StageModel("ideal", tuple(design.dofs), systems), whole
    return StageModel(stage.kind, stage.dofs, systems, stage.identification), whole


def stage_label(stage) -> str:
    """What ``stage`` (as :func:`microservo.analysis.prediction.figures` takes it) is, in words."""
    if stage is None:
        return "ideal integrator T/(z-1)"
    return stage.label if isinstance(stage, StageModel) else "given per-axis models"


def held_velocity_response(sys, T: float, v: float = 1e-3, on_frames: int = 10, frames: int = 30) -> np.ndarray:
    """Position (m) of a stage model at frame times ``0..frames`` for ``v`` m/s held over frames ``0..on_frames-1``, then 0."""
    k = np.arange(frames + 1)
    return np.squeeze(control.forced_response(sys, T=k * T, U=np.where(k < on_frames, v, 0.0)).outputs)
