"""Sweeps of the predicted design: its figures across objectives, Q and l, and its closed-loop poles as Q varies."""
from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from microservo.analysis.design import DesignInputs, design_from_scenario, design_matrices
from microservo.analysis.design_stage import stage_for
from microservo.analysis.prediction import closed_loop, figures
from microservo.cosim.paper_table import OBJECTIVES


def sweep(base: DesignInputs, objectives: Iterable[str] = OBJECTIVES, q_values: Sequence | None = None,
          l_values: Sequence | None = None, stage=None) -> list[dict]:
    """:func:`figures` for every objective x Q x L (None: the base design's value).

    Each row is the figures dict; a row whose design is unstable has ``stable`` False.
    """
    rows = []
    stage_cache = stage_for(base) if stage is None else stage
    for obj in objectives:
        for q in (q_values if q_values is not None else [base.q]):
            for l in (l_values if l_values is not None else [base.l]):
                rows.append(figures(base.replace(objective=obj, q=q, l=l), stage_cache))
    return rows


def pole_locus(base: DesignInputs, objective: str, q_values: Sequence, stage=None) -> np.ndarray:
    """Closed-loop poles (complex, shape (len(q_values), n_poles)) of a design as Q varies."""
    stage = stage_for(base) if stage is None else stage
    out = [closed_loop(base.replace(objective=objective, q=q), stage).poles() for q in q_values]
    return np.array([np.sort_complex(p) for p in out])


SWEEP_KEYS = ("objective", "q_per_px2", "l", "latency_frames", "spectral_radius", "stable", "settling_time_s",
              "overshoot_pct", "gain_margin_db", "phase_margin_deg", "max_stable_latency_frames")


def sweep_table(scenario, objectives, q_factors, l_values, stage_dynamics: bool = True,
                stage_model: str = "auto") -> list[dict]:
    """:func:`figures` (the :data:`SWEEP_KEYS`) of every objective x (factor x the objective's Q) x l."""
    rows = []
    stage = None
    for name in objectives:
        base = design_from_scenario(scenario, name, stage_dynamics, stage_model)
        stage = stage_for(base) if stage is None else stage
        q0 = np.asarray(design_matrices(base).Q)
        q_values = [f * (q0[0, 0] if np.allclose(q0, q0[0, 0] * np.eye(len(q0))) else q0) for f in q_factors]
        for row in sweep(base, [name], q_values, l_values, stage):
            rows.append({k: row[k] for k in SWEEP_KEYS})
    return rows
