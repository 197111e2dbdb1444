"""The controller's image map estimated while it servos (uncalibrated visual servoing): Broyden's update.

The map ``A`` (2 x 2, px per m) takes a displacement of the stage's x and y axes to the image displacement
of the features (their mean: a translation moves every feature alike, eqs. 13-14's translation columns).
After each frame, with the stage's measured displacement ``ds`` (its encoders, m) and the features' measured
image displacement ``dx`` (px) over the frame,

    A <- A + (dx - A ds) ds^T / (ds^T ds)                   (Broyden's rank-one update)

which makes ``A ds = dx`` exactly and leaves ``A`` unchanged across ``ds`` (Hosoda & Asada 1994;
Jägersand 1997; Piepmeier et al. 2004). A move too small to tell from tracking noise (under
``min_move_px`` in the image) leaves ``A`` as it is.

What it guarantees: after moves along two independent directions the map is exact for a rigid,
linear camera-stage relation (any rotation, mirroring or scale), so the loop then behaves as with a
calibrated map. What it does not: the first frames' commands come from the starting map, so a badly
wrong start (a mirrored or reversed camera) moves the features the wrong way before the estimate has
seen a move, and the linear analysis of the loop assumes the converged map.
"""
from __future__ import annotations

import numpy as np

__all__ = ["MIN_MOVE_PX", "OnlineMap", "broyden_update"]

#: The least image displacement of a frame that updates the map (px): below it, tracking noise dominates.
MIN_MOVE_PX = 0.5


def broyden_update(A: np.ndarray, ds_m: np.ndarray, dx_px: np.ndarray, min_move_px: float = MIN_MOVE_PX) -> np.ndarray:
    """Broyden's rank-one update of the map ``A`` (2, 2) px/m from one move (module docstring); ``A`` itself
    when the move (measured in the image) is under ``min_move_px`` or the stage did not move."""
    ds = np.asarray(ds_m, dtype=float)
    dx = np.asarray(dx_px, dtype=float)
    n = float(ds @ ds)
    if n <= 0.0 or not np.isfinite(n) or not np.all(np.isfinite(dx)) or float(np.hypot(*dx)) < min_move_px:
        return A
    return A + np.outer(dx - A @ ds, ds) / n


class OnlineMap:
    """The estimated map and what the next update needs: the last encoder position and feature mean."""

    def __init__(self, A0: np.ndarray, min_move_px: float = MIN_MOVE_PX):
        self.A = np.array(A0, dtype=float).reshape(2, 2)
        self.min_move_px = float(min_move_px)
        self._last = None
        self.updates = 0

    def observe(self, features_px: np.ndarray, encoders_xy_m) -> None:
        """The frame's measured features (M, 2) and the stage's encoder x, y (m): update from the last frame."""
        mean = np.asarray(features_px, dtype=float).mean(axis=0)
        enc = np.asarray(encoders_xy_m, dtype=float)[:2]
        if self._last is not None:
            before = self.A
            self.A = broyden_update(self.A, enc - self._last[1], mean - self._last[0], self.min_move_px)
            self.updates += self.A is not before
        self._last = (mean, enc)

    def jacobian(self, n_features: int) -> np.ndarray:
        """(2M, 2) the image Jacobian of ``n_features`` features for the x, y dofs: ``A`` for each."""
        return np.tile(self.A, (n_features, 1))
