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
