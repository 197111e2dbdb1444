"""Every figure the co-simulation side draws: a run's step response, focus and thermal plots,
Figure 5 (steps at four objectives), Figure 6 and depth maps.

Figures are drawn on matplotlib's Agg backend and saved atomically
(:func:`microservo.cosim.output.files.save_figure`); matplotlib is imported on first use,
so the commands that draw nothing do not pay for it.
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from microservo.cosim.metrics import feature_mean
from microservo.cosim.output.files import save_figure

if TYPE_CHECKING:  # a run's figures are drawn from plain series too, in a process that never loads a run
    from microservo.cosim.loop.record import Run


def subplots(nrows: int = 1, ncols: int = 1, *, figsize=None, layout=None, **kwargs):
    """``(figure, axes)`` as ``pyplot.subplots`` makes them, on a bare ``matplotlib.figure.Figure``:
    no pyplot, no backend, no figure manager (``savefig`` renders with Agg), so a run that draws
    one PNG does not import pyplot. matplotlib is imported on first use."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout=layout)
    return fig, fig.subplots(nrows, ncols, **kwargs)


def colormap(name: str):
    """matplotlib's registered colormap ``name``."""
    import matplotlib

    return matplotlib.colormaps[name]


def focus_series(run: Run, fsum: dict) -> dict:
    """What :func:`draw_focus` draws of a run's focus step: plain arrays (µm, s) and numbers."""
    f = run.focus
    um = 1e6
    ok = np.isfinite(f.measure) & (f.measure > 0)
    return {"t_stage_s": run.stage.t_s, "dz_true_um": (run.stage.x_true[:, 2] - f.z_focus_m) * um, "t_s": f.t_s,
            "dz_enc_um": (f.z_enc_m - f.z_focus_m) * um, "dz_target_um": (f.z_target_m - f.z_focus_m) * um,
            "band_ratio": f.depth_of_field_m / f.band_m, "feature": f.feature, "measure": f.measure, "ok": ok,
            "recut": f.retemplated & ok, "summary": fsum}


