"""The paper's servo experiment (Table 1, Figure 5): the 50 px step at each objective with Table 1's Q, repeated with seeds.

Every other setting is the scenario default, the same for all four objectives (nothing
tuned per objective). Per objective the record holds the median settling time, the
largest overshoot and steady-state error over the seeds, and the repeatability of the
final positions (:func:`microservo.cosim.metrics.repeatability`), beside Table 1's values.
"""
from __future__ import annotations

from concurrent.futures import Executor, Future
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microservo.cosim import scenario as scenario_mod
from microservo.cosim.batch.worker import worker_cache
from microservo.cosim.metrics import feature_mean, repeatability, settling_band_px
from microservo.cosim.output.run import Preflight, run_and_write
from microservo.cosim.output.terminal import format_table
from microservo.cosim.output.terminal import progress as progress_bar
from microservo.cosim.paper_table import OBJECTIVES, PAPER_SETTLING_TIME_S, TABLE1
from microservo.errors import InputError


@dataclass(frozen=True)
class ServoExperiment:
    """The experiment's result: one record per objective and, per objective, Figure 5's curve of the first seed."""

    records: list
    curves: dict


def scenario_of(objective: str, seed: int, overrides=()):
    """The scenario of one run of the experiment."""
    return scenario_mod.load(None, [f"optics.objective={objective}", f"run.seed={seed}", *overrides])


def servo_run(task: dict) -> dict:
    """One seeded run of the experiment (in a pool's worker or in-process): the run's summary, the
    objective's optics figures and Q, and (``curve``) its Figure 5 curve. The stage and the scene's
    rasters come from this process's :class:`~microservo.cosim.batch.cache.WorkerCache`."""
    sc = scenario_of(task["objective"], task["seed"], task["overrides"])
    cache = worker_cache()
    res = run_and_write(sc, task["out_dir"], plots=task["plots"], stage=cache.stage(sc), scene=cache.scene(sc))
    o = res.run.optics
    return {"summary": res.summary, "gain_q": sc.q_value, "numerical_aperture": o.numerical_aperture,
            "resolution_um": o.resolution_m * 1e6, "depth_of_field_um": o.depth_of_field_m * 1e6,
            "curve": figure5_curve(res.run) if task["curve"] else None}


def check_designs(objectives, repeats: int, overrides=(), preflight: Preflight | None = None) -> None:
    """``preflight`` of every run of the experiment, before any starts; a refused design raises
    :class:`InputError` with the reasons (a preflight that caches per design pays once per objective)."""
    if preflight is None:
        return
    for obj in objectives:
        for k in range(1, repeats + 1):
            problems = preflight(scenario_of(obj, k, overrides))
            if problems:
                raise InputError("the design is predicted unstable, refusing to run:\n  " + "\n  ".join(problems))


def servo_experiment(objectives=OBJECTIVES, repeats: int = 5, overrides=(), *, out: Path | None = None,
                     progress: bool = False, plots: bool = False,
                     executor: Executor | None = None) -> ServoExperiment:
    """Run the step at each objective with seeds 1..``repeats``.

    With ``out``, each run's files go to ``out/runs/<objective>/seed<k>/`` (``plots``: with its
    PNGs). ``overrides`` are ``--set``-style ``key=value`` strings applied to every run.
    The caller checks the designs first (:func:`check_designs`). With ``executor`` (a
    ``concurrent.futures.Executor``, e.g. :func:`microservo.cosim.batch.executor.open_pool`'s) the
    runs go to it as they are cleared; the records do not depend on where or in which order
    they ran.
    """
    if isinstance(repeats, bool) or int(repeats) != repeats or repeats < 1:
        raise InputError(f"--repeats {repeats}: must be an integer >= 1")
    unknown = [o for o in objectives if o not in TABLE1]
    if unknown:
        raise InputError(f"--objectives: unknown objective(s) {unknown}; known: {', '.join(OBJECTIVES)}")
    seeds = list(range(1, repeats + 1))
    bar = progress_bar(len(objectives) * repeats, "paper", "run", enabled=progress)
    pending = {}
    for obj in objectives:
        for k in seeds:
            task = {"objective": obj, "seed": k, "overrides": list(overrides), "plots": plots, "curve": k == 1,
                    "out_dir": None if out is None else str(Path(out) / "runs" / obj / f"seed{k}")}
            pending[obj, k] = executor.submit(servo_run, task) if executor is not None else _done(servo_run(task))
    results = {}
    for key in pending:  # in order, so the bar moves as the records fill
        results[key] = pending[key].result()
        bar.update(1)
    bar.close()
    records, curves = [], {}
    for obj in objectives:
        done = [results[obj, k] for k in seeds]
        summaries = [d["summary"] for d in done]
        curves[obj] = done[0]["curve"]
        finals = np.array([s["final_true_position_um"] for s in summaries])
        settle = np.array([np.nan if s["settling_time_s"] is None else s["settling_time_s"] for s in summaries])
        records.append({
            "objective": obj,
            "numerical_aperture": done[0]["numerical_aperture"],
            "resolution_um": done[0]["resolution_um"],
            "depth_of_field_um": done[0]["depth_of_field_um"],
            "gain_q": done[-1]["gain_q"],
            "step_px": summaries[0]["step_px"],
            "step_um": summaries[0]["step_um"],
            "settling_time_s": float(np.median(settle)),
            "settling_time_s_all": settle.tolist(),
            "overshoot_pct": float(np.max([s["overshoot_pct"] for s in summaries])),
            "steady_state_error_um": float(np.max([s["steady_state_error_um"] for s in summaries])),
            "repeatability_um": repeatability(finals),
            "statuses": [s["status"] for s in summaries],
            "seeds": seeds,
            "paper": {**TABLE1[obj], "settling_time_s": PAPER_SETTLING_TIME_S},
        })
    return ServoExperiment(records, curves)


def _done(value) -> Future:
    f = Future()
    f.set_result(value)
    return f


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


def figure5_curve(run) -> dict:
    """Figure 5's data of one run: the mean measured feature displacement along the step at each
    frame (px), the run's target (its ``step.px``) and settling band (max(2 %, deadband), px)."""
    size = float(np.hypot(*run.step_vector_px))
    d = run.step_vector_px / (size or 1.0)
    return {"t_s": run.vision.t_s.tolist(),
            "displacement_px": (size + feature_mean(run.vision.error_px) @ d).tolist(),
            "target_px": size,
            "band_px": settling_band_px(size, run.scenario.controller.deadband_px)}
