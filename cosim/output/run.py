"""What a run leaves on disk: summary.json, vision.csv, stage.csv, scenario.toml, step_response.png
(and, with the focus servo on, focus.csv and focus.png; summary.json then has a "focus" block).

Positions are written in µm and px at this edge (SI inside). Every file is
written atomically (microservo.cosim.output.files), so an interrupted batch keeps finished runs.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from microservo.cosim import scenario as scenario_mod
from microservo.cosim.loop.master import Run
from microservo.cosim.metrics import step_metrics
from microservo.cosim.output.files import atomic_write_text, save_figure, write_csv, write_json


def object_pixel_um(run: Run) -> float:
    from microservo.cosim.loop.master import build_optics

    """Object-space size of one pixel along x (columns), µm."""
    return build_optics(run.scenario).object_pixel_m[0] * 1e6


def summarize(run: Run, wall_time_s: float | None = None) -> dict:
    """The run's step metrics and status (units in the key names)."""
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
        "simulated_s": float(v.t_s[-1]) if len(v.t_s) else 0.0,
        "median_frame_cost_s": {k: v for k, v in run.timings_s.items() if k != "loop_s"},
        "loop_wall_s": run.timings_s.get("loop_s"),
    }
    loop_s = run.timings_s.get("loop_s")
    if loop_s:
        # simulated time of the frames the loop ran (n frames span n periods) per wall second of the loop
        out["real_time_factor"] = len(v.t_s) / sc.run.frame_rate_hz / loop_s
    if wall_time_s:
        out["wall_time_s"] = wall_time_s  # whole run: parts built, frame 0 rasterized, features selected, loop
    if run.focus is not None:
        out["focus"] = focus_summary(run)
    return out


def focus_summary(run: Run) -> dict:
    """The focus servo's step metrics from the TRUE z at stage rate (µm at this edge):
    :func:`microservo.controllers.focus_servo.focus_step_metrics` of ``dz = z_true - z_focus``."""
    from microservo.controllers.focus_servo import focus_step_metrics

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


def write_run(run: Run, out_dir: str | Path, summary: dict) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    v, s = run.vision, run.stage
    m = v.features_px.shape[1]
    rows = []
    for k in range(len(v.t_s)):
        for i in range(m):
            rows.append([k, float(v.t_s[k]), i, float(v.features_px[k, i, 0]), float(v.features_px[k, i, 1]),
                         float(v.true_features_px[k, i, 0]), float(v.true_features_px[k, i, 1]),
                         float(v.error_px[k, i, 0]), float(v.error_px[k, i, 1]), float(v.residual[k, i]),
                         int(v.lost[k, i])] + [float(u) for u in v.command[k]])
    dof_cols = [f"u_{d}_{'mrad_s' if d == 'theta' else 'mm_s'}" for d in run.scenario.controller.dofs]
    cmd_scale = 1e3
    for r in rows:
        r[11:] = [u * cmd_scale for u in r[11:]]
    write_csv(out / "vision.csv", ["frame", "t_s", "feature", "x_px", "y_px", "x_true_px", "y_true_px",
                                   "error_x_px", "error_y_px", "residual", "lost"] + dof_cols, rows)
    axes = ["x", "y", "z"]
    header = ["t_s"] + [f"{a}_true_um" for a in axes] + ["theta_true_urad"] + [f"{a}_enc_um" for a in axes] + \
             ["theta_enc_urad"] + [f"{a}_current_A" for a in axes + ["theta"]] + [f"{a}_saturated" for a in axes + ["theta"]]
    srows = [[float(s.t_s[i])] + (s.x_true[i] * 1e6).tolist() + (s.x_enc[i] * 1e6).tolist() + s.current_a[i].tolist()
             + s.saturated[i].astype(int).tolist() for i in range(len(s.t_s))]
    write_csv(out / "stage.csv", header, srows)
    atomic_write_text(out / "scenario.toml", scenario_mod.dumps(run.scenario))
    write_json(out / "summary.json", summary)
    plot_step_response(run, summary, out / "step_response.png")
    if run.focus is not None:
        f = run.focus
        write_csv(out / "focus.csv", ["frame", "t_s", "focus_measure", "z_enc_um", "z_true_um", "dz_true_um",
                                      "z_target_um", "phase", "retemplated"],
                  [[k, float(f.t_s[k]), float(f.measure[k]), f.z_enc_m[k] * 1e6, f.z_true_m[k] * 1e6,
                    (f.z_true_m[k] - f.z_focus_m) * 1e6, f.z_target_m[k] * 1e6, str(f.phase[k]), int(f.retemplated[k])]
                   for k in range(len(f.t_s))])
        plot_focus(run, summary["focus"], out / "focus.png")
    return out


