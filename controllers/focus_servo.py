"""The focus servo: a loop closed on the focus measure through the stage's Z axis.

The image Jacobian has no v_z column (motion along the optical axis does not move
a feature, eqs. 5-6), so the depth degree of freedom of section 5.3 must be
servoed on focus instead. The law here is Nayar & Nakagawa's search for the peak
of the focus curve F(z), run one vision frame at a time:

1. **climb** -- each frame the law receives the focus measure F of the feature's
   window and the encoder z at which that frame was taken (a *sample*). It
   commands the next probe one ``step_m`` further in the current direction
   (``first_direction`` at the start) as long as the newest sample is the best
   so far. When a probe is worse than the best sample and the best sample has
   no sample on its other side yet, the direction reverses and the untested
   side of the best sample is probed. A sample is taken only when the encoder
   is within ``settle_tol_m`` of the probe target (else the frame waits).
2. **move** -- once the best sample has a worse sample on *both* sides (the peak
   is bracketed), the peak is estimated from these three samples by Gaussian
   interpolation, :func:`gaussian_peak_z` (the vertex of the parabola through
   ``(z, ln F)``: exact when F(z) is Gaussian), clamped to the bracket, and
   commanded.
3. **hold** -- when the encoder is within ``settle_tol_m`` of the fitted peak the
   law holds it (no re-search; a feature that leaves focus later is not
   followed).

If ``max_probes`` samples do not bracket a peak, or the best sample ties with a
neighbour (a flat curve: no texture), the law goes to the best sample and holds
it, in phase ``"failed"``.

The Z command is a **position target** (metres), meant for the stage's
trapezoidal position move; the law has no I/O and no knowledge of the true z.

Step metrics of the focus loop, from the true defocus ``dz(t) = z_true(t) -
z_focus`` (:func:`focus_step_metrics`): settling time (from then on
``|dz| <= band``), overshoot (the largest excursion past focus, on the side
opposite the start) and the final ``|dz|``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from microservo.errors import InputError

PHASES = ("climb", "move", "hold", "failed")


def parabola_vertex(z0, z1, z2, f0, f1, f2):
    """Abscissa of the vertex of the parabola through ``(z0, f0), (z1, f1), (z2, f2)``, ``z0 < z1 < z2``.

    ``z* = z1 - 1/2 [d0^2 (f1 - f2) - d1^2 (f1 - f0)] / [d0 (f1 - f2) - d1 (f1 - f0)]`` with
    ``d0 = z1 - z0``, ``d1 = z1 - z2`` (any spacing); ``z1`` where the denominator is not
    positive (no maximum, or a flat top), clamped to ``[z0, z2]``. Elementwise on arrays;
    a float for scalars. On the logarithms of a focus curve this is the Gaussian fit of
    Nayar & Nakagawa.
    """
    z0, z1, z2, f0, f1, f2 = (np.asarray(v, dtype=float) for v in (z0, z1, z2, f0, f1, f2))
    d0, d1 = z1 - z0, z1 - z2
    a, b = f1 - f2, f1 - f0
    num = d0 * d0 * a - d1 * d1 * b
    den = d0 * a - d1 * b
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = z1 - 0.5 * num / den
    out = np.clip(np.where(den > 0, zs, z1), z0, z2)
    return float(out) if out.ndim == 0 else out


def gaussian_peak_z(z_m, f) -> float:
    """Peak of a focus curve from three samples by Gaussian interpolation (Nayar & Nakagawa).

    Fits ``F(z) = F_p exp(-(z - z*)^2 / (2 s^2))`` through three samples: the vertex
    of the parabola through ``(z_i, ln F_i)`` (:func:`_vertex`, any spacing),
    clamped to the samples' range. Falls back to the parabola through ``(z_i, F_i)``
    when a measure is not positive (ln undefined).

    Parameters
    ----------
    z_m : sequence of 3 floats
        Stage z of the samples, metres, in any order (distinct).
    f : sequence of 3 floats
        Focus measure of each sample (any unit; only ratios matter for the Gaussian).

    Returns
    -------
    float
        z* in metres.

    Examples
    --------
    >>> z = [0.0, 8.6e-6, 17.2e-6]
    >>> f = [math.exp(-(v - 10e-6) ** 2 / (2 * (6e-6) ** 2)) for v in z]
    >>> round(gaussian_peak_z(z, f) * 1e6, 9)
    10.0
    """
    z = np.asarray(z_m, dtype=float).ravel()
    v = np.asarray(f, dtype=float).ravel()
    if z.size != 3 or v.size != 3:
        raise InputError(f"gaussian_peak_z: got {z.size} z and {v.size} measures; exactly 3 samples are needed")
    if not (np.isfinite(z).all() and np.isfinite(v).all()):
        raise InputError(f"gaussian_peak_z: samples z={z.tolist()}, F={v.tolist()} must be finite")
    order = np.argsort(z)
    z, v = z[order], v[order]
    if not (z[0] < z[1] < z[2]):
        raise InputError(f"gaussian_peak_z: z = {z.tolist()} m must be three distinct positions")
    if (v > 0).all():
        v = np.log(v)
    return parabola_vertex(*z.tolist(), *v.tolist())


class HillClimbFocus:
    """Hill-climb then 3-point Gaussian peak fit on the focus measure (module docstring).

    Parameters
    ----------
    step_m : float
        Probe step along Z, metres (> 0; the objective's depth of field Δ, eq. 19,
        is the natural choice: the focus curve is a few Δ wide).
    first_direction : {+1, -1}
        Direction of the first probe (+1: stage z increasing).
    settle_tol_m : float, optional
        A frame counts as a sample only when ``|z_encoder - z_target| <= settle_tol_m``;
        also the arrival tolerance at the fitted peak. Default ``step_m / 10``.
    max_probes : int
        Samples allowed before giving up (phase ``"failed"``: hold the best sample).
    max_wait_frames : int
        Frames a probe may wait for the stage before its frame is taken as the sample anyway.

    Notes
    -----
    :meth:`update` is called once per vision frame with that frame's focus measure
    and encoder z, and returns the Z position target for the next period. The
    attributes ``phase``, ``samples`` (list of ``(z_m, F)``), ``z_peak_m`` (the fitted
    peak, None before) record what it did.
    """

    def __init__(self, step_m: float, *, first_direction: int = 1, settle_tol_m: float | None = None,
                 max_probes: int = 30, max_wait_frames: int = 10):
        if not (isinstance(step_m, (int, float, np.floating)) and math.isfinite(step_m) and step_m > 0):
            raise InputError(f"step_m = {step_m!r}: the probe step must be a finite length > 0 m")
        if first_direction not in (1, -1):
            raise InputError(f"first_direction = {first_direction!r}: must be +1 or -1")
        tol = step_m / 10.0 if settle_tol_m is None else settle_tol_m
        if not (math.isfinite(tol) and tol > 0):
            raise InputError(f"settle_tol_m = {settle_tol_m!r}: must be a finite length > 0 m")
        if isinstance(max_probes, bool) or int(max_probes) != max_probes or max_probes < 3:
            raise InputError(f"max_probes = {max_probes!r}: must be an integer >= 3 (a peak needs 3 samples)")
        if isinstance(max_wait_frames, bool) or int(max_wait_frames) != max_wait_frames or max_wait_frames < 0:
            raise InputError(f"max_wait_frames = {max_wait_frames!r}: must be an integer >= 0")
        self.step_m = float(step_m)
        self.direction = int(first_direction)
        self.settle_tol_m = float(tol)
        self.max_probes = int(max_probes)
        self.max_wait_frames = int(max_wait_frames)
        self.phase = "climb"
        self.samples: list[tuple[float, float]] = []
        self.z_target_m: float | None = None
        self.z_peak_m: float | None = None
        self._waited = 0

    def _best(self) -> int:
        return int(np.argmax([f for _, f in self.samples]))

    def _bracket(self, i: int):
        """Nearest samples below and above sample ``i`` in z (None where there is none)."""
        zb = self.samples[i][0]
        below = [(z, f) for z, f in self.samples if z < zb]
        above = [(z, f) for z, f in self.samples if z > zb]
        return (max(below) if below else None), (min(above) if above else None)

    def update(self, measure: float, z_encoder_m: float) -> float:
        """One frame: the focus measure of the feature's window and the encoder z of
        that frame in; the Z position target (metres) for the next period out."""
        if not math.isfinite(measure) or measure < 0:
            raise InputError(f"measure = {measure!r}: a focus measure must be a finite number >= 0")
        if not math.isfinite(z_encoder_m):
            raise InputError(f"z_encoder_m = {z_encoder_m!r}: must be a finite position in metres")
        z = float(z_encoder_m)
        if self.z_target_m is None:  # first frame: where the stage is
            self.z_target_m = z
        arrived = abs(z - self.z_target_m) <= self.settle_tol_m
        if self.phase in ("move", "hold", "failed"):
            if self.phase == "move" and arrived:
                self.phase = "hold"
            return self.z_target_m
        # climb
        if not arrived and self._waited < self.max_wait_frames:
            self._waited += 1
            return self.z_target_m
        self._waited = 0
        self.samples.append((z, float(measure)))
        i = self._best()
        if i == len(self.samples) - 1:  # the newest is the best: keep climbing
            target = z + self.direction * self.step_m
        else:
            lo, hi = self._bracket(i)
            zb, fb = self.samples[i]
            if lo is not None and hi is not None and lo[1] < fb and hi[1] < fb:
                self.z_peak_m = gaussian_peak_z([lo[0], zb, hi[0]], [lo[1], fb, hi[1]])
                self.phase = "move"
                self.z_target_m = self.z_peak_m
                return self.z_target_m
            if hi is not None and lo is not None:  # both sides sampled but a tie: no peak to fit
                self.phase = "failed"
                self.z_target_m = zb
                return self.z_target_m
            # worse than the best with the best's other side untested: reverse
            self.direction = 1 if hi is None else -1
            target = zb + self.direction * self.step_m
        if len(self.samples) >= self.max_probes:
            self.phase = "failed"
            target = self.samples[self._best()][0]
        self.z_target_m = target
        return self.z_target_m


@dataclass(frozen=True)
class FocusStepMetrics:
    """Step metrics of the focus loop (SI): see :func:`focus_step_metrics`."""

    settling_time_s: float | None   # None: not within the band at the end of the record
    overshoot_m: float              # >= 0
    overshoot_pct: float | None     # of |dz(0)|; None when dz(0) = 0
    final_abs_dz_m: float
    max_abs_dz_m: float
    band_m: float


def focus_step_metrics(t_s, dz_true_m, band_m: float) -> FocusStepMetrics:
    """Settling time, overshoot and final error of a focus step from the TRUE defocus.

    Parameters
    ----------
    t_s : array (N,)
        Sample times, s, increasing.
    dz_true_m : array (N,)
        ``z_true - z_focus`` at those times, metres (the start defocus at ``t_s[0]``).
    band_m : float
        Settling band, metres (> 0): settled from the first sample after which
        ``|dz| <= band_m`` holds to the end of the record.

    Returns
    -------
    FocusStepMetrics
        ``settling_time_s`` = that sample's time minus ``t_s[0]`` (0 when the whole
        record is inside; None when the last sample is outside);
        ``overshoot_m = max(0, max_t(-sign(dz0) dz(t)))``, the farthest excursion past
        focus, and ``overshoot_pct`` = 100 overshoot / |dz0|; ``final_abs_dz_m = |dz(t_N)|``.

    Examples
    --------
    >>> m = focus_step_metrics([0, 1, 2, 3], [10e-6, -3e-6, 1e-6, 0.5e-6], 2e-6)
    >>> m.settling_time_s, round(m.overshoot_pct, 6)
    (2.0, 30.0)
    """
    t = np.asarray(t_s, dtype=float).ravel()
    dz = np.asarray(dz_true_m, dtype=float).ravel()
    if t.size != dz.size or t.size == 0:
        raise InputError(f"t_s ({t.size} samples) and dz_true_m ({dz.size}) must be non-empty and of one length")
    if not (math.isfinite(band_m) and band_m > 0):
        raise InputError(f"band_m = {band_m!r}: the settling band must be a finite length > 0 m")
    outside = np.abs(dz) > band_m
    if not outside.any():
        settle = 0.0
    elif outside[-1]:
        settle = None
    else:
        last_out = int(np.flatnonzero(outside)[-1])
        settle = float(t[last_out + 1] - t[0])
    d0 = float(dz[0])
    over = float(max(0.0, np.max(-np.sign(d0) * dz))) if d0 != 0 else float(np.max(np.abs(dz)))
    pct = 100.0 * over / abs(d0) if d0 != 0 else None
    return FocusStepMetrics(settle, over, pct, float(abs(dz[-1])), float(np.max(np.abs(dz))), float(band_m))
