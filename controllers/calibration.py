"""The image-to-stage map fitted from known stage moves, and what it says about the camera's mounting.

A translation of the stage by Δ (m, one entry per axis) moves every feature by the same
image displacement (eqs. 5, 6 with the camera's mounting), ``d = A Δ`` with ``A`` (2 × n)
in px/m. :func:`fit_image_map` finds ``A`` by least squares over K moves and M features;
:func:`describe` says it in a user's terms relative to the optics' model map; and
:func:`calibrated_jacobian` is the controller's Jacobian built from it.
"""
from __future__ import annotations

import math

import numpy as np

from microservo.errors import InputError


def fit_image_map(stage_moves_m, image_moves_px) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares ``A`` of ``d_ki = A Δ_k`` (all features alike).

    ``stage_moves_m`` (K, n): stage displacement of each move from the start, m;
    ``image_moves_px`` (K, M, 2): each feature's image displacement, px. Returns ``A``
    (2, n) px/m and the residuals (K M, 2) px.
    """
    E = np.asarray(stage_moves_m, dtype=float)
    D = np.asarray(image_moves_px, dtype=float)
    m = D.shape[1]
    rows = np.repeat(E, m, axis=0)
    targets = D.reshape(-1, 2)
    sol, *_ = np.linalg.lstsq(rows, targets, rcond=None)
    return sol.T, targets - rows @ sol


def describe(matrix_px_per_m, model_px_per_m) -> dict:
    """The map relative to the optics' model map (both (2, 2), columns x, y).

    ``pixel_size_um``: object-space size of one pixel along stage x and y (1/|A_j|, µm);
    ``rotation_deg``: the angle from where the model puts the stage's +X in the image to
    where it appears, from +column towards +row (the convention of ``camera.rotation_deg``,
    :mod:`microservo.controllers.projection`); ``flipped``: the map is a
    reflection relative to the model (det(A A_model^-1) < 0); ``shear_deg``: how far the
    images of +X and +Y are from perpendicular.
    """
    A = np.asarray(matrix_px_per_m, dtype=float)
    A0 = np.asarray(model_px_per_m, dtype=float)

    def angle(v):  # image direction (column, row), from +column towards +row
        return math.atan2(v[1], v[0])

    rot = (math.degrees(angle(A[:, 0]) - angle(A0[:, 0])) + 180.0) % 360.0 - 180.0
    cos_xy = float(A[:, 0] @ A[:, 1] / (np.linalg.norm(A[:, 0]) * np.linalg.norm(A[:, 1])))
    return {"pixel_size_um": [1e6 / float(np.linalg.norm(A[:, 0])), 1e6 / float(np.linalg.norm(A[:, 1]))],
            "rotation_deg": rot, "flipped": bool(np.linalg.det(A @ np.linalg.inv(A0)) < 0),
            "shear_deg": 90.0 - math.degrees(math.acos(min(1.0, abs(cos_xy))))}


def calibrated_jacobian(matrix_px_per_m, map_dofs, n_features: int, dofs) -> np.ndarray:
    """The controller's (2M, len(dofs)) Jacobian for M features: the map's columns of ``dofs``."""
    missing = [d for d in dofs if d not in map_dofs]
    if missing:
        raise InputError(f"controller.dofs = {list(dofs)!r}: the calibration fitted {list(map_dofs)} only (not "
                         f"{missing}); calibrate those axes or use controller.jacobian = 'model'")
    A = np.asarray(matrix_px_per_m, dtype=float)
    return np.tile(A[:, [list(map_dofs).index(d) for d in dofs]], (n_features, 1))
