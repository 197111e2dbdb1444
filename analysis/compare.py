"""Prediction against co-simulation: python-control's step response beside the co-simulated one.

For one scenario the *prediction* is the closed loop of :mod:`microservo.analysis.prediction` (eq. 15
closed by eq. 17, the latency ``z^-d`` and the scenario's stage model,
:func:`microservo.analysis.design_stage.stage_for`: the built-in stage's linearised PID loop of
:mod:`microservo.analysis.stage_model`, or your own stage identified) driven by the scenario's step;
the *co-simulation* is :func:`microservo.cosim.loop.master.run_scenario` of the same scenario (seed 1
unless the scenario says otherwise). Both responses are reduced by the same definition,
:func:`microservo.cosim.metrics.step_metrics` (``control.step_info`` on the frame-time samples,
settling band ``max(2 % of the step, deadband)``), over the same horizon (the run's
frames), so a difference is a difference of the loops, not of the bookkeeping.

Where they part, and why
------------------------
The linear model leaves out what the co-simulated stage and camera do that is not
linear (:mod:`microservo.analysis.stage_model` lists them). Four mechanisms can move the figures;
:func:`diagnose` sizes each on the run's own series (cheap, always computed):

* **deadband** -- the controller does not act while the set's RMS error is within
  ``deadband_px``: the response freezes somewhere inside the band instead of converging
  (a steady-state error the linear model does not have) and a decaying oscillation is
  caught early;
* **a_max slew** -- the FMU slews its set-point velocity at ``a_max``: a command change
  ``dv`` reaches the set-point ``dv / a_max`` later and the set-point lags the linear
  model's instant velocity step by ``dv^2 / (2 a_max)`` (m; px through the optics). It
  matters where the deadbeat-sized first command is large: the 50 px step at 20X;
* **saturation** -- the command clipped at ``v_max`` (the law's or the FMU's) and the
  amplifier's current/voltage limits (the stage series' ``saturated`` flags);
* **encoder quantisation** -- the PID holds whole encoder counts: one count is a larger
  fraction of a pixel the higher the magnification, a good part of the 1 px deadband at 500X.

:func:`attribute` settles the question by experiment: it re-runs the scenario with
each mechanism removed in turn (deadband 0; ``a_max`` 660 m/s^2; limits lifted;
8·10^6 counts/mm: the tops of the parameters' physical ranges) and names the mechanisms whose removal alone brings the parted figure
back within its tolerance (else the one that closes most of the gap).
Tolerances: settling time one vision period ``T`` (both are read on the frame grid, so
agreement means the same frame or the next); overshoot the settling band as a
percentage of the step (2 %-points for the paper's 50 px step and 1 px deadband:
inside the band the controller does not act, so the co-simulation cannot be held to
less). A lightly damped design (one frame of latency) reaches its band at a peak, so
its settling time jumps by half periods for a small change of amplitude: there the
settling time is ill-conditioned and the table says so.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from microservo.analysis.design import design_from_scenario, design_matrices
from microservo.analysis.design_stage import stage_for
from microservo.analysis.prediction import closed_loop, figures, step_response
from microservo.cosim import components
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.loop.master import run_scenario
from microservo.cosim.metrics import feature_mean, settling_band_px, step_metrics
from microservo.cosim.output.run import summarize
from microservo.cosim.output.terminal import format_table as _fmt
from microservo.cosim.output.terminal import progress as progress_bar
from microservo.cosim.paper_table import OBJECTIVES
from microservo.errors import InputError
from microservo.fmus.axes import AXIS_INDEX

#: The paper's four objectives (Table 1 order).
#: Seed of the co-simulated run of a comparison (the scenario's own seed is replaced).
COMPARE_SEED = 1
#: Damping ratio below which a settling-time difference is called ill-conditioned.
LIGHT_DAMPING = 0.3

#: Mechanisms the linear model leaves out, each with the scenario overrides that remove it
#: from the co-simulation (``{axis}`` expands to every controlled dof). SI in stage params.
ABLATIONS: dict[str, dict] = {
    "deadband": {"controller": {"deadband_px": 0.0}},
    "a_max slew": {"stage": {"{axis}.a_max": 660.0}},
    "saturation": {"controller": {"v_max_mm_s": 1.0e4},
                   "stage": {"{axis}.v_max": 10.0, "{axis}.i_max": 5.0e3, "{axis}.v_supply": 4.8e4}},
    "encoder quantisation": {"stage": {"{axis}.counts_per_mm": 8.0e6}},
}


@dataclass(frozen=True)
class Figures:
    """Step figures of one response (s, %, px); NaN when not defined (never settled)."""
    settling_time_s: float
    overshoot_pct: float
    rise_time_s: float
    settled: bool

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Comparison:
    """Prediction and co-simulation of one scenario, on the frame times ``t_s``.

    ``predicted_px`` and ``cosim_px`` are the displacement along the step (px, 0 at the
    start, the step size at the target); ``cosim_px`` is the mean measured feature
    position (what the controller sees), as :func:`microservo.cosim.metrics.step_metrics` reads it.
    """
    label: str
    objective: str
    latency_frames: int
    l: object
    q: object
    T_s: float
    step_px: float
    band_px: float
    predicted: Figures
    cosim: Figures
    status: str
    steady_state_error_um: float
    stable: bool
    spectral_radius: float
    min_damping: float | None
    t_s: np.ndarray
    predicted_px: np.ndarray
    cosim_px: np.ndarray
    diagnostics: dict
    ablations: dict = field(default_factory=dict)   # mechanism -> {"settling_time_s", "overshoot_pct", "rms_diff_px"}

    @property
    def settling_diff_s(self) -> float:
        return self.cosim.settling_time_s - self.predicted.settling_time_s

    @property
    def overshoot_diff_pct(self) -> float:
        return self.cosim.overshoot_pct - self.predicted.overshoot_pct

    @property
    def overshoot_tolerance_pct(self) -> float:
        return 100.0 * self.band_px / self.step_px

    @property
    def rms_diff_px(self) -> float:
        """RMS over the frames of co-simulated minus predicted displacement, px."""
        return float(np.sqrt(np.nanmean((self.cosim_px - self.predicted_px) ** 2)))

    def settling_agrees(self) -> bool:
        """Both settle within one vision period of each other (or neither settles)."""
        a, b = self.predicted.settling_time_s, self.cosim.settling_time_s
        if not (math.isfinite(a) and math.isfinite(b)):
            return not (math.isfinite(a) or math.isfinite(b))
        return abs(a - b) <= self.T_s * (1 + 1e-9)

    def overshoot_agrees(self) -> bool:
        return abs(self.overshoot_diff_pct) <= self.overshoot_tolerance_pct + 1e-9

    def parted(self) -> list[str]:
        """The figures that disagree beyond their tolerance: "settling", "overshoot"."""
        return [name for name, ok in (("settling", self.settling_agrees()), ("overshoot", self.overshoot_agrees()))
                if not ok]

    def reasons(self) -> dict[str, list[str]]:
        """Why each parted figure parts: the mechanisms :func:`attribute` found (when it ran),
        else the ones :func:`diagnose` sizes as material; plus the ill-conditioning note."""
        out: dict[str, list[str]] = {}
        for fig in self.parted():
            if self.ablations:
                why = _closing(self, fig)
            else:
                why = [m for m, d in self.diagnostics["mechanisms"].items() if d["material"]]
            if fig == "settling" and self.min_damping is not None and self.min_damping < LIGHT_DAMPING:
                why.append(f"lightly damped (zeta {self.min_damping:.2f}): settling moves by half periods")
            out[fig] = why or ["unattributed (tracker noise, Coulomb friction)"]
        return out

    def reason_text(self) -> str:
        """``"settling: deadband; overshoot: a_max slew"`` (empty when they agree)."""
        return "; ".join(f"{fig}: {', '.join(why)}" for fig, why in self.reasons().items())

    def as_dict(self) -> dict:
        return {
            "label": self.label, "objective": self.objective, "latency_frames": self.latency_frames,
            "l_s2": np.asarray(self.l, dtype=float).tolist(), "q_per_px2": np.asarray(self.q, dtype=float).tolist(),
            "T_s": self.T_s, "step_px": self.step_px, "settling_band_px": self.band_px,
            "seed": COMPARE_SEED, "status": self.status, "stable": self.stable,
            "spectral_radius": self.spectral_radius, "min_damping": self.min_damping,
            "predicted": self.predicted.as_dict(), "cosim": self.cosim.as_dict(),
            "steady_state_error_um": self.steady_state_error_um,
            "settling_diff_s": self.settling_diff_s, "overshoot_diff_pct": self.overshoot_diff_pct,
            "settling_tolerance_s": self.T_s, "overshoot_tolerance_pct": self.overshoot_tolerance_pct,
            "rms_diff_px": self.rms_diff_px, "settling_agrees": self.settling_agrees(),
            "overshoot_agrees": self.overshoot_agrees(), "parted": self.parted(), "reasons": self.reasons(),
            "diagnostics": self.diagnostics, "ablations": self.ablations,
            "series": {"t_s": self.t_s.tolist(), "predicted_px": self.predicted_px.tolist(),
                       "cosim_px": self.cosim_px.tolist()},
        }


def _closing(c: Comparison, fig: str) -> list[str]:
    """Mechanisms whose removal alone brings ``fig`` within tolerance, else the one closing most of the gap."""
    def gap(settle, over):
        if fig == "settling":
            a = c.predicted.settling_time_s
            if not (math.isfinite(a) and math.isfinite(settle)):
                return 0.0 if not (math.isfinite(a) or math.isfinite(settle)) else math.inf
            return abs(settle - a)
        return abs(over - c.predicted.overshoot_pct)

    tol = c.T_s * (1 + 1e-9) if fig == "settling" else c.overshoot_tolerance_pct + 1e-9
    base = gap(c.cosim.settling_time_s, c.cosim.overshoot_pct)
    gaps = {m: gap(a["settling_time_s"], a["overshoot_pct"]) for m, a in c.ablations.items()}
    within = [m for m, g in gaps.items() if g <= tol]
    if within:
        return within
    best = min(gaps, key=gaps.get, default=None)
    return [best] if best is not None and gaps[best] < base else []


def paper_overrides(objective: str) -> list[str]:
    """The paper's scenario at ``objective``: the defaults with ``optics.objective`` set."""
    if objective not in OBJECTIVES:
        raise InputError(f"objective = {objective!r}: unknown; known: {', '.join(OBJECTIVES)}")
    return [f"optics.objective={objective}"]


