"""One run, summarized and written: the one run-and-write path of ``run``, ``paper``, ``check`` and ``report``.

A run leaves summary.json, timings.json, vision.csv, stage.csv, scenario.toml and step_response.png;
with the focus servo on also focus.csv and focus.png (summary.json then has a "focus"
block), and with thermal growth thermal.png ("thermal" block). Positions are written in
µm and px at this edge (SI inside). Every file is written atomically, so an interrupted
batch keeps the runs it finished. Wall-clock figures go to timings.json, never to summary.json,
so that two runs of one seed give byte-identical summaries.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microservo.controllers.focus_servo import focus_step_metrics
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.batch.helper import HelperLost
from microservo.cosim.loop.master import run_scenario
from microservo.cosim.loop.record import Run
from microservo.cosim.loop.thermal import thermal_summary
from microservo.cosim.metrics import step_metrics
from microservo.cosim.microscope.scene import Scene
from microservo.cosim.output.files import atomic_write_text, write_csv, write_json
from microservo.cosim.output.plots import (
    draw_focus,
    draw_step_response,
    draw_thermal,
    focus_series,
    step_response_series,
    thermal_series,
)
from microservo.cosim.scenario import Scenario
from microservo.errors import InputError
from microservo.fmus.interface import Stage


def object_pixel_um(run: Run) -> float:
    """Object-space size of one pixel along x (columns), µm."""
    return run.optics.object_pixel_m[0] * 1e6


def has_thermal_comparison(scenario: Scenario) -> bool:
    """True when the run gets the encoder-only twin of :mod:`microservo.cosim.loop.thermal`."""
    return scenario.thermal.dT_K > 0 and scenario.thermal.compare_encoder_only


def summarize(run: Run) -> dict:
    """The run's step metrics and status (units in the key names); a function of the scenario alone."""
    sc = run.scenario
    v = run.vision
    m = step_metrics(v.t_s, v.error_px, run.step_vector_px, sc.controller.deadband_px)
    pix_um = object_pixel_um(run)
    tail = max(1, min(5, len(v.t_s) // 5))
    true_err = np.nanmean(v.true_features_px[-tail:] - run.desired_px[None], axis=(0, 1))
    out = {
        "status": run.status,
        "message": run.message,
        "objective": sc.optics.objective,
        "seed": sc.run.seed,
        "step_px": float(np.hypot(*run.step_vector_px)),
        "step_um": float(np.hypot(*run.step_vector_px)) * pix_um,
        "object_pixel_um": pix_um,
        "settling_time_s": m.settling_time_s,
        "rise_time_s": m.rise_time_s,
        "overshoot_pct": m.overshoot_pct,
        "settling_band_px": m.settling_band_px,
        "steady_state_error_um": float(np.hypot(*true_err)) * pix_um,
        "final_error_px": m.final_error_px,
        "final_true_position_um": (run.stage.x_true[-1, :2] * 1e6).tolist(),
        "frames": int(len(v.t_s)),
        "prediction_misses": int(v.prediction_misses.sum()),
        "simulated_s": float(v.t_s[-1]) if len(v.t_s) else 0.0,
        "notes": list(run.notes),
    }
    if run.focus is not None:
        out["focus"] = focus_summary(run)
    if has_thermal_comparison(sc):
        out["thermal"] = thermal_summary(run, pix_um)
    return out


def timings(run: Run, wall_time_s: float | None = None) -> dict:
    """The run's wall-clock figures (timings.json): median seconds per frame of each part, the frame
    loop's wall time and real-time factor, the whole run's wall time, and which backend (compiled or
    portable, :func:`microservo.native.report`) each kernel of this process ran."""
    from microservo.native import report

    out = {"median_frame_cost_s": {k: v for k, v in run.timings_s.items() if k != "loop_s"},
           "loop_wall_s": run.timings_s.get("loop_s"), "backends": report()}
    loop_s = run.timings_s.get("loop_s")
    if loop_s:
        # simulated time of the frames the loop ran (n frames span n periods) per wall second of the loop
        out["real_time_factor"] = len(run.vision.t_s) / run.scenario.run.frame_rate_hz / loop_s
    if wall_time_s:
        out["wall_time_s"] = wall_time_s  # whole run: parts built, frame 0 rasterized, features selected, loop
    return out


def focus_summary(run: Run) -> dict:
    """The focus servo's step metrics from the TRUE z at stage rate (µm at this edge):
    :func:`microservo.controllers.focus_servo.focus_step_metrics` of ``dz = z_true - z_focus``."""
    f = run.focus
    fc = run.scenario.focus
    dz = run.stage.x_true[:, 2] - f.z_focus_m
    m = focus_step_metrics(run.stage.t_s, dz, f.band_m)
    um = 1e6
    return {
        "feature": f.feature, "method": fc.method, "window_px": fc.window_px,
        "start_defocus_um": float(dz[0] * um), "depth_of_field_um": f.depth_of_field_m * um,
        "probe_step_um": fc.step_dof * f.depth_of_field_m * um,
        "band_um": m.band_m * um, "settling_time_s": m.settling_time_s,
        "overshoot_um": m.overshoot_m * um, "overshoot_pct": m.overshoot_pct,
        "final_abs_dz_um": m.final_abs_dz_m * um, "max_abs_dz_um": m.max_abs_dz_m * um,
        "final_phase": str(f.phase[-1]) if len(f.phase) else None,
        "samples": f.n_samples,
        "fitted_peak_dz_um": None if f.z_peak_m is None else (f.z_peak_m - f.z_focus_m) * um,
        "retemplated_frames": np.flatnonzero(f.retemplated).tolist(),
        "feature_height_um": f.feature_height_m * um, "z_focus_um": f.z_focus_m * um,
        "meaning": "dz = z_true - z_focus (stage z at which the feature is in focus); settled from the first "
                   "stage-rate sample after which |dz| <= band_um to the end; overshoot: farthest excursion past focus",
    }


def write_run(run: Run, out_dir: str | Path, summary: dict, timing: dict | None = None, plots: bool = True,
              drawer=None) -> Path:
    """Write the run's files into ``out_dir`` (module docstring); ``plots=False`` skips the PNGs.

    ``drawer``: a :class:`microservo.cosim.batch.helper.Helper` (or an executor) the PNGs are drawn in,
    beside the CSV files written here; they are all on disk when this returns (drawn here instead if
    the helper is gone). The same PNGs either way."""
    out = Path(out_dir)
    pngs: list = []  # (drawing function, its series, the file) of each PNG, submitted to the drawer first
    out.mkdir(parents=True, exist_ok=True)
    if plots:
        pngs.append((draw_step_response, step_response_series(run, summary), out / "step_response.png"))
        if "thermal" in summary:
            pngs.append((draw_thermal, thermal_series(run, summary["thermal"], summary["object_pixel_um"]),
                         out / "thermal.png"))
        if run.focus is not None:
            pngs.append((draw_focus, focus_series(run, summary["focus"]), out / "focus.png"))
    pending = [drawer.submit(*png) for png in pngs] if drawer is not None else []
    v, s = run.vision, run.stage
    m = v.features_px.shape[1]
    missed = v.missed if v.missed is not None else np.zeros(v.lost.shape, bool)
    rows = []
    for k in range(len(v.t_s)):
        for i in range(m):
            rows.append([k, float(v.t_s[k]), i, float(v.features_px[k, i, 0]), float(v.features_px[k, i, 1]),
                         float(v.true_features_px[k, i, 0]), float(v.true_features_px[k, i, 1]),
                         float(v.error_px[k, i, 0]), float(v.error_px[k, i, 1]), float(v.residual[k, i]),
                         int(v.lost[k, i]), int(missed[k, i])] + [float(u) for u in v.command[k]])
    dof_cols = [f"u_{d}_{'mrad_s' if d == 'theta' else 'mm_s'}" for d in run.scenario.controller.dofs]
    cmd_scale = 1e3
    for r in rows:
        r[12:] = [u * cmd_scale for u in r[12:]]
    write_csv(out / "vision.csv", ["frame", "t_s", "feature", "x_px", "y_px", "x_true_px", "y_true_px",
                                   "error_x_px", "error_y_px", "residual", "lost", "prediction_missed"] + dof_cols,
              rows)
    axes = ["x", "y", "z"]
    header = ["t_s"] + [f"{a}_true_um" for a in axes] + ["theta_true_urad"] + [f"{a}_enc_um" for a in axes] + \
             ["theta_enc_urad"] + [f"{a}_current_A" for a in axes + ["theta"]] + [f"{a}_saturated" for a in axes + ["theta"]]
    srows = [[float(s.t_s[i])] + (s.x_true[i] * 1e6).tolist() + (s.x_enc[i] * 1e6).tolist() + s.current_a[i].tolist()
             + s.saturated[i].astype(int).tolist() for i in range(len(s.t_s))]
    write_csv(out / "stage.csv", header, srows)
    atomic_write_text(out / "scenario.toml", scenario_mod.dumps(run.scenario))
    write_json(out / "summary.json", summary)
    write_json(out / "timings.json", timing if timing is not None else timings(run))
    if run.focus is not None:
        f = run.focus
        write_csv(out / "focus.csv", ["frame", "t_s", "focus_measure", "z_enc_um", "z_true_um", "dz_true_um",
                                      "z_target_um", "phase", "retemplated"],
                  [[k, float(f.t_s[k]), float(f.measure[k]), f.z_enc_m[k] * 1e6, f.z_true_m[k] * 1e6,
                    (f.z_true_m[k] - f.z_focus_m) * 1e6, f.z_target_m[k] * 1e6, str(f.phase[k]), int(f.retemplated[k])]
                   for k in range(len(f.t_s))])
    for j, (draw, series, path) in enumerate(pngs):
        if j < len(pending):
            try:
                pending[j].result()
                continue
            except HelperLost:  # drawn here instead
                pass
        draw(series, path)
    return out


@dataclass(frozen=True)
class RunResult:
    """A finished run, its summary and its wall-clock figures (what :func:`run_and_write` returns)."""

    run: Run
    summary: dict
    timings: dict


#: A stability check before a run: ``preflight(scenario) -> list of problems`` (empty: go ahead).
Preflight = Callable[[Scenario], list]


def run_and_write(scenario: Scenario, out_dir: str | Path | None, *, preflight: Preflight | None = None,
                  allow_unstable: bool = False, progress: bool = False, plots: bool = True,
                  stage: Stage | None = None, scene: Scene | None = None, memo=None, drawer=None) -> RunResult:
    """Run one scenario, summarize it and write its files (``out_dir`` None writes nothing).

    ``preflight`` (for example :func:`microservo.analysis.preflight_check.preflight`) is called
    first; a design it finds problems with is refused with an :class:`InputError` listing
    them, unless ``allow_unstable``. ``stage`` and ``scene``: parts built beforehand, as
    :class:`microservo.cosim.loop.master.Master` takes them, and ``memo`` (a
    :class:`~microservo.cosim.loop.setup_memo.SetupMemo`); ``drawer``: where the PNGs are drawn
    (:func:`write_run`).
    """
    if preflight is not None:
        problems = preflight(scenario)
        if problems and not allow_unstable:
            raise InputError("the design is predicted unstable, refusing to run (use --allow-unstable to run it "
                             "anyway):\n  " + "\n  ".join(problems))
    start = time.perf_counter()
    run = run_scenario(scenario, progress=progress, stage=stage, scene=scene, memo=memo)
    timing = timings(run, wall_time_s=time.perf_counter() - start)
    summary = summarize(run)
    if out_dir is not None:
        write_run(run, out_dir, summary, timing, plots=plots, drawer=drawer)
    return RunResult(run, summary, timing)
