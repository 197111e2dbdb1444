"""Tube comparison of a recorded curve with a reference curve (the csv-compare idea).

A measured curve ``(t, y)`` passes when every sample lies inside the reference's tube: at time ``t_i``
the band from the least to the greatest reference value over ``[t_i - time_s, t_i + time_s]`` (the
reference linearly interpolated at the window's ends, its samples inside it), widened by ``value`` on
both sides. ``time_s = 0`` compares at the same instants (the vision loop's frames are the same grid run
after run); a time tolerance admits an event moved in time, a value tolerance noise and rounding.
Samples of the measured curve outside the reference's time span are outside the tube. NaN on both
sides at a sample agrees; NaN on one side does not.

Pure functions; units are the signal's own (px, µm, mm/s).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["TubeResult", "tube_bounds", "tube_check"]


@dataclass(frozen=True)
class TubeResult:
    """The outcome of :func:`tube_check`.

    ``ok``; the number of samples outside; the first of them: its time (s), its value, the band there
    and by how much it left it (in the signal's unit); and the largest excess over the whole curve."""

    ok: bool
    samples: int
    outside: int
    first_t_s: float | None = None
    first_value: float | None = None
    first_lower: float | None = None
    first_upper: float | None = None
    first_excess: float | None = None
    worst_excess: float = 0.0

    def describe(self, signal: str) -> str:
        """One sentence: where ``signal`` left the tube and by how much, or that it stayed inside."""
        if self.ok:
            return f"{signal}: all {self.samples} samples inside the tube"
        return (f"{signal} left the tube at t = {self.first_t_s:.4f} s: {_fmt(self.first_value)} outside "
                f"[{_fmt(self.first_lower)}, {_fmt(self.first_upper)}] by {_fmt(self.first_excess)} "
                f"({self.outside} of {self.samples} samples outside; largest excess {_fmt(self.worst_excess)})")


def _fmt(v) -> str:
    return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.6g}"


def tube_bounds(t_ref, y_ref, t, value: float, time_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The tube's lower and upper bounds at the times ``t`` (module docstring): NaN where ``t`` is outside
    the reference's span (by more than ``time_s``) or the reference is NaN in the window."""
    tr, yr, tt = (np.asarray(a, dtype=float) for a in (t_ref, y_ref, t))
    lo, hi = np.full(len(tt), np.nan), np.full(len(tt), np.nan)
    if len(tr) == 0:
        return lo, hi
    for i, ti in enumerate(tt.tolist()):
        a, b = max(ti - time_s, tr[0]), min(ti + time_s, tr[-1])
        if a > b + 1e-12 * max(1.0, abs(ti)):
            continue
        inside = yr[(tr >= a) & (tr <= b)]
        ends = np.interp([a, b], tr, yr)
        vals = np.concatenate([inside, ends])
        if np.isnan(vals).any():
            continue
        lo[i], hi[i] = vals.min() - value, vals.max() + value
    return lo, hi


def tube_check(t_ref, y_ref, t, y, value: float, time_s: float = 0.0) -> TubeResult:
    """Whether the curve ``(t, y)`` stays in the tube of ``(t_ref, y_ref)`` widened by ``value`` (the signal's
    unit) and ``time_s`` (s): :class:`TubeResult`."""
    if not (value >= 0 and math.isfinite(value)) or not (time_s >= 0 and math.isfinite(time_s)):
        raise ValueError(f"tube tolerances value={value!r}, time_s={time_s!r}: finite numbers >= 0 are required")
    tt, yy = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    yr = np.asarray(y_ref, dtype=float)
    lo, hi = tube_bounds(t_ref, yr, tt, value, time_s)
    tr = np.asarray(t_ref, dtype=float)
    both_nan = np.isnan(yy) & np.array([bool(np.isnan(np.interp(ti, tr, yr))) if len(tr) else False
                                        for ti in tt.tolist()], dtype=bool)
    with np.errstate(invalid="ignore"):
        excess = np.maximum(lo - yy, yy - hi)
    bad = ~both_nan & ~(excess <= 0)  # NaN bounds or a NaN value: outside
    excess = np.where(np.isnan(excess), np.inf, excess)
    excess[both_nan] = 0.0
    n_bad = int(bad.sum())
    if not n_bad:
        return TubeResult(True, len(tt), 0, worst_excess=float(max(0.0, excess.max(initial=0.0))))
    i = int(np.argmax(bad))
    return TubeResult(False, len(tt), n_bad, float(tt[i]), float(yy[i]), float(lo[i]), float(hi[i]),
                      float(excess[i]), float(excess[bad].max()))