def predicted_response(scenario, n_frames: int, stage=None) -> tuple[np.ndarray, np.ndarray]:
    """python-control's predicted displacement along the step (px) at frames ``0..n_frames-1``.

    The loop of :func:`microservo.analysis.prediction.closed_loop` (eq. 15 + eq. 17, latency, the stage
    model of :func:`microservo.analysis.design_stage.stage_for`) for the scenario's design, stepped by
    ``step.px`` (:func:`microservo.analysis.prediction.step_response`).
    """
    d = design_from_scenario(scenario)
    sys = closed_loop(d, stage)
    t, y = step_response(sys, design_matrices(d).J, d.T_s, float(scenario.step.px), n_frames=n_frames - 1)
    return np.asarray(t), np.asarray(y, dtype=float)


def response_figures(t_s, displacement_px, step_px: float, deadband_px: float) -> Figures:
    """Step figures of a displacement series (px) by :func:`microservo.cosim.metrics.step_metrics`."""
    e = np.asarray(displacement_px, dtype=float) - step_px
    m = step_metrics(t_s, np.stack([e, np.zeros_like(e)], axis=1), np.array([step_px, 0.0]), deadband_px)
    return Figures(m.settling_time_s, m.overshoot_pct, m.rise_time_s, m.settled)


def cosim_displacement(run) -> np.ndarray:
    """Mean measured feature displacement along the step direction, px, per frame."""
    step = run.step_vector_px
    size = float(np.hypot(*step))
    d = step / size if size else np.array([1.0, 0.0])
    return size + feature_mean(run.vision.error_px) @ d


