"""Tracking a recorded frame sequence: the features given in frame 0 followed through every later frame."""
from __future__ import annotations


def track_sequence(frames, points, tracker):
    """Track ``points`` (px, frame 0) through ``frames``; returns a list of row tuples."""
    rows = []
    for j, p in enumerate(points):
        rows.append((0, j, float(p[0]), float(p[1]), 0.0, 0))
    for k, frame in enumerate(frames[1:], start=1):
        res = tracker.track(frame)
        for j in range(len(points)):
            rows.append((k, j, float(res.positions[j, 0]), float(res.positions[j, 1]),
                         float(res.residuals[j]), int(res.lost[j])))
    return rows


#: The lamp is taken as changed past these: the gain of a frame's grey levels against frame 0's (relative), and
#: their offset (a fraction of the full scale).
LAMP_GAIN_TOLERANCE = 0.02
LAMP_OFFSET_TOLERANCE = 0.01


def lamp_change(frames, full_scale_grey: float = 255.0) -> tuple[int, float, float] | None:
    """The first frame lit differently from frame 0: ``(index, gain, offset)`` of the fit ``f_k ~ gain f_0 +
    offset`` by the frames' means and standard deviations (grey levels), or None when every frame is within
    :data:`LAMP_GAIN_TOLERANCE` of gain 1 and :data:`LAMP_OFFSET_TOLERANCE` of the full scale of its mean.

    A moving texture keeps its mean and spread; a lamp that drifts or flickers scales and shifts them, and
    biases an SSD match (the zero-mean normalised match is blind to both)."""
    import numpy as np

    if len(frames) < 2:
        return None
    f0 = np.asarray(frames[0], dtype=np.float64)
    m0, s0 = float(f0.mean()), float(f0.std())
    for k, f in enumerate(frames[1:], start=1):
        fk = np.asarray(f, dtype=np.float64)
        mk, sk = float(fk.mean()), float(fk.std())
        gain = sk / s0 if s0 > 0 else 1.0
        offset = mk - gain * m0
        if abs(gain - 1.0) > LAMP_GAIN_TOLERANCE or abs(mk - m0) > LAMP_OFFSET_TOLERANCE * full_scale_grey:
            return k, gain, offset
    return None
