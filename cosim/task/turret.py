"""The objective turret: what an objective change does to the image and to focus.

Changing from objective ``a`` to ``b`` takes ``turret.change_s`` seconds (no frames meanwhile) and
leaves the microscope with ``b``'s errors against the turret's reference:

- **parcentric offset** ``c_b`` (x, y): the optical axis moves by it in the object plane, so every
  feature moves in the image by ``-J c_b`` (J in px/m, eqs. 5-6) besides the magnification's scaling
  about the image centre;
- **parfocal offset** ``f_b``: the plane in focus moves by it along Z, so a body that was in focus
  is defocused by ``f_b`` (eq. 19's blur) until a focus phase finds it again.

The controller's knowledge of these is ``turret.offsets_known``: with it the predicted positions of
the features after a change include the offsets; without it they are the scaling alone.
"""
from __future__ import annotations

import numpy as np

from microservo.controllers.projection import image_centre_px


def offsets_m(turret, objective: str) -> tuple[np.ndarray, float]:
    """``(parcentric (x, y) m, parfocal m)`` of ``objective`` in the turret section (0 where not given)."""
    pc = turret.parcentric_um.get(objective, [0.0, 0.0])
    return np.asarray(pc, dtype=float) * 1e-6, float(turret.parfocal_um.get(objective, 0.0)) * 1e-6


def predicted_after_change(points_px, image_size, ratio: float, shift_px) -> np.ndarray:
    """Where features at ``points_px`` (N, 2) are expected after a change of magnification by ``ratio``
    (new / old) about the image centre, moved by ``shift_px`` (2,) (the known parcentric difference)."""
    c = np.array(image_centre_px(image_size))
    return c + ratio * (np.asarray(points_px, float) - c) + np.asarray(shift_px, float)
