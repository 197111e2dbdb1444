"""What a depth map leaves on disk: depth_um.npy, depth.png and summary.json (µm at this edge)."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from microservo.cosim.output.files import atomic_write_bytes, write_json
from microservo.cosim.output.plots import plot_depth_map
from microservo.cosim.vision.depth import DepthMap


def depth_summary(dm: DepthMap, *, method: str, window_px: int, step_m: float | None = None,
                  seed: int | None = None, extra: dict | None = None) -> dict:
    """The summary.json record of a depth map (µm at this edge; z relative to the first frame)."""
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
        "depth_meaning": "stage z (um) of best focus relative to the first frame; "
                         "surface height h = focus_z - z (NaN: masked)",
    }
    if extra:
        out.update(extra)
    return out


def write_depth_outputs(dm: DepthMap, out_dir, *, method: str, window_px: int, step_m: float | None = None,
                        seed: int | None = None, extra: dict | None = None, title: str | None = None) -> dict:
    """Write ``depth_um.npy``, ``depth.png`` and ``summary.json`` into ``out_dir`` atomically.

    ``depth_um.npy`` is float64 (H, W): the stage z in µm of best focus relative to the
    first frame, NaN where masked. Returns the summary dict (also written) with the
    paths added under ``"files"``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rel_um = (dm.depth_m - dm.z_m[0]) * 1e6
    summary = depth_summary(dm, method=method, window_px=window_px, step_m=step_m, seed=seed, extra=extra)

    buf = io.BytesIO()
    np.save(buf, rel_um.astype(np.float64))
    atomic_write_bytes(out / "depth_um.npy", buf.getvalue())
    plot_depth_map(rel_um, summary, out / "depth.png", title)
    summary = dict(summary, files={"depth_um": "depth_um.npy", "png": "depth.png", "summary": "summary.json"})
    write_json(out / "summary.json", summary)
    return summary
