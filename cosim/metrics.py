"""Step-response metrics of a visual-servo run, from the recorded feature error.

The response of a step of size ``S`` (px) is the progress along the step
direction, ``y(k) = 1 - e_par(k) / S``, where ``e_par`` is the mean feature
error projected on the step direction (px). Rise time, settling time and
overshoot are those of :func:`control.step_info` on those samples, so that the
co-simulation and python-control's predictions (analysis/) use one definition;
:func:`step_info` computes them with numpy alone, operation for operation as
python-control 0.10 does (a test compares the two), so that a run does not import
python-control:

* rise time: from the first sample at or above 10 % of the step to the first at or above 90 %;
* settling time: the time of the first sample from which the response stays
  within the band ``max(2 % of S, deadband)`` of the target -- the tracker
  deadband widens the 2 % band when it is larger, since inside the deadband the
  controller deliberately does not act (for the paper's 50 px step and 1 px
  deadband the two coincide);
* overshoot: percent beyond the target along the step direction.

Times are seconds from the frame at which the step is commanded.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StepMetrics:
    rise_time_s: float
    settling_time_s: float
    overshoot_pct: float
    settling_band_px: float
    final_error_px: float
    settled: bool


def feature_mean(a) -> np.ndarray:
    """Mean over the features (axis 1) of a (K, M, ...) series, ignoring lost (NaN) features; NaN where
    every feature of a frame is lost (as ``np.nanmean``, without its warning: a lost frame is a result)."""
    a = np.asarray(a, dtype=float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(a, axis=1)


def settling_band_px(step_px: float, deadband_px: float, fraction: float = 0.02) -> float:
    """Half-width of the settling band: ``max(fraction * step, deadband)`` in px."""
    return max(fraction * abs(step_px), deadband_px)


def step_info(y, t_s, settling_threshold: float) -> dict:
    """``control.step_info(y, timepts=t_s, final_output=1.0, SettlingTimeThreshold=settling_threshold)``'s
    RiseTime, SettlingTime and Overshoot (python-control 0.10's operations on a response whose final
    value is 1, NaN samples included); raises IndexError where the response never reaches 10 % or 90 %."""
    y = np.asarray(y, dtype=float)
    t = np.asarray(t_s, dtype=float)
    lower = np.nonzero(y - 0.1 >= 0)[0][0]
    upper = np.nonzero(y - 0.9 >= 0)[0][0]
    outside = np.nonzero(np.abs(y - 1) >= settling_threshold)[0]
    settled = 0 if outside.size == 0 else outside[-1] + 1
    dy_os = np.abs(y.max()) - 1.0
    return {"RiseTime": float(t[upper] - t[lower]),
            "SettlingTime": float(t[settled]) if settled < len(t) else float("nan"),
            "Overshoot": float(np.abs(100.0 * dy_os)) if dy_os > 0 else 0.0}


def step_metrics(t_s, error_px, step_vector_px, deadband_px: float = 0.0) -> StepMetrics:
    """Step metrics from a recorded error series.

    Parameters
    ----------
    t_s : (K,) sample times, the step commanded at ``t_s[0]``.
    error_px : (K, M, 2) or (K, 2) feature error x - x_D in px (measured or true).
    step_vector_px : (2,) the commanded displacement of the desired positions.
    deadband_px : tracker deadband, widens the settling band (see module doc).
    """
    t = np.asarray(t_s, dtype=float)
    e = np.asarray(error_px, dtype=float)
    if e.ndim == 3:
        e = feature_mean(e)
    step = np.asarray(step_vector_px, dtype=float)
    size = float(np.hypot(*step))
    final_error = float(np.hypot(*e[-1])) if len(e) else float("nan")
    if size == 0 or len(t) < 3:
        return StepMetrics(float("nan"), float("nan"), float("nan"), deadband_px, final_error, False)
    direction = step / size
    # error e = x - x_D; at the start x - x_D = -step, so progress y = 1 + e.d / S.
    y = 1.0 + (e @ direction) / size
    band = settling_band_px(size, deadband_px)
    inside = np.abs(y - 1.0) <= band / size
    settled = bool(inside[-1])
    try:
        info = step_info(y, t - t[0], band / size)
    except IndexError:  # no 10-90 % crossings: the response never rose
        info = {"RiseTime": float("nan"), "SettlingTime": float("nan"),
                "Overshoot": max(0.0, float(np.nanmax(y) - 1.0) * 100.0)}
    return StepMetrics(
        rise_time_s=float(info["RiseTime"]),
        settling_time_s=float(info["SettlingTime"]) if settled else float("nan"),
        overshoot_pct=float(info["Overshoot"]),
        settling_band_px=band,
        final_error_px=final_error,
        settled=settled,
    )


def repeatability(final_positions) -> float:
    """Spread of final positions over repeated runs: the largest distance between any two (same unit as input).

    Table 1's repeatability is the full width of the controller deadband (2 px), so
    the comparable figure is the diameter of the set of final positions, not a sigma.
    One run has no spread to measure: NaN (null in JSON, '-' in tables), never 0.
    """
    p = np.atleast_2d(np.asarray(final_positions, dtype=float))
    if len(p) < 2:
        return float("nan")
    d = p[:, None, :] - p[None, :, :]
    return float(np.sqrt((d ** 2).sum(-1)).max())
