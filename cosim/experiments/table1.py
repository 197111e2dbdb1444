"""The paper's servo experiment (Table 1, Figure 5): the 50 px step at each objective with Table 1's Q, repeated with seeds.

Every other setting is the scenario default, the same for all four objectives (nothing
tuned per objective). Per objective the record holds the median settling time, the
largest overshoot and steady-state error over the seeds, and the repeatability of the
final positions (:func:`microservo.cosim.metrics.repeatability`), beside Table 1's values.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microservo.cosim import scenario as scenario_mod
from microservo.cosim.metrics import repeatability, settling_band_px
from microservo.cosim.output.run import Preflight, run_and_write
from microservo.cosim.output.terminal import format_table
from microservo.cosim.output.terminal import progress as progress_bar
from microservo.cosim.paper_table import OBJECTIVES, PAPER_SETTLING_TIME_S, TABLE1
from microservo.errors import InputError


@dataclass(frozen=True)
class ServoExperiment:
    """The experiment's result: one record per objective and, per objective, the run of the first seed."""

    records: list
    first_runs: dict


def servo_experiment(objectives=OBJECTIVES, repeats: int = 5, overrides=(), *, out: Path | None = None,
                     preflight: Preflight | None = None, progress: bool = False) -> ServoExperiment:
    """Run the step at each objective with seeds 1..``repeats``.

    With ``out``, each run's files go to ``out/runs/<objective>/seed<k>/``.
    ``overrides`` are ``--set``-style ``key=value`` strings applied to every run.
    """
    if isinstance(repeats, bool) or int(repeats) != repeats or repeats < 1:
        raise InputError(f"--repeats {repeats}: must be an integer >= 1")
    unknown = [o for o in objectives if o not in TABLE1]
    if unknown:
        raise InputError(f"--objectives: unknown objective(s) {unknown}; known: {', '.join(OBJECTIVES)}")
    records, first_runs = [], {}
    bar = progress_bar(len(objectives) * repeats, "paper", "run", enabled=progress)
    for obj in objectives:
        summaries = []
        for k in range(1, repeats + 1):
            sc = scenario_mod.load(None, [f"optics.objective={obj}", f"run.seed={k}", *overrides])
            res = run_and_write(sc, None if out is None else Path(out) / "runs" / obj / f"seed{k}",
                                preflight=preflight)
            summaries.append(res.summary)
            if k == 1:
                first_runs[obj] = res.run
            bar.update(1)
        optics = first_runs[obj].optics
        finals = np.array([s["final_true_position_um"] for s in summaries])
        settle = np.array([np.nan if s["settling_time_s"] is None else s["settling_time_s"] for s in summaries])
        records.append({
            "objective": obj,
            "numerical_aperture": optics.numerical_aperture,
            "resolution_um": optics.resolution_m * 1e6,
            "depth_of_field_um": optics.depth_of_field_m * 1e6,
            "gain_q": sc.q_value,
            "step_px": summaries[0]["step_px"],
            "step_um": summaries[0]["step_um"],
            "settling_time_s": float(np.median(settle)),
            "settling_time_s_all": settle.tolist(),
            "overshoot_pct": float(np.max([s["overshoot_pct"] for s in summaries])),
            "steady_state_error_um": float(np.max([s["steady_state_error_um"] for s in summaries])),
            "repeatability_um": repeatability(finals),
            "statuses": [s["status"] for s in summaries],
            "seeds": list(range(1, repeats + 1)),
            "paper": {**TABLE1[obj], "settling_time_s": PAPER_SETTLING_TIME_S},
        })
    bar.close()
    return ServoExperiment(records, first_runs)


def table(records) -> str:
    """The experiment beside Table 1, paper / model, as a terminal table."""
    rows = []
    for r in records:
        p = r["paper"]
        rep = f"{r['repeatability_um']:.3f}" if np.isfinite(r["repeatability_um"]) else "n/a (1 run)"
        rows.append([r["objective"], r["numerical_aperture"], r["gain_q"],
                     f"{p['resolution_um']} / {r['resolution_um']:.2f}",
                     f"{p['depth_of_field_um']} / {r['depth_of_field_um']:.1f}", f"{p['step_um']} / {r['step_um']:.2f}",
                     f"{p['settling_time_s']} / {r['settling_time_s']:.3f}", f"{r['overshoot_pct']:.1f}",
                     f"{p['repeatability_um']} / {rep}"])
    return format_table(["TM", "NA", "Q", "R µm paper/model", "Δ µm", "step µm", "settle s", "overshoot %",
                         "rep. µm"], rows)


def figure5_curves(first_runs: dict) -> dict:
    """Figure 5's data from the runs themselves: per objective the mean measured feature
    displacement along the step at each frame (px), and each run's target (its ``step.px``)
    and settling band (max(2 %, deadband), px)."""
    curves = {}
    for obj, run in first_runs.items():
        size = float(np.hypot(*run.step_vector_px))
        d = run.step_vector_px / (size or 1.0)
        curves[obj] = {"t_s": run.vision.t_s.tolist(),
                       "displacement_px": (size + np.nanmean(run.vision.error_px, axis=1) @ d).tolist(),
                       "target_px": size,
                       "band_px": settling_band_px(size, run.scenario.controller.deadband_px)}
    return curves
