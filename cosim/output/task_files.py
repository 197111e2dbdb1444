"""One task, written: ``task.json`` (its timeline and placement), ``task.png``, ``vision.csv``, ``stage.csv``.

- ``task.json``: the status and message, the seed, the total simulated time and each phase's share
  of it, and per phase its kind, keys, objective, start and end (s), whether it met its end
  condition (``settled``), its last error in µm and px, the frames in which a feature was not where
  predicted, and what it found (registration, focus peaks, measured heights, jumps); the part's
  final placement error in x, y, z (µm; z the height of its lower face against the asked gap when
  it was released, and after it), and the micro-mechanics' events.
- ``task.png``: the part-to-target error (true, and as measured by the servo phases) in µm on a
  log scale against time, the phases as bands, the objective in use written on each.
- ``vision.csv``: every frame's phase, objective and the servo's measured error (µm).
- ``stage.csv``: every frame's true positions of both positioners and the focal plane (µm), and the
  part's true error against its place.

Every file is written atomically.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from microservo.cosim import scenario as scenario_mod
from microservo.cosim.output.files import atomic_write_text, save_figure, write_csv, write_json
from microservo.cosim.output.plots import subplots
from microservo.cosim.task.record import FRAME_COLUMNS, TaskRecord


def task_summary(record: TaskRecord) -> dict:
    """``task.json``'s content (module docstring)."""
    return {"scenario_objective": record.scenario.optics.objective, **record.to_dict()}


def task_figures(summary: dict, phase_names) -> dict:
    """A task's figures from its ``task.json`` (:func:`task_summary`): ``task_time_s`` (the total simulated
    time, s), ``placement_error_um`` (the final lateral error, hypot(x, y) in µm), ``placement_height_error_um``
    (|placement_gap_error_um|, µm; nan when the task did not lower the part) and ``phase_time_s``: per name of
    ``phase_names`` its phase's duration (s; nan for a phase the task did not reach)."""
    gap = summary["placement_gap_error_um"]
    ran = {p["name"]: p for p in summary["phases"]}
    times = {}
    for name in phase_names:
        p = ran.get(name)
        times[name] = math.nan if p is None or p["duration_s"] is None else float(p["duration_s"])
    return {"task_time_s": float(summary["total_time_s"]),
            "placement_error_um": float(summary["final_error_um"]["lateral"]),
            "placement_height_error_um": math.nan if gap is None else abs(float(gap)), "phase_time_s": times}


def task_series(record: TaskRecord) -> dict:
    """What :func:`draw_task` draws: plain arrays and the phase bands."""
    rows = record.rows
    t = np.array([r[0] for r in rows], float)
    true = np.array([[r[4], r[5]] for r in rows], float)
    measured = np.array([r[3] for r in rows], float)
    bands = [(p.phase.name, p.phase.kind, p.start_s, p.end_s if p.end_s is not None else t[-1],
              getattr(p, "objective_end", p.objective)) for p in record.phases]
    return {"t_s": t, "true_um": np.hypot(true[:, 0], true[:, 1]), "measured_um": measured, "bands": bands,
            "status": record.status, "events": record.events}


def draw_task(series: dict, path: Path) -> Path:
    """The part-to-target error against time, phases as bands (module docstring)."""
    fig, ax = subplots(figsize=(10, 4.8), layout="constrained")
    floor = 1e-3
    ax.semilogy(series["t_s"], np.maximum(series["true_um"], floor), "-", color="C3", lw=1.2,
                label="true |part - place| (µm)")
    ok = np.isfinite(series["measured_um"])
    ax.semilogy(series["t_s"][ok], np.maximum(series["measured_um"][ok], floor), ".", ms=3, color="C0",
                label="measured by the servo (µm)")
    top = max(float(np.nanmax(series["true_um"])) * 3.0, 1.0)
    ax.set_ylim(floor, top)
    kinds = sorted({b[1] for b in series["bands"]})
    colours = {k: f"C{i % 10}" for i, k in enumerate(kinds)}
    for name, kind, t0, t1, obj in series["bands"]:
        ax.axvspan(t0, t1, color=colours[kind], alpha=0.12, lw=0)
        ax.text(0.5 * (t0 + t1), top / 1.6, f"{name}\n{obj}", rotation=90, ha="center", va="top", fontsize=6)
    for ev in series["events"]:
        ax.axvline(ev["t_s"], color="k", lw=0.6, ls=":")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("part-to-place error (µm)")
    ax.set_title(f"task: {series['status']}")
    ax.legend(loc="lower left", fontsize=8)
    save_figure(fig, path)
    return path


def write_task(record: TaskRecord, out_dir: str | Path, plots: bool = True, wall_time_s: float | None = None) -> Path:
    """Write the task's files into ``out_dir`` (module docstring)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cols = list(FRAME_COLUMNS)
    write_csv(out / "vision.csv", ["frame", "t_s", "phase", "objective", "measured_error_um"],
              [[k, r[0], r[1], r[2], r[3]] for k, r in enumerate(record.rows)])
    write_csv(out / "stage.csv", ["frame"] + [c for c in cols if c not in ("phase", "objective", "measured_error_um")],
              [[k, r[0], *r[4:14], int(r[14])] for k, r in enumerate(record.rows)])
    atomic_write_text(out / "scenario.toml", scenario_mod.dumps(record.scenario))
    write_json(out / "task.json", task_summary(record))
    if wall_time_s is not None:
        write_json(out / "timings.json", {"wall_time_s": wall_time_s,
                                          "real_time_factor": record.total_s / wall_time_s if wall_time_s else None})
    if plots:
        draw_task(task_series(record), out / "task.png")
    return out


def run_task_and_write(scenario, out_dir, *, plots: bool = True, stage=None, manipulator=None) -> TaskRecord:
    """Run a task scenario (:class:`microservo.cosim.task.runner.TaskRunner`) and write its files
    (``out_dir`` None writes nothing)."""
    from microservo.cosim.task.runner import TaskRunner

    start = time.perf_counter()
    with TaskRunner(scenario, stage=stage, manipulator=manipulator) as runner:
        record = runner.run()
    if out_dir is not None:
        write_task(record, out_dir, plots=plots, wall_time_s=time.perf_counter() - start)
    return record
