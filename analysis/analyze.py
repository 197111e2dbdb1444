"""The linear analysis of a scenario's design at each objective: what ``microservo analyze`` and the report compute."""
from __future__ import annotations

from dataclasses import dataclass

from microservo.analysis.design import DesignInputs, design_from_scenario, design_matrices
from microservo.analysis.design_stage import StageModel, stage_for, stage_label
from microservo.analysis.design_sweep import pole_locus
from microservo.analysis.prediction import SETTLING_BAND, closed_loop, figures, step_response
from microservo.analysis.preflight_check import MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG, problems_of


@dataclass(frozen=True)
class Analysis:
    """What :func:`analyze` finds: ``data`` (the JSON record: the stage model
    (:meth:`StageModel.summary`), per objective the :func:`figures` and the preflight problems,
    the pole map), and for the figures ``loci`` (objective -> (q_values, poles)), ``steps``
    (objective -> predicted (t_s, x_px), stable designs only), ``first`` (the first objective's
    design inputs) and ``stage`` (the :class:`StageModel`, None for the ideal integrator)."""

    data: dict
    loci: dict
    steps: dict
    first: DesignInputs
    stage: StageModel | None = None


def analyze(scenario, objectives, q_values, stage_dynamics: bool = True, stage_model: str = "auto") -> Analysis:
    """The linear analysis of ``scenario``'s design at each objective, and its pole map over ``q_values``.

    ``stage_model`` is one of :data:`microservo.analysis.design_stage.STAGE_MODELS`; the stage is modelled
    (identified) once for all objectives.
    """
    designs = {name: design_from_scenario(scenario, name, stage_dynamics, stage_model) for name in objectives}
    stage = stage_for(next(iter(designs.values())))
    results, loci, steps = {}, {}, {}
    for name, d in designs.items():
        results[name] = figures(d, stage)
        loci[name] = (q_values, pole_locus(d, name, q_values, stage))
        sys = closed_loop(d, stage)
        if results[name]["stable"]:
            steps[name] = step_response(sys, design_matrices(d).J, d.T_s, d.step_px, n_frames=15)
        results[name]["preflight_problems"] = problems_of(results[name])
    first = next(iter(designs.values()))
    data = {
        "tool": "microservo analyze",
        "scenario_source": getattr(scenario, "source", None),
        "seed": int(scenario.run.seed),
        "T_s": first.T_s,
        "stage_model": results[next(iter(results))]["stage_model"],
        "stage": stage.summary() if stage is not None else {"kind": "ideal", "label": stage_label(None)},
        "settling_band": SETTLING_BAND,
        "step_px": first.step_px,
        "preflight_thresholds": {"min_gain_margin_db": MIN_GAIN_MARGIN_DB,
                                 "min_phase_margin_deg": MIN_PHASE_MARGIN_DEG},
        "objectives": results,
        "pole_map": {"q_values_per_px2": list(map(float, q_values)),
                     "poles": {k: [[[float(z.real), float(z.imag)] for z in row] for row in v[1]]
                               for k, v in loci.items()}},
    }
    return Analysis(data, loci, steps, first, stage)
