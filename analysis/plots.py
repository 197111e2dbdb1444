"""Every figure of the analysis: pole maps, predicted steps, latency sensitivity, prediction beside co-simulation, stage fits.

Drawn on matplotlib's Agg backend and saved atomically; matplotlib is imported on first use.
"""
from __future__ import annotations

import math

import numpy as np

from microservo.analysis.identify import increments
from microservo.cosim.output.files import save_figure
from microservo.cosim.output.plots import colormap, subplots


def plot_pole_map(loci: dict, path, title: str = "Closed-loop poles as Q varies") -> None:
    """Pole-locus plot (matplotlib, Agg), one panel per objective: ``loci`` maps objective ->
    (q_values, poles array from :func:`pole_locus`); poles coloured by log10 Q, unit circle
    drawn, unstable poles ringed. Written atomically to ``path`` (PNG)."""
    from matplotlib.colors import LogNorm

    n = len(loci)
    cols = min(n, 2)
    rows = (n + cols - 1) // cols
    fig, axes = subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows), squeeze=False)
    th = np.linspace(0, 2 * np.pi, 400)
    all_q = np.concatenate([np.asarray(q, dtype=float) for q, _ in loci.values()])
    norm = LogNorm(vmin=max(all_q.min(), 1e-300), vmax=all_q.max())
    sc = None
    for ax, (name, (qs, poles)) in zip(axes.ravel(), loci.items()):
        qq = np.repeat(np.asarray(qs, dtype=float)[:, None], poles.shape[1], axis=1)
        ax.plot(np.cos(th), np.sin(th), "k-", lw=0.8)
        sc = ax.scatter(poles.real.ravel(), poles.imag.ravel(), c=qq.ravel(), norm=norm, cmap="viridis", s=9)
        bad = np.abs(poles) >= 1.0
        if bad.any():
            ax.scatter(poles.real[bad], poles.imag[bad], s=40, facecolors="none", edgecolors="r", label="unstable")
            ax.legend(fontsize=7, loc="lower left")
        ax.set_aspect("equal")
        ax.set_xlim(-1.15, 1.15)
        ax.set_ylim(-1.15, 1.15)
        ax.axhline(0, color="0.85", lw=0.5)
        ax.axvline(0, color="0.85", lw=0.5)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("Re z")
        ax.set_ylabel("Im z")
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    if sc is not None:
        fig.colorbar(sc, ax=axes.ravel().tolist(), shrink=0.8, label="Q (1/px^2)")
    fig.suptitle(title, fontsize=10)
    save_figure(fig, path)