def _axis_params(scenario, table: dict) -> dict:
    out = {}
    for key, value in table.items():
        for axis in (scenario.controller.dofs if "{axis}" in key else [None]):
            out[key.format(axis=axis)] = value
    return out


def without(scenario, mechanism: str):
    """The scenario with one left-out mechanism removed (:data:`ABLATIONS`)."""
    if mechanism not in ABLATIONS:
        raise InputError(f"mechanism = {mechanism!r}: unknown; known: {', '.join(ABLATIONS)}")
    spec = ABLATIONS[mechanism]
    changes = {f"controller__{k}": v for k, v in spec.get("controller", {}).items()}
    if "stage" in spec:
        changes["stage__params"] = {**scenario.stage.params, **_axis_params(scenario, spec["stage"])}
    return scenario.replace(**changes)


def diagnose(run) -> dict:
    """Size each left-out mechanism on a run's own series (units in the keys).

    ``material`` is True when the mechanism's size reaches a tenth of the settling band
    (px) -- the scale at which it can move a band crossing by a frame -- or, for
    saturation, when any clamp or flag occurred.
    """
    sc = run.scenario
    c = sc.controller
    T = 1.0 / sc.run.frame_rate_hz
    step = float(np.hypot(*run.step_vector_px))
    band = settling_band_px(step, c.deadband_px)
    pix_m = float(components.build_optics(sc).object_pixel_m[0])
    with components.build_stage(sc) as stage:
        p = {k: v.start for k, v in stage.parameters().items()}
    p.update(components.stage_params(sc))
    lin = [d for d in c.dofs if d != "theta"]
    cols = [c.dofs.index(d) for d in lin]
    u = run.vision.command[:, cols] if cols else np.zeros((len(run.vision.t_s), 0))
    du = np.abs(np.diff(np.vstack([np.zeros((1, u.shape[1])), u]), axis=0))
    a_max = np.array([float(p[f"{d}.a_max"]) for d in lin])
    lag_m = (du ** 2 / (2 * a_max)).max(initial=0.0)
    slew_frames = float((du / a_max).max(initial=0.0) / T)
    # the deadband: frames where the set's RMS error sat inside it (the command was zeroed)
    e = run.vision.error_px
    rms = np.sqrt(np.nanmean(np.sum(e ** 2, axis=2), axis=1))
    held = rms <= c.deadband_px if c.deadband_mode == "set" else np.all(np.hypot(e[..., 0], e[..., 1]) <= c.deadband_px, axis=1)
    first_hold = float(run.vision.t_s[np.argmax(held)]) if held.any() else None
    tail = max(1, min(5, len(run.vision.t_s) // 5))
    resid_px = float(np.hypot(*np.nanmean(run.vision.true_features_px[-tail:] - run.desired_px[None], axis=(0, 1))))
    law_limit = min(v for d, v in zip(c.dofs, components.velocity_limits(sc)) if d in lin) if lin else math.inf
    v_lim = min(law_limit, min(float(p[f"{d}.v_max"]) for d in lin)) if lin else math.inf
    clamped = int(np.sum(np.max(np.abs(u), axis=1, initial=0.0) >= v_lim * (1 - 1e-9))) if lin else 0
    sat = run.stage.saturated[:, [AXIS_INDEX[d] for d in c.dofs]]
    count_px = (1e-3 / min(float(p[f"{d}.counts_per_mm"]) for d in lin)) / pix_m if lin else 0.0
    mech = {
        "deadband": {"deadband_px": c.deadband_px, "first_hold_s": first_hold, "held_frames": int(held.sum()),
                     "final_true_error_px": resid_px,
                     # material when it freezes the loop early or leaves half a deadband of error behind
                     "material": bool(held.any() and (resid_px >= 0.5 * c.deadband_px or _early(first_hold, run)))},
        "a_max slew": {"a_max_m_s2": float(a_max.min(initial=math.inf)), "largest_command_change_mm_s": float(du.max(initial=0.0) * 1e3),
                       "slew_time_frames": slew_frames, "setpoint_lag_px": float(lag_m / pix_m),
                       "material": bool(lag_m / pix_m >= 0.1 * band)},
        "saturation": {"v_limit_mm_s": v_lim * 1e3, "clamped_frames": clamped,
                       "saturated_samples": int(sat.any(axis=1).sum()), "stage_samples": int(len(sat)),
                       "material": bool(clamped > 0 or sat.any())},
        "encoder quantisation": {"count_um": count_px * pix_m * 1e6, "count_px": float(count_px),
                                 "material": bool(count_px >= 0.1 * band)},
    }
    return {"settling_band_px": band, "object_pixel_um": pix_m * 1e6, "mechanisms": mech}


def _early(first_hold_s, run) -> bool:
    """The deadband first held before the co-simulated response reached its settling band."""
    if first_hold_s is None:
        return False
    size = float(np.hypot(*run.step_vector_px))
    if size == 0:
        return False
    band = settling_band_px(size, run.scenario.controller.deadband_px)
    y = cosim_displacement(run)
    inside = np.flatnonzero(np.abs(y - size) <= band)
    return bool(inside.size == 0 or first_hold_s < run.vision.t_s[inside[0]])


def compare(scenario, label: str | None = None, stage=None, ablate: bool = False,
            mechanisms: Iterable[str] = tuple(ABLATIONS), run=None) -> Comparison:
    """Prediction vs co-simulation of ``scenario`` (seed :data:`COMPARE_SEED`).

    Parameters
    ----------
    scenario : microservo.cosim.scenario.Scenario
    label : str, optional
        Name in tables (default: objective, latency and l).
    stage : per-axis stage models from :func:`microservo.analysis.design_stage.stage_for`, optional (cache).
    ablate : bool
        Also re-run with each of ``mechanisms`` removed (:func:`attribute`); 1 run each.
    run : microservo.cosim.loop.master.Run, optional
        An already computed run of the same scenario with seed 1 (saves the run).
    """
    sc = scenario.replace(run__seed=COMPARE_SEED)
    run = run_scenario(sc) if run is None else run
    summary = summarize(run)
    n = len(run.vision.t_s)
    design = design_from_scenario(sc)
    stage = stage_for(design) if stage is None else stage
    f = figures(design, stage)
    t, y_pred = predicted_response(sc, n, stage)
    step = float(sc.step.px)
    if step <= 0:
        raise InputError(f"step.px = {step}: a comparison needs a step > 0 px")
    db = sc.controller.deadband_px
    y_sim = cosim_displacement(run)
    c = Comparison(
        label=label or f"{sc.optics.objective} d={sc.controller.latency_frames} l={sc.controller.l}",
        objective=sc.optics.objective, latency_frames=int(sc.controller.latency_frames), l=sc.controller.l,
        q=sc.q_value, T_s=design.T_s, step_px=step, band_px=settling_band_px(step, db),
        predicted=response_figures(t, y_pred, step, db) if f["stable"] else Figures(math.nan, math.nan, math.nan, False),
        cosim=response_figures(run.vision.t_s, y_sim, step, db),
        status=run.status, steady_state_error_um=float(summary["steady_state_error_um"]),
        stable=bool(f["stable"]), spectral_radius=float(f["spectral_radius"]), min_damping=f["min_damping"],
        t_s=np.asarray(run.vision.t_s), predicted_px=y_pred[:n], cosim_px=y_sim, diagnostics=diagnose(run),
    )
    return attribute(c, sc, mechanisms) if ablate else c


def attribute(c: Comparison, scenario, mechanisms: Iterable[str] = tuple(ABLATIONS)) -> Comparison:
    """Re-run ``scenario`` without each mechanism; the figures of each run go into ``c.ablations``."""
    out = {}
    sc = scenario.replace(run__seed=COMPARE_SEED)
    for m in mechanisms:
        r = run_scenario(without(sc, m))
        y = cosim_displacement(r)
        # the band stays the comparison's, max(2 %, deadband of the scenario), also with the deadband removed
        fig = response_figures(r.vision.t_s, y, c.step_px, scenario.controller.deadband_px)
        out[m] = {"settling_time_s": fig.settling_time_s, "overshoot_pct": fig.overshoot_pct,
                  "rms_diff_px": float(np.sqrt(np.nanmean((y - c.predicted_px) ** 2))), "status": r.status}
    return dataclasses.replace(c, ablations=out)


def compare_paper(objectives: Sequence[str] = OBJECTIVES, overrides: Sequence[str] = (), ablate: bool = False,
                  progress: bool = False) -> list[Comparison]:
    """:func:`compare` for the paper's scenario at each objective (plus ``overrides``)."""
    out, stage = [], None
    it = list(objectives)
    bar = progress_bar(len(it), "prediction vs co-simulation", "run", enabled=progress)
    for obj in it:
        sc = scenario_mod.load(None, [*paper_overrides(obj), *overrides])
        stage = stage_for(design_from_scenario(sc)) if stage is None else stage
        out.append(compare(sc, label=f"paper {obj}", stage=stage, ablate=ablate))
        bar.update(1)
    bar.close()
    return out


#: The default latency / gain sweep: objective x (latency, l) where prediction and
#: co-simulation part. 20X: the largest commands (a_max slew); 500X: the coarsest
#: encoder count in px (quantisation). l = 0.002 is nearly deadbeat (the largest first
#: command), 0.2 is slow (p = 0.67); one frame of latency is lightly damped.
SWEEP_CASES = ({"latency_frames": 0, "l": 0.002}, {"latency_frames": 0, "l": 0.02}, {"latency_frames": 0, "l": 0.2},
               {"latency_frames": 1, "l": 0.02})
SWEEP_OBJECTIVES = ("20X", "500X")


def sweep_duration_s(latency_frames: int) -> float:
    """Simulated time of a sweep run: 1 s without latency, 2.5 s with (the predicted
    settling with one frame of latency is 1.2-1.6 s)."""
    return 1.0 if latency_frames == 0 else 2.5


def sweep(objectives: Sequence[str] = SWEEP_OBJECTIVES, cases: Sequence[dict] = SWEEP_CASES, ablate: bool = True,
          progress: bool = False) -> list[Comparison]:
    """:func:`compare` over objective x case (``latency_frames``, ``l``), with :func:`attribute` when ``ablate``."""
    out, stage = [], None
    jobs = [(o, c) for o in objectives for c in cases]
    bar = progress_bar(len(jobs), "latency/gain sweep", "run", enabled=progress)
    for obj, case in jobs:
        d = int(case.get("latency_frames", 0))
        ov = [*paper_overrides(obj), f"controller.latency_frames={d}", f"controller.l={float(case.get('l', 0.02))}",
              f"run.duration_s={sweep_duration_s(d)}"]
        sc = scenario_mod.load(None, ov)
        stage = stage_for(design_from_scenario(sc)) if stage is None else stage
        out.append(compare(sc, label=f"{obj} d={d} l={sc.controller.l:g}", stage=stage, ablate=ablate))
        bar.update(1)
    bar.close()
    return out


TABLE_HEADERS = ["case", "status", "pred settle s", "cosim settle s", "Δ s", "pred OS %", "cosim OS %", "Δ %-pt",
                 "rms Δ px", "agree", "where they part: why"]


def table_rows(comparisons: Sequence[Comparison]) -> list[list]:
    rows = []
    for c in comparisons:
        parted = c.parted()
        rows.append([c.label, c.status, c.predicted.settling_time_s, c.cosim.settling_time_s, c.settling_diff_s,
                     c.predicted.overshoot_pct, c.cosim.overshoot_pct, c.overshoot_diff_pct, c.rms_diff_px,
                     "yes" if not parted else "no", c.reason_text() or "-"])
    return rows


def format_table(comparisons: Sequence[Comparison]) -> str:
    """Fixed-width text table, one line per comparison."""
    return _fmt(TABLE_HEADERS, table_rows(comparisons))


