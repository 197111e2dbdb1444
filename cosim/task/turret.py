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

A **zoom** changes the magnification continuously instead, by an actuator of its own: a first-order lag
in log magnification, ``ln m(k+1) = ln m* + (ln m(k) - ln m*) exp(-T / tau)`` (:func:`zoom_step`), with
the numerical aperture and the camera of the objective it starts from (:func:`zoom_optics`) and neither
parcentric nor parfocal error: the image scales about its centre while the servo runs, as in the paper's
reference [6].
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np


def offsets_m(turret, objective: str) -> tuple[np.ndarray, float]:
    """``(parcentric (x, y) m, parfocal m)`` of ``objective`` in the turret section (0 where not given)."""
    pc = turret.parcentric_um.get(objective, [0.0, 0.0])
    return np.asarray(pc, dtype=float) * 1e-6, float(turret.parfocal_um.get(objective, 0.0)) * 1e-6


#: The name of the optics a zoom has reached: ``zoom:<magnification>``.
ZOOM_PREFIX = "zoom:"


def zoom_step(m: float, m_target: float, tau_s: float, T: float) -> float:
    """The zoom's magnification one period ``T`` later (module docstring); ``tau_s`` 0 reaches it at once."""
    if tau_s <= 0:
        return float(m_target)
    return float(m_target * math.exp((math.log(m) - math.log(m_target)) * math.exp(-T / tau_s)))


def zoom_optics(optics, magnification: float):
    """``optics`` at another total magnification (its NA, wavelength and camera kept; the objective's focal
    length follows from eq. 4)."""
    return dataclasses.replace(optics, name=f"{ZOOM_PREFIX}{magnification:.6g}", magnification=float(magnification),
                               objective_focal_m=float("nan"))


#: The zoom is imaged at settings this ratio apart (its actuator moves continuously; the frames between two
#: settings are imaged at the nearer one, a scale error under 1 %).
ZOOM_SETTING_RATIO = 1.02


def zoom_setting(m: float, m_start: float) -> float:
    """The imaged setting nearest the magnification ``m`` on the grid of :data:`ZOOM_SETTING_RATIO` from ``m_start``."""
    k = round(math.log(m / m_start) / math.log(ZOOM_SETTING_RATIO))
    return float(m_start * ZOOM_SETTING_RATIO ** k)
