"""Rigid-body reduction of one stage axis and the pole-placement PID tuning of its defaults.

The FMU's default gains (``modelDescription.xml``) are produced by these functions
(``fmus/gen_model_description.py`` calls them), so the tuning method is code, not prose.
SI units: metres (radians for theta), seconds, amperes, kilograms (kg m^2).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from scipy.optimize import brentq


@dataclass(frozen=True)
class RigidAxis:
    """One axis reduced to a rigid body at the load coordinate.

    Attributes
    ----------
    mass_eq : float
        Equivalent inertia at the load, ``M = m + J_rotor / r**2`` (kg, or kg m^2 for theta).
    force_per_amp : float
        ``k_f = K_t / r`` (N/A, or N m/A for theta).
    viscous_eq : float
        ``b = b_slide + b_motor / r**2`` (N s/m, or N m s/rad).
    r : float
        Load displacement per motor radian: ``pitch / (2 pi)`` (m/rad) or ``1 / gear`` (rad/rad).
    """

    mass_eq: float
    force_per_amp: float
    viscous_eq: float
    r: float


def rigid_axis(load: float, r: float, j_rotor: float, kt: float, b_slide: float, b_motor: float) -> RigidAxis:
    """Reflect the motor to the load coordinate through a rigid transmission of ratio ``r``.

    ``M = load + J_rotor / r^2``, ``k_f = K_t / r``, ``b = b_slide + b_motor / r^2``
    (kinetic energy and power balance of a lossless screw or gear).
    """
    if r <= 0:
        raise ValueError(f"transmission r = {r!r} must be > 0")
    return RigidAxis(load + j_rotor / r**2, kt / r, b_slide + b_motor / r**2, r)


def screw_ratio(pitch_m: float) -> float:
    """Load metres per motor radian of a lead screw: ``pitch / (2 pi)``."""
    return pitch_m / (2.0 * math.pi)


def pole_placement_gains(axis: RigidAxis, pole_rad_s: float) -> dict[str, float]:
    """PID gains that put the three closed-loop poles of the rigid axis at ``-pole_rad_s``.

    Plant ``M s^2 X = k_f I - b s X``; PMAC-style law
    ``I = kp e + ki int(e) - kd v_meas + kvff v_sp + kaff a_sp`` (e = set-point - encoder).
    The characteristic polynomial ``M s^3 + (b + k_f kd) s^2 + k_f kp s + k_f ki``
    is matched to ``M (s + p)^3``:

    ``kp = 3 p^2 M / k_f``, ``ki = p^3 M / k_f``, ``kd = (3 p M - b) / k_f``,

    and the feed-forward cancels the rigid-body model along the set-point:
    ``kvff = kd + b / k_f`` (so that derivative and feed-forward together act on the
    velocity error), ``kaff = M / k_f``.  With the zero at ``-p/3`` the
    reference-to-position -3 dB bandwidth is about ``1.65 p``.

    Returns
    -------
    dict with keys ``kp`` (A/m), ``ki`` (A/(m s)), ``kd`` (A s/m), ``kvff`` (A s/m), ``kaff`` (A s^2/m).
    """
    if pole_rad_s <= 0:
        raise ValueError(f"pole_rad_s = {pole_rad_s!r} must be > 0")
    p, M, kf, b = pole_rad_s, axis.mass_eq, axis.force_per_amp, axis.viscous_eq
    kd = (3.0 * p * M - b) / kf
    return {
        "kp": 3.0 * p**2 * M / kf,
        "ki": p**3 * M / kf,
        "kd": kd,
        "kvff": kd + b / kf,
        "kaff": M / kf,
    }


def bandwidth_hz_of_triple_pole(pole_rad_s: float) -> float:
    """-3 dB frequency (Hz) of ``(3 p^2 s + p^3) / (s + p)^3``, the loop without feed-forward."""
    def gap(w: float) -> float:
        return 2.0 * (9.0 * w**2 + 1.0) - (1.0 + w**2) ** 3

    return brentq(gap, 0.5, 5.0) * pole_rad_s / (2.0 * math.pi)