def plot_steps(steps: dict, path, step_px: float, band: float) -> None:
    """Predicted step responses: ``steps`` maps objective -> (t_s, x_px). Written atomically (PNG)."""
    fig, ax = subplots(figsize=(7, 4))
    styles = ["-", "--", "-.", ":"]
    for i, (name, (t, y)) in enumerate(steps.items()):
        ax.step(t, y, where="post", label=name, ls=styles[i % len(styles)], lw=1.6)
    ax.axhspan(step_px * (1 - band), step_px * (1 + band), color="0.9", label=f"{band:.0%} band")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("feature x (px)")
    ax.set_title(f"Predicted {step_px:g} px step response (frame times)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, path)


def plot_comparisons(comparisons, path, title: str) -> None:
    """One panel per comparison: predicted (line) and co-simulated (markers) displacement,
    the settling band and both settling times. PNG, written atomically."""
    n = len(comparisons)
    cols = min(n, 4)
    rows = (n + cols - 1) // cols
    fig, axes = subplots(rows, cols, figsize=(3.6 * cols, 2.9 * rows), squeeze=False)
    for ax, c in zip(axes.ravel(), comparisons):
        ax.axhspan(c.step_px - c.band_px, c.step_px + c.band_px, color="0.88")
        ax.plot(c.t_s, c.predicted_px, "-x", ms=3.5, color="C0", lw=1.2, label="predicted (python-control)")
        ax.plot(c.t_s, c.cosim_px, "o", ms=2.5, color="C3", label="co-simulated (seed 1)")
        for v, col in ((c.predicted.settling_time_s, "C0"), (c.cosim.settling_time_s, "C3")):
            if math.isfinite(v):
                ax.axvline(v, color=col, ls="--", lw=0.9)
        parted = c.parted()
        ax.set_title(c.label + ("" if not parted else "  (parts: " + ", ".join(parted) + ")"), fontsize=8)
        ax.set_xlabel("time [s]", fontsize=8)
        ax.set_ylabel("displacement [px]", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    axes[0, 0].legend(fontsize=6, loc="lower right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def plot_latency_sensitivity(rows, path, title: str):
    """Largest closed-loop |z| against latency, one curve per objective; ``rows`` are figures dicts."""
    fig, ax = subplots(figsize=(6.5, 3.8))
    objectives = list(dict.fromkeys(r["objective"] for r in rows))
    latencies = sorted({r["latency_frames"] for r in rows})
    for i, obj in enumerate(objectives):
        rs = sorted((r for r in rows if r["objective"] == obj), key=lambda r: r["latency_frames"])
        ax.plot([r["latency_frames"] for r in rs], [r["spectral_radius"] for r in rs], "-o", color=f"C{i}", label=obj)
    ax.axhline(1.0, color="r", ls="--", lw=1, label="|z| = 1 (stability limit)")
    ax.set_xlabel("camera latency [frames]")
    ax.set_ylabel("largest closed-loop |z|")
    ax.set_xticks(latencies)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


#: Seconds of the validation record the increment panel of :func:`plot_stage_fit` shows.
FIT_ZOOM_S = 2.0


def plot_stage_fit(identification, path, title: str = "Stage identification: validation record") -> None:
    """Measured vs simulated response of each identified axis on its validation record (PNG, atomically).

    ``identification`` is a :class:`microservo.analysis.identify.StageIdentification`. Per axis a
    column: the position from rest (µm) over the record and the increment per sample (µm) over
    its first ``FIT_ZOOM_S``, measured (dots) and the model's free run (line), the samples outside
    the fit mask shaded; the NRMSE in the titles.
    """
    dofs = identification.dofs
    fig, axes = subplots(2, len(dofs), figsize=(5.2 * len(dofs), 5.6), squeeze=False)
    for col, d in enumerate(dofs):
        fit = identification.axes[d]
        rec = fit.validation
        t = (np.arange(len(rec.u)) + 1) * fit.h
        y = (np.asarray(rec.y) - rec.y[0]) * 1e6
        y_sim = fit.simulate(rec.u) * 1e6
        inc, inc_sim = increments(rec.y) * 1e6, np.diff(y_sim, prepend=0.0)
        unit = "µrad" if d == "theta" else "µm"
        zoom = t <= FIT_ZOOM_S + 1e-9
        out = ~np.asarray(rec.mask)
        for ax, keep, meas, sim, label in (
                (axes[0, col], slice(None), y, y_sim, f"position from rest ({unit})"),
                (axes[1, col], zoom, inc, inc_sim, f"increment per sample ({unit}), first {FIT_ZOOM_S:g} s")):
            ax.fill_between(t[keep], 0, 1, where=out[keep], color="0.9", transform=ax.get_xaxis_transform(),
                            step="pre", label="not fitted")
            ax.plot(t[keep], meas[keep], ".", ms=3.0, color="C3", label="measured")
            ax.step(t[keep], sim[keep], where="pre", lw=0.9, color="C0", label="model (free run)")
            ax.set_ylabel(label, fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        n = fit.nrmse["validation"]
        axes[0, col].set_title(f"{d}: orders na={fit.na} nb={fit.nb} nk={fit.nk}; NRMSE position {n['position']:.5f}",
                               fontsize=9)
        axes[1, col].set_title(f"{d}: NRMSE increment {n['increment']:.4f} (validation, seed {rec.seed})", fontsize=9)
        axes[1, col].set_xlabel("time (s)", fontsize=8)
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle(f"{title} ({identification.stage_name}, {identification.command} commands, "
                 f"h = {identification.h * 1e3:.4g} ms)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def plot_calibration_maps(maps: dict, path, title: str = "Stability and settling over the controller's map error"):
    """``maps``: objective -> list of :func:`microservo.analysis.robust.calibration_map` dicts (one per extra
    delay). One panel each: predicted settling time (colour, s) where stable, grey where unstable, the
    stability boundary (|z| = 1) drawn, the nominal point (scale 1, rotation 0) marked. PNG, atomically."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import LogNorm

    names = list(maps)
    cols = max(len(v) for v in maps.values())
    fig, axes = subplots(len(names), cols, figsize=(3.5 * cols, 3.0 * len(names)), squeeze=False)
    mesh = None
    for r, name in enumerate(names):
        for c, m in enumerate(maps[name]):
            ax = axes[r, c]
            rot, sc = np.array(m["rotations_deg"]), np.array(m["scales"])
            rho = np.array(m["spectral_radius"])
            ts = np.array([[np.nan if v is None else max(v, 1e-3) for v in row] for row in m["settling_time_s"]])
            re, se = _edges(rot, log=False), _edges(sc, log=True)
            norm = LogNorm(vmin=1 / 30, vmax=10)
            rgba = colormap("viridis_r")(norm(np.nan_to_num(ts, nan=1.0)))
            rgba[np.isnan(ts)] = (1.0, 1.0, 1.0, 1.0)  # stable, not settled within the horizon
            rgba[rho >= 1.0] = (0.6, 0.6, 0.6, 1.0)  # unstable
            ax.pcolormesh(re, se, rgba, shading="flat")
            mesh = ScalarMappable(norm=norm, cmap="viridis_r")
            ax.contour(rot, sc, rho, levels=[1.0], colors="r", linewidths=1.2)
            ax.plot([0], [1], "k+", ms=10, mew=2)
            ax.set_yscale("log")
            ax.set_title(f"{name}, {m['delay_frames']:.2g} frames delay", fontsize=8)
            ax.set_xlabel("rotation error (deg)", fontsize=8)
            ax.set_ylabel("scale error", fontsize=8)
            ax.tick_params(labelsize=7)
        for c in range(len(maps[name]), cols):
            axes[r, c].set_visible(False)
    if mesh is not None:
        fig.colorbar(mesh, ax=axes.ravel().tolist(), shrink=0.6, label="predicted settling (s); grey: unstable; white: unsettled")
    fig.suptitle(title + " (red: |z| = 1; +: nominal)", fontsize=10)
    save_figure(fig, path)


def _edges(centres: np.ndarray, log: bool) -> np.ndarray:
    """Cell edges around grid centres (midpoints; geometric ones on a log axis)."""
    c = np.log(centres) if log else np.asarray(centres, dtype=float)
    mid = (c[1:] + c[:-1]) / 2.0
    e = np.concatenate([[c[0] - (mid[0] - c[0])], mid, [c[-1] + (c[-1] - mid[-1])]])
    return np.exp(e) if log else e


def plot_latency_curves(curves: dict, path, title: str = "Largest closed-loop pole as the delay grows"):
    """``curves``: objective -> :func:`microservo.analysis.robust.latency_curve`. PNG, atomically."""
    fig, ax = subplots(figsize=(6.5, 3.8))
    for name, cv in curves.items():
        ax.plot(cv["extra_delay_frames"], cv["spectral_radius"], "-", lw=1.4, label=name)
    ax.axhline(1.0, color="r", lw=0.9, ls="--", label="|z| = 1")
    ax.set_xlabel("extra delay (frames, fractional)")
    ax.set_ylabel("largest |z|")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, path)


def plot_jitter(mc: dict, path, cosim: dict | None = None, title: str = "Settling under jitter"):
    """``mc``: objective -> :func:`microservo.analysis.robust.jitter_monte_carlo`; ``cosim``: objective ->
    co-simulated settling times (s) to mark. Histograms of the Monte-Carlo settling times, the worst case
    (largest delay) and no jitter drawn. PNG, atomically."""
    n = len(mc)
    fig, axes = subplots(1, n, figsize=(3.8 * n, 3.2), squeeze=False)
    for ax, (name, m) in zip(axes.ravel(), mc.items()):
        vals = [v for v in m["settling_time_s"] if v is not None]
        if vals:
            ax.hist(vals, bins=np.arange(0, max(vals) + 2 / 30, 1 / 30) - 1 / 60, color="C0", alpha=0.7,
                    label=f"Monte Carlo ({m['samples']} draws)")
        for v, lab, col in ((m["worst_case"]["settling_time_s"], "worst case", "r"),
                            (m["no_jitter"]["settling_time_s"], "no jitter", "k")):
            if v is not None:
                ax.axvline(v, color=col, ls="--", lw=1, label=lab)
        for v in (cosim or {}).get(name, []):
            if v is not None and math.isfinite(v):
                ax.axvline(v, color="C3", lw=1.5, alpha=0.6)
        ax.set_title(f"{name}: p50 {m['p50_s']}, p95 {m['p95_s']} s" if m["p50_s"] is not None else name, fontsize=8)
        ax.set_xlabel("settling time (s)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
    fig.suptitle(title + (" (red lines: co-simulated seeds)" if cosim else ""), fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def plot_design_search(panels: dict, path, title: str = "Design search: predicted vs co-simulated"):
    """``panels``: objective -> {label: {"predicted": (t_s, x_px), "cosim": (t_s, x_px)}}. Per objective the
    predicted steps (left) and the co-simulated ones (right), side by side. PNG, atomically."""
    n = len(panels)
    fig, axes = subplots(n, 2, figsize=(9, 2.6 * n), squeeze=False)
    for r, (name, curves) in enumerate(panels.items()):
        for i, (label, c) in enumerate(curves.items()):
            for col, key in ((0, "predicted"), (1, "cosim")):
                if c.get(key) is not None:
                    t, y = c[key]
                    axes[r, col].step(t, y, where="post", color=f"C{i}", lw=1.4, label=label)
        for col, what in ((0, "predicted (linear model)"), (1, "co-simulated (seed of the scenario)")):
            ax = axes[r, col]
            ax.set_title(f"{name}: {what}", fontsize=8)
            ax.set_xlabel("time (s)", fontsize=8)
            ax.set_ylabel("displacement (px)", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