def plot_focus(run: Run, fsum: dict, path: Path) -> Path:
    """The focus step: true defocus at stage rate, encoder samples and targets, and the focus measure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = run.focus
    um = 1e6
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    ax.plot(run.stage.t_s, (run.stage.x_true[:, 2] - f.z_focus_m) * um, "-", lw=1, color="0.4",
            label="true dz (stage rate)")
    ax.plot(f.t_s, (f.z_enc_m - f.z_focus_m) * um, "o", ms=3, color="C1", label="encoder z at frame times")
    ax.step(f.t_s, (f.z_target_m - f.z_focus_m) * um, where="post", color="C0", lw=1, label="Z target")
    band = fsum["band_um"]
    ax.axhspan(-band, band, color="0.85", label=f"band ±{band:.2g} µm (Δ/{f.depth_of_field_m / f.band_m:.0f})")
    if fsum["settling_time_s"] is not None:
        ax.axvline(fsum["settling_time_s"], color="C2", ls="--", label=f"settled {fsum['settling_time_s']:.3f} s")
    ax.set_ylabel("z - z_focus [µm]")
    ax.set_title(f"focus servo on feature {f.feature} ({fsum['method']}): start {fsum['start_defocus_um']:.1f} µm, "
                 f"final |dz| {fsum['final_abs_dz_um']:.2f} µm", fontsize=9)
    ax.grid(True, alpha=0.4)
    ax.legend(fontsize=8, loc="upper right")
    ok = np.isfinite(f.measure) & (f.measure > 0)
    ax2.semilogy(f.t_s[ok], f.measure[ok], "o-", ms=3, color="C3")
    recut = f.retemplated & ok
    ax2.semilogy(f.t_s[recut], f.measure[recut], "s", mfc="none", ms=7, color="k", label="templates re-cut")
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("focus measure")
    ax2.grid(True, alpha=0.4)
    if recut.any():
        ax2.legend(fontsize=8, loc="lower right")
    return save_figure(fig, path)


def plot_step_response(run: Run, summary: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v = run.vision
    step = run.step_vector_px
    size = float(np.hypot(*step)) or 1.0
    d = step / size
    meas = 1.0 + (np.nanmean(v.error_px, axis=1) @ d) / size
    true = 1.0 + (np.nanmean(v.true_features_px - run.desired_px[None], axis=1) @ d) / size
    fig, ax = plt.subplots(figsize=(7, 4))
    fine = run.true_features_at_stage_rate()
    fine_y = size + (np.nanmean(fine - run.desired_px[None], axis=1) @ d)
    ax.plot(run.stage.t_s, fine_y, "-", lw=1, color="0.4", label="true position (stage rate)")
    ax.step(v.t_s, meas * size, where="post", label="tracked (30 Hz samples)", color="C0")
    ax.plot(v.t_s, true * size, "o", ms=3, label="true position at frame times", color="C1")
    band = summary["settling_band_px"]
    ax.axhspan(size - band, size + band, color="0.85", label=f"settling band ±{band:.2g} px")
    if np.isfinite(summary.get("settling_time_s") or np.nan):
        ax.axvline(summary["settling_time_s"], color="C2", ls="--", label=f"settled {summary['settling_time_s']:.3f} s")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("feature displacement along the step [px]")
    ax.set_title(f"{run.scenario.optics.objective}: {size:.0f} px step ({summary['step_um']:.2f} µm), status {run.status}")
    ax.grid(True, alpha=0.4)
    ax.legend(loc="lower right", fontsize=8)
    return save_figure(fig, path)
