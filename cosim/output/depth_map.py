"""What a depth map leaves on disk: depth_um.npy, depth_sigma_um.npy, depth.png and summary.json (µm at this edge)."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from microservo.cosim.output.files import atomic_write_bytes, write_json
from microservo.cosim.output.plots import plot_depth_map, plot_depth_map_with_uncertainty
from microservo.cosim.vision.depth import CONFIDENCE_LEVELS, DepthMap


def _finite_or_none(v):
    return float(v) if v is not None and np.isfinite(v) else None


def _noise_summary(dm: DepthMap, truth_m=None) -> dict:
    """The noise rule's part of summary.json: its threshold, noise model, the kept pixels' expected error
    and the coverage-versus-error curve (with the measured error per threshold when ``truth_m`` is given)."""
    if dm.noise is None:
        return {"reliability": "contrast: peak / median >= min_contrast"}
    sig = dm.sigma_m[dm.reliable]
    curve = []
    for row in dm.coverage_curve(sorted({*CONFIDENCE_LEVELS, dm.min_confidence})):
        out = {"min_confidence": row["min_confidence"], "coverage": row["coverage"],
               "expected_rms_um": _finite_or_none(row["expected_rms_m"] * 1e6),
               "mean_sigma_um": _finite_or_none(row["mean_sigma_m"] * 1e6)}
        if truth_m is not None:
            keep = np.isfinite(dm.depth_all_m) & (dm.confidence >= row["min_confidence"])
            e = (dm.depth_all_m - truth_m)[keep]
            out["rms_error_um"] = float(np.sqrt(np.mean(e * e)) * 1e6) if e.size else None
        curve.append(out)
    n = dm.noise
    return {
        "reliability": "noise: the peak stands min_confidence standard deviations of the stack's own noise above "
                       "the curve's lowest point on each side, inside the stack, with no second peak",
        "min_confidence": dm.min_confidence,
        "noise_model": {"image_sigma_grey": n.image_sigma_grey, "var_floor": n.var_floor,
                        "var_slope": n.var_slope, "meaning": "var(F) = var_floor + var_slope F (measure units^2)"},
        "expected_error_um": {"mean_sigma": _finite_or_none(float(np.mean(sig)) * 1e6) if sig.size else None,
                              "rms_sigma": _finite_or_none(float(np.sqrt(np.mean(sig * sig))) * 1e6)
                              if sig.size else None,
                              "median_sigma": _finite_or_none(float(np.median(sig)) * 1e6) if sig.size else None},
        "coverage_curve": curve,
    }


def depth_summary(dm: DepthMap, *, method: str, window_px: int, step_m: float | None = None,
                  seed: int | None = None, extra: dict | None = None, truth_m=None) -> dict:
    """The summary.json record of a depth map (µm at this edge; z relative to the first frame). With
    ``truth_m`` (the stage z of best focus per pixel, metres) the coverage curve carries the measured
    error too."""
    rel_um = (dm.depth_m - dm.z_m[0]) * 1e6
    vals = rel_um[dm.reliable]
    steps = np.diff(dm.z_m)

    def stat(fn):
        return float(fn(vals)) if vals.size else None

    out = {
        "seed": seed,
        "method": method,
        "interpolation": dm.interpolation,
        "window_px": int(window_px),
        "n_frames": int(dm.z_m.size),
        "image_size_px": [int(dm.depth_m.shape[1]), int(dm.depth_m.shape[0])],
        "step_um": float(step_m * 1e6) if step_m is not None else float(np.median(steps) * 1e6),
        "z_first_frame_um": float(dm.z_m[0] * 1e6),
        "z_range_um": float((dm.z_m[-1] - dm.z_m[0]) * 1e6),
        "coverage": dm.coverage,
        "min_contrast": dm.min_contrast,
        "n_reliable_px": int(dm.reliable.sum()),
        "gaussian_fallback_px": int(dm.fallback_count),
        "depth_um": {
            "min": stat(np.min), "max": stat(np.max), "mean": stat(np.mean), "median": stat(np.median),
            "std": stat(np.std),
            "p05": stat(lambda v: np.percentile(v, 5)), "p95": stat(lambda v: np.percentile(v, 95)),
        },
        "contrast_median": float(np.median(dm.contrast[np.isfinite(dm.contrast)]))
        if np.isfinite(dm.contrast).any() else None,
        **_noise_summary(dm, truth_m),
        "depth_meaning": "stage z (um) of best focus relative to the first frame; "
                         "surface height h = focus_z - z (NaN: masked)",
    }
    if extra:
        out.update(extra)
    return out


def write_depth_outputs(dm: DepthMap, out_dir, *, method: str, window_px: int, step_m: float | None = None,
                        seed: int | None = None, extra: dict | None = None, title: str | None = None,
                        truth_m=None) -> dict:
    """Write ``depth_um.npy``, ``depth_sigma_um.npy`` (with a noise model), ``depth.png`` and
    ``summary.json`` into ``out_dir`` atomically.

    ``depth_um.npy`` is float64 (H, W): the stage z in µm of best focus relative to the
    first frame, NaN where masked; ``depth_sigma_um.npy`` the expected error of each kept
    pixel (µm, NaN where masked). ``truth_m``: see :func:`depth_summary`. Returns the
    summary dict (also written) with the paths added under ``"files"``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rel_um = (dm.depth_m - dm.z_m[0]) * 1e6
    summary = depth_summary(dm, method=method, window_px=window_px, step_m=step_m, seed=seed, extra=extra,
                            truth_m=truth_m)

    buf = io.BytesIO()
    np.save(buf, rel_um.astype(np.float64))
    atomic_write_bytes(out / "depth_um.npy", buf.getvalue())
    files = {"depth_um": "depth_um.npy", "png": "depth.png", "summary": "summary.json"}
    if dm.sigma_m is not None:
        sigma_um = dm.sigma_m * 1e6
        buf = io.BytesIO()
        np.save(buf, sigma_um.astype(np.float64))
        atomic_write_bytes(out / "depth_sigma_um.npy", buf.getvalue())
        files["depth_sigma_um"] = "depth_sigma_um.npy"
        plot_depth_map_with_uncertainty(rel_um, sigma_um, summary, out / "depth.png", title)
    else:
        plot_depth_map(rel_um, summary, out / "depth.png", title)
    summary = dict(summary, files=files)
    write_json(out / "summary.json", summary)
    return summary