def draw_focus(series: dict, path: Path) -> Path:
    """The focus step (:func:`focus_series`): true defocus at stage rate, encoder samples and targets,
    and the focus measure."""
    fsum = series["summary"]
    fig, (ax, ax2) = subplots(2, 1, figsize=(7, 5.5), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    ax.plot(series["t_stage_s"], series["dz_true_um"], "-", lw=1, color="0.4", label="true dz (stage rate)")
    ax.plot(series["t_s"], series["dz_enc_um"], "o", ms=3, color="C1", label="encoder z at frame times")
    ax.step(series["t_s"], series["dz_target_um"], where="post", color="C0", lw=1, label="Z target")
    band = fsum["band_um"]
    ax.axhspan(-band, band, color="0.85", label=f"band ±{band:.2g} µm (Δ/{series['band_ratio']:.0f})")
    if fsum["settling_time_s"] is not None:
        ax.axvline(fsum["settling_time_s"], color="C2", ls="--", label=f"settled {fsum['settling_time_s']:.3f} s")
    ax.set_ylabel("z - z_focus [µm]")
    ax.set_title(f"focus servo on feature {series['feature']} ({fsum['method']}): start "
                 f"{fsum['start_defocus_um']:.1f} µm, final |dz| {fsum['final_abs_dz_um']:.2f} µm", fontsize=9)
    ax.grid(True, alpha=0.4)
    ax.legend(fontsize=8, loc="upper right")
    t, meas, ok, recut = series["t_s"], series["measure"], series["ok"], series["recut"]
    ax2.semilogy(t[ok], meas[ok], "o-", ms=3, color="C3")
    ax2.semilogy(t[recut], meas[recut], "s", mfc="none", ms=7, color="k", label="templates re-cut")
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("focus measure")
    ax2.grid(True, alpha=0.4)
    if recut.any():
        ax2.legend(fontsize=8, loc="lower right")
    return save_figure(fig, path)


def plot_focus(run: Run, fsum: dict, path: Path) -> Path:
    """:func:`draw_focus` of the run's :func:`focus_series`."""
    return draw_focus(focus_series(run, fsum), path)


def step_response_series(run: Run, summary: dict) -> dict:
    """What :func:`draw_step_response` draws of one run: plain arrays (px, s) and numbers."""
    v = run.vision
    step = run.step_vector_px
    size = float(np.hypot(*step)) or 1.0
    d = step / size
    meas = 1.0 + (feature_mean(v.error_px) @ d) / size
    true = 1.0 + (np.nanmean(v.true_features_px - run.desired_px[None], axis=1) @ d) / size
    fine = run.true_features_at_stage_rate()
    fine_y = size + (np.nanmean(fine - run.desired_px[None], axis=1) @ d)
    return {"size_px": size, "t_stage_s": run.stage.t_s, "fine_px": fine_y, "t_s": v.t_s, "tracked_px": meas * size,
            "true_px": true * size, "objective": run.scenario.optics.objective, "status": run.status,
            "summary": summary}


def draw_step_response(series: dict, path: Path) -> Path:
    """One run's step (:func:`step_response_series`): the true position at stage rate, the tracked and
    true positions at frame times, the band."""
    summary, size = series["summary"], series["size_px"]
    fig, ax = subplots(figsize=(7, 4))
    ax.plot(series["t_stage_s"], series["fine_px"], "-", lw=1, color="0.4", label="true position (stage rate)")
    ax.step(series["t_s"], series["tracked_px"], where="post", label="tracked (30 Hz samples)", color="C0")
    ax.plot(series["t_s"], series["true_px"], "o", ms=3, label="true position at frame times", color="C1")
    band = summary["settling_band_px"]
    ax.axhspan(size - band, size + band, color="0.85", label=f"settling band ±{band:.2g} px")
    if np.isfinite(summary.get("settling_time_s") or np.nan):
        ax.axvline(summary["settling_time_s"], color="C2", ls="--", label=f"settled {summary['settling_time_s']:.3f} s")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("feature displacement along the step [px]")
    ax.set_title(f"{series['objective']}: {size:.0f} px step ({summary['step_um']:.2f} µm), status {series['status']}")
    ax.grid(True, alpha=0.4)
    ax.legend(loc="lower right", fontsize=8)
    return save_figure(fig, path)


def plot_step_response(run: Run, summary: dict, path: Path) -> Path:
    """:func:`draw_step_response` of the run's :func:`step_response_series`."""
    return draw_step_response(step_response_series(run, summary), path)


def thermal_series(run: Run, thermal: dict, object_pixel_um: float) -> dict:
    """What :func:`draw_thermal` draws of a thermal hold: plain arrays (µm, s) and numbers."""
    v = run.vision
    err_um = np.hypot(*(np.nanmean(v.true_features_px - run.desired_px[None], axis=1).T)) * object_pixel_um
    return {"t_s": v.t_s, "error_um": err_um, "object_pixel_um": object_pixel_um,
            "objective": run.scenario.optics.objective, "thermal": thermal}


def draw_thermal(series: dict, path) -> Path:
    """Encoder-only drift beside the visual servo's true feature error over a thermal hold (µm;
    :func:`thermal_series`)."""
    thermal, pix_um = series["thermal"], series["object_pixel_um"]
    fig, ax = subplots(figsize=(7, 4))
    s = thermal["encoder_only_series"]
    ax.plot(s["t_s"], s["drift_um"], label="encoder-only positioning: true drift", color="C3")
    ax.plot(series["t_s"], series["error_um"], label="visual servo: true feature error", color="C0")
    ax.axhline(thermal["deadband_px"] * pix_um, color="0.5", ls="--",
               label=f"deadband {thermal['deadband_px']} px = {thermal['deadband_px'] * pix_um:.3g} µm")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position error [µm]")
    ax.set_title(f"Thermal growth, ΔT = {thermal['dT_K']} K (τ = {thermal['tau_s']} s), {series['objective']}")
    ax.grid(True, alpha=0.4)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_thermal(run: Run, thermal: dict, object_pixel_um: float, path) -> Path:
    """:func:`draw_thermal` of the run's :func:`thermal_series`."""
    return draw_thermal(thermal_series(run, thermal, object_pixel_um), path)


def plot_figure5(curves: dict, path, paper_settling_s: float | None = None) -> Path:
    """Figure 5: the step response at each objective.

    ``curves`` maps an objective to ``{"t_s", "displacement_px", "target_px", "band_px"}``
    (:func:`microservo.cosim.experiments.table1.figure5_curve`); each target is drawn with
    its settling band.
    """
    fig, ax = subplots(figsize=(7, 4.2))
    for i, (obj, c) in enumerate(curves.items()):
        ax.plot(c["t_s"], c["displacement_px"], "-o", ms=3, color=f"C{i}", label=obj)
    for target, band in sorted({(c["target_px"], c["band_px"]) for c in curves.values()}):
        ax.axhspan(target - band, target + band, color="0.88", zorder=0,
                   label=f"target {target:g} px, settling band ±{band:.2g} px")
    if paper_settling_s is not None:
        ax.axvline(paper_settling_s, color="k", ls=":", label=f"paper: ≈{paper_settling_s:g} s")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("feature displacement along the step [px]")
    steps = ", ".join(f"{s:g}" for s in sorted({c["target_px"] for c in curves.values()}))
    ax.set_title(f"{steps} px step at {len(curves)} objective(s) (cf. the paper's Figure 5)")
    ax.grid(True, alpha=0.4)
    ax.legend(fontsize=8, loc="lower right")
    return save_figure(fig, path)


def plot_figure6(path, frames, dm, truth_m, optics, head: dict) -> Path:
    """Figure 6-like: sharpest-frame composite, height map with a colour bar, ridge profile vs truth."""
    return save_figure(figure6_figure(frames, dm, truth_m, optics, head), path)


def figure6_title(head: dict) -> str:
    """The profile panel's title of :func:`figure6_figure`: the headline row's error and repeatability."""
    return (f"RMS error {head['rms_error_um']:.2f} µm = {head['rms_error_dof']:.3f} Δ, "
            f"repeatability {head['repeatability_um']:.2f} µm (paper ≈ 8)")


def retitle_figure6(fig, head: dict) -> bool:
    """Give a :func:`figure6_figure` drawn before the table was known (with a placeholder ``head``) the
    title of ``head``, if it has as many characters as the one it replaces: the same width in a font of
    equal-width digits (and a title narrower than its panel does not move the layout anyway), so the
    figure is the one :func:`plot_figure6` draws. False (the figure left as it was) otherwise: it needs
    drawing afresh."""
    title = fig.axes[2].title
    text = figure6_title(head)
    if len(text) != len(title.get_text()):
        return False
    title.set_text(text)
    return True


def figure6_figure(frames, dm, truth_m, optics, head: dict):
    """The matplotlib figure of :func:`plot_figure6`, laid out, not yet drawn."""
    import matplotlib

    composite = np.take_along_axis(frames, dm.peak_index[None].astype(np.intp), axis=0)[0]
    height_um = -dm.depth_m * 1e6  # h = focus_z - z_best, focus_z = 0
    truth_h_um = -truth_m * 1e6
    fig, axes = subplots(1, 3, figsize=(15, 4.3), gridspec_kw={"width_ratios": [1, 1.15, 1.1]})
    ax = axes[0]
    # full scale: the smallest 2^b - 1 (b >= 8) that holds the frames (an 8-bit frame's 255, a 12-bit one's 4095)
    full = 2 ** max(8, int(np.max(frames)).bit_length()) - 1
    ax.imshow(composite, cmap="gray", vmin=0, vmax=full)
    ax.set_title("sharpest frame per pixel (composite)", fontsize=9)
    ax.set_xlabel("column [px]")
    ax.set_ylabel("row [px]")
    ax = axes[1]
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.6")
    im = ax.imshow(np.ma.masked_invalid(height_um), cmap=cmap, interpolation="nearest")
    cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    cb.set_label("surface height [µm]")
    ax.set_title(f"dense depth map ({head['measure']}, {head['interpolation']}; grey: masked)", fontsize=9)
    ax.set_xlabel("column [px]")
    ax = axes[2]
    x_um = (np.arange(height_um.shape[1]) - (height_um.shape[1] - 1) / 2) * optics.object_pixel_m[0] * 1e6
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # columns with every pixel masked
        prof = np.nanmedian(height_um, axis=0)
    ax.plot(x_um, np.median(truth_h_um, axis=0), "k-", lw=1, label="ground truth (scene height map)")
    ax.plot(x_um, prof, ".", ms=2, color="C1", label="depth from focus (median over rows)")
    ax.set_xlabel("position across the ridge [µm]")
    ax.set_ylabel("height [µm]")
    ax.set_title(figure6_title(head), fontsize=9)
    ax.grid(True, alpha=0.4)
    ax.legend(fontsize=8, loc="lower center")
    fig.suptitle(f"File serration at {optics.name}: {frames.shape[0]} frames in steps of "
                 f"Δ = {optics.depth_of_field_m * 1e6:.2f} µm (cf. the paper's Figure 6)", fontsize=10)
    fig.tight_layout()
    return fig


def plot_depth_map(rel_um: np.ndarray, summary: dict, path, title: str | None = None) -> Path:
    """The depth map (µm, NaN masked) with a colour bar."""
    import matplotlib

    h, w = rel_um.shape
    fig, ax = subplots(figsize=(6.4, 6.4 * h / w + 0.8))
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.6")
    im = ax.imshow(np.ma.masked_invalid(rel_um), cmap=cmap, interpolation="nearest")
    cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    cb.set_label("stage z of best focus [µm]")
    ax.set_xlabel("column [px]")
    ax.set_ylabel("row [px]")
    ax.set_title(title or f"depth from focus: {summary['method']}, {summary['interpolation']}, "
                          f"coverage {summary['coverage']:.0%} (grey: masked)", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_calibration(record: dict, path) -> Path:
    """A calibration: where each move put the features (mean over them, px) beside the fitted map's prediction,
    and the stage axes as the map draws them in the image."""
    A = np.asarray(record["matrix_px_per_um"], dtype=float)
    moves = np.asarray(record["moves_um"], dtype=float)
    D = np.asarray(record["displacements_px"], dtype=float).mean(axis=1)
    pred = moves @ A.T
    fig, (ax, ax2) = subplots(1, 2, figsize=(10, 4.4))
    ax.plot(pred[:, 0], pred[:, 1], "+", ms=10, color="C0", label="fitted map × stage move")
    ax.plot(D[:, 0], D[:, 1], "o", ms=4, mfc="none", color="C3", label="tracked (mean of the features)")
    ax.set_xlabel("image displacement, columns [px]")
    ax.set_ylabel("image displacement, rows [px]")
    ax.invert_yaxis()
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.4)
    ax.legend(fontsize=8)
    ax.set_title(f"residual RMS {record['residual_rms_px']:.3f} px, max {record['residual_max_px']:.3f} px", fontsize=9)
    for j, (d, c) in enumerate(zip(record["dofs"], ("C0", "C2"))):
        col = A[:, j] / np.linalg.norm(A[:, j])
        ax2.annotate("", xy=(col[0], col[1]), xytext=(0, 0), arrowprops={"arrowstyle": "->", "color": c, "lw": 2})
        ax2.text(1.1 * col[0], 1.1 * col[1], f"stage +{d.upper()}", color=c, ha="center", va="center")
    ax2.set_xlim(-1.4, 1.4)
    ax2.set_ylim(1.4, -1.4)
    ax2.set_aspect("equal")
    ax2.set_xlabel("image columns")
    ax2.set_ylabel("image rows")
    ax2.grid(True, alpha=0.3)
    flip = ", flipped" if record["flipped"] else ""
    ax2.set_title(f"pixel {record['pixel_size_um'][0]:.4g} × {record['pixel_size_um'][1]:.4g} µm, rotation "
                  f"{record['rotation_deg']:.2f}°{flip}, shear {record['shear_deg']:.2f}°", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


#: What a heat map's title says of its hatched and empty cells (a task sweep's: no settling, so no +inf).
HEATMAP_NOTE = "hatched: inf, not settled; '-': no value"


def plot_sweep_heatmap(x_key: str, x_values: list, y_key: str, y_values: list, panels: list, quantity: str,
                       path, note: str = HEATMAP_NOTE) -> Path:
    """A sweep's heat map: ``quantity`` over two grid axes, one panel per ``(title, values)``.

    ``values[i][j]`` is the point at ``y_values[i]``, ``x_values[j]``; axis values are shown as
    categories in grid order. Each cell is written in it; +inf (a run that did not settle) is
    hatched and marked "inf", NaN (no run, or a run that raised) is left white and marked "-".
    """
    import matplotlib

    n = len(panels)
    cols = int(np.ceil(np.sqrt(n)))
    rows = -(-n // cols)
    panel_w, panel_h = max(2.8, 0.75 * len(x_values) + 1.3), max(2.0, 0.45 * len(y_values) + 1.2)
    fig, axes = subplots(rows, cols, figsize=(panel_w * cols + 1.0, panel_h * rows + 0.5), squeeze=False,
                             layout="constrained")
    finite = [v for _, arr in panels for v in np.ravel(arr) if np.isfinite(v)]
    lo, hi = (min(finite), max(finite)) if finite else (0.0, 1.0)
    if hi == lo:
        hi = lo + (abs(lo) or 1.0) * 1e-3
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="white")
    image = None
    for k, (title, arr) in enumerate(panels):
        ax = axes[k // cols][k % cols]
        arr = np.asarray(arr, dtype=float)
        image = ax.imshow(np.ma.masked_invalid(arr), cmap=cmap, vmin=lo, vmax=hi, origin="lower", aspect="auto")
        for i in range(arr.shape[0]):
            for j in range(arr.shape[1]):
                v = arr[i, j]
                if np.isposinf(v):
                    ax.add_patch(matplotlib.patches.Rectangle((j - 0.5, i - 0.5), 1, 1, facecolor="0.75",
                                                              hatch="//", edgecolor="0.45", lw=0))
                    text, colour = "inf", "k"
                elif np.isnan(v):
                    text, colour = "-", "0.3"
                else:
                    text = f"{v:.3g}"
                    colour = "w" if (v - lo) / (hi - lo) < 0.6 else "k"
                ax.text(j, i, text, ha="center", va="center", fontsize=8, color=colour)
        ax.set_xticks(range(len(x_values)), [str(v) for v in x_values], fontsize=8)
        ax.set_yticks(range(len(y_values)), [str(v) for v in y_values], fontsize=8)
        ax.set_xlabel(x_key, fontsize=8)
        ax.set_ylabel(y_key, fontsize=8)
        if title:
            ax.set_title(title, fontsize=8)
    for k in range(n, rows * cols):
        axes[k // cols][k % cols].set_visible(False)
    if image is not None:
        cb = fig.colorbar(image, ax=axes.ravel().tolist(), fraction=0.046, pad=0.04)
        cb.set_label(quantity, fontsize=8)
    fig.suptitle(f"{quantity} per point ({note})", fontsize=9)
    return save_figure(fig, path)


def plot_depth_map_with_uncertainty(rel_um: np.ndarray, sigma_um: np.ndarray, summary: dict, path,
                                    title: str | None = None) -> Path:
    """The depth map (µm, NaN masked), each kept pixel's expected error (µm), and the coverage-versus-error
    curve of ``summary["coverage_curve"]`` (expected RMS error against the fraction of pixels kept, one
    point per confidence threshold, the map's own marked)."""
    import matplotlib

    h, w = rel_um.shape
    fig, axes = subplots(1, 3, figsize=(15.0, 4.6 * max(h / w, 0.6) + 0.8),
                             gridspec_kw={"width_ratios": [1.0, 1.0, 0.9]})
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.6")
    im = axes[0].imshow(np.ma.masked_invalid(rel_um), cmap=cmap, interpolation="nearest")
    fig.colorbar(im, ax=axes[0], fraction=0.046, pad=0.04).set_label("stage z of best focus [µm]")
    axes[0].set_title(title or f"depth from focus: {summary['method']}, {summary['interpolation']}, "
                               f"coverage {summary['coverage']:.0%} (grey: masked)", fontsize=9)
    scmap = matplotlib.colormaps["magma"].with_extremes(bad="0.6")
    finite = sigma_um[np.isfinite(sigma_um)]
    vmax = float(np.percentile(finite, 99)) if finite.size else 1.0
    im2 = axes[1].imshow(np.ma.masked_invalid(sigma_um), cmap=scmap, vmin=0.0, vmax=vmax, interpolation="nearest")
    fig.colorbar(im2, ax=axes[1], fraction=0.046, pad=0.04).set_label("expected depth error σ [µm]")
    axes[1].set_title("per-pixel uncertainty (depth_sigma_um.npy)", fontsize=9)
    for ax in axes[:2]:
        ax.set_xlabel("column [px]")
        ax.set_ylabel("row [px]")
    ax = axes[2]
    curve = summary.get("coverage_curve") or []
    pts = [(c["coverage"], c["expected_rms_um"], c["min_confidence"]) for c in curve
           if c["expected_rms_um"] is not None and np.isfinite(c["expected_rms_um"])]
    if pts:
        cov, err, conf = (np.array(v) for v in zip(*pts))
        ax.plot(100 * cov, err, "o-", color="C0", label="expected RMS error (from σ)")
        for x, y, c in zip(cov, err, conf):
            ax.annotate(f"{c:g}", (100 * x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
        here = summary.get("min_confidence")
        sel = [i for i, c in enumerate(conf) if here is not None and abs(c - here) < 1e-9]
        if sel:
            ax.plot(100 * cov[sel], err[sel], "s", ms=10, mfc="none", mec="C3", label=f"this map (≥ {here:g} σ)")
        measured = [(c["coverage"], c["rms_error_um"]) for c in curve if c.get("rms_error_um") is not None]
        if measured:
            mc, me = (np.array(v) for v in zip(*measured))
            ax.plot(100 * mc, me, "x--", color="C1", label="measured RMS error (truth)")
        ax.legend(fontsize=8)
    ax.set_xlabel("pixels kept [%]")
    ax.set_ylabel("RMS depth error [µm]")
    ax.set_title("coverage vs error (labels: min confidence, σ)", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path)
