"""Where the tracker looks next: the controller's map of the commanded move, corrected by the motion measured.

The master predicts each feature at ``x(k) + C J Δs`` (px): ``J Δs`` is the image motion the controller's map
expects from the displacement commanded over the period, and ``C`` (2 x 2, image to image) is what the frames so
far showed of that map's error. After each frame, the features' mean measured motion ``m`` against the mean
expected ``p = J Δs`` updates ``C`` by Broyden's rank-one step (:func:`microservo.controllers.online_map.
broyden_update`, here from image motion to image motion), only when the prediction missed by more than the
tracker's search radius (``miss_px``: a miss the stage's own lag does not make; a stage accelerating into a
step lags its command by a few pixels, which the search absorbs) and the expected move was at least that
long. A map that is right, or wrong by less than that, never moves ``C`` from the identity, so those runs
predict exactly as the map alone does; a camera turned against the stage is learned from its first move.
"""
from __future__ import annotations

import math

import numpy as np

from microservo.controllers.online_map import broyden_update

__all__ = ["MISS_PX", "MotionPredictor"]

#: The default least miss (px) that updates the correction: the tracker's default search radius.
MISS_PX = 8.0


class MotionPredictor:
    """The correction ``C`` and the last frame's expected motion (module docstring)."""

    def __init__(self, miss_px: float = MISS_PX):
        self.miss_px = float(miss_px)
        self.C = np.eye(2)
        self.identity = True
        self._last = None  # (positions, expected motion) of the previous frame
        self.updates = 0

    def predict(self, positions: np.ndarray, expected_px: np.ndarray) -> np.ndarray:
        """The features' next positions (M, 2) px from this frame's ``positions`` and the image motion the
        controller's map expects of the commanded move (``expected_px``, (M, 2) px)."""
        self._last = (positions, expected_px)
        if self.identity:
            return positions + expected_px
        return positions + expected_px @ self.C.T

    def observe(self, positions: np.ndarray, lost: np.ndarray) -> None:
        """This frame's measured positions (M, 2) and lost flags: update ``C`` from the last prediction's miss.

        Runs every frame: the features' means in plain floats (a handful of features), numpy only to update."""
        if self._last is None:
            return
        before, expected = self._last
        keep = [not v for v in np.asarray(lost, dtype=bool).tolist()]
        n = sum(keep)
        if not n:
            return
        mx = my = wx = wy = 0.0
        for k, (p, b, e) in enumerate(zip(positions.tolist(), before.tolist(), expected.tolist())):
            if keep[k]:
                mx += p[0] - b[0]
                my += p[1] - b[1]
                wx += e[0]
                wy += e[1]
        moved, want = (mx / n, my / n), (wx / n, wy / n)
        (c00, c01), (c10, c11) = self.C.tolist()
        miss = (moved[0] - (c00 * want[0] + c01 * want[1]), moved[1] - (c10 * want[0] + c11 * want[1]))
        if math.hypot(*miss) <= self.miss_px or math.hypot(*want) < self.miss_px:
            return
        # Broyden from expected to measured image motion (the same update as the online map's, in px/px)
        self.C = broyden_update(self.C, np.array(want), np.array(moved), min_move_px=0.0)
        self.identity = False
        self.updates += 1
