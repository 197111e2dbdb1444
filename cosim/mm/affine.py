"""Micro-Manager's pixel-size affine and the image-to-stage map: one matrix, two conventions.

Micro-Manager's affine ``(a, b, tx, c, d, ty)`` is the first two rows of
``[[a, b, tx], [c, d, ty], [0, 0, 1]]``; it maps a camera pixel vector ``(dx, dy)``
(column, row) to a stage vector in µm: moving the stage by ``A (dx, dy)`` moves the field
of view by ``(dx, dy)`` pixels over the sample, so the image content shifts by
``(-dx, -dy)``. A feature seen at pixel ``p`` with the stage at ``s`` is at
``s + A (p - centre)``.

The controllers use the image map ``J`` (px/m, 2 × 2): a stage translation ``Δ`` moves
every feature by ``J Δ`` (eqs. 5, 6 with the camera's mounting; the stage Jacobian's
translation columns). Hence

    A = -J⁻¹ · 10⁶ µm/m,        J = -A⁻¹ · 10⁶,

and the pixel size is ``sqrt(|det A|)`` µm. For the co-simulated stage, which carries
the sample, an unturned camera has ``J = (m/s) diag(1, -1)`` and so
``A = p diag(-1, 1)`` with ``p = s/m``.
"""
from __future__ import annotations

import math

import numpy as np

from microservo.errors import InputError


def _clean(v: float) -> float:
    """``v`` to 12 significant digits (the inverse's last-bit noise off: 0.875, not 0.8749999999999999), no -0."""
    return float(f"{v:.12g}") + 0.0


def affine_from_image_map(J_px_per_m) -> tuple[float, ...]:
    """The affine ``(a, b, 0, c, d, 0)`` (µm/px, 12 significant digits; an entry below 10⁻¹² of the
    largest, such as cos 90°'s rounding, is 0) of the image map ``J`` (px/m, 2 × 2)."""
    J = np.asarray(J_px_per_m, dtype=float)
    if J.shape != (2, 2) or not np.all(np.isfinite(J)) or abs(np.linalg.det(J)) <= 1e-12 * float(np.abs(J).max()) ** 2:
        raise InputError(f"image map {J.tolist()}: must be a finite, invertible 2 x 2 matrix in px/m")
    A = -np.linalg.inv(J) * 1e6
    A[np.abs(A) < 1e-12 * float(np.abs(A).max())] = 0.0
    return (_clean(A[0, 0]), _clean(A[0, 1]), 0.0, _clean(A[1, 0]), _clean(A[1, 1]), 0.0)


def image_map_from_affine(affine) -> np.ndarray:
    """The image map ``J`` (px/m, 2 × 2) of a Micro-Manager affine (6 numbers, µm/px)."""
    try:
        a, b, _, c, d, _ = (float(v) for v in affine)
    except (TypeError, ValueError):
        raise InputError(f"pixel-size affine {affine!r}: must be 6 numbers (a, b, tx, c, d, ty)") from None
    A = np.array([[a, b], [c, d]])
    if not np.all(np.isfinite(A)) or abs(a * d - b * c) <= 1e-12 * float(np.abs(A).max() or 1.0) ** 2:
        raise InputError(f"pixel-size affine {list(affine)!r}: its 2 x 2 part is singular; calibrate the pixel size "
                         "(microservo calibrate --mm) or set it in Micro-Manager")
    return -np.linalg.inv(A) * 1e6


def affine_pixel_size_um(affine) -> float:
    """``sqrt(|ad - bc|)``: the pixel size the affine implies, µm (12 significant digits)."""
    a, b, _, c, d, _ = (float(v) for v in affine)
    return _clean(math.sqrt(abs(a * d - b * c)))


def core_image_map(core) -> np.ndarray:
    """The image map ``J`` (px/m) of a core's current pixel-size affine.

    An affine that is the identity while the pixel size is not 1 µm (a preset whose affine
    was never set) is taken as Micro-Manager's unturned camera, ``p I``.
    """
    affine = [float(v) for v in core.getPixelSizeAffine()]
    ps = float(core.getPixelSizeUm())
    if not ps > 0:
        raise InputError("the core has no pixel size (getPixelSizeUm() = 0): define a pixel-size preset, or "
                         "calibrate first (microservo calibrate --mm) and pass its image map")
    if np.allclose(affine, (1, 0, 0, 0, 1, 0)) and not math.isclose(ps, 1.0):
        affine = [ps, 0.0, 0.0, 0.0, ps, 0.0]
    return image_map_from_affine(affine)
