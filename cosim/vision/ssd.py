"""Coarse SSD search: the integer shift minimising the sum of squared differences.

For a template ``T`` and an image ``I`` the SSD surface over integer placements
``d`` (the template's top-left pixel in the image) is

.. math:: S(d) = \\sum_{x \\in \\mathcal{T}} [I(x + d) - T(x)]^2,

and its minimum is the coarse estimate that the Lucas-Kanade refinement
(:mod:`microservo.cosim.vision.lk`) starts from. The tracker's search
(:func:`coarse_minimum`, :func:`coarse_minima`) evaluates ``S`` in double precision in a
fixed order of sums (:func:`ssd_minimum_reference`; all features in one C call,
:mod:`microservo.native.ssd_search`), so its minimum depends on the pixels alone.
:func:`ssd_surface` is ``cv2.matchTemplate(..., TM_SQDIFF)``'s single-precision surface (the
pyramid's levels). The pyramid variant evaluates
``S`` on Gaussian pyramids (``cv2.pyrDown``) coarse to fine, so a search of
``radius_px`` at the top of ``L`` levels reaches ``radius_px * 2**(L - 1)`` px of
the full-resolution image at the cost of a ``radius_px`` search per level.

Units: positions in pixels as (column, row), (0, 0) the centre of the top-left
pixel; a template's centre lies at its top-left pixel plus ``(t - 1) / 2`` for a
``t x t`` template. Images and templates are float32 (what ``matchTemplate``
takes alongside uint8); ``S`` is in grey levels squared.

**ZNCC** (``method = "zncc"``): the placement maximising the zero-mean normalised
cross-correlation ``C(d) = sum (I - <I>_d)(T - <T>) / (|I - <I>_d| |T - <T>|)``
(``cv2.TM_CCOEFF_NORMED``) instead: it does not change when the image's grey levels are
scaled and offset (a lamp's gain and drift).

``matchTemplate``'s values at one placement depend slightly on the size of the
image it is given, so the functions below cut their images exactly as
documented: the same cut is part of the result.
"""
from __future__ import annotations

import cv2
import numpy as np

from microservo.native import ssd_search as _compiled

__all__ = ["ssd_surface", "zncc_surface", "coarse_minimum", "coarse_minima", "ssd_minimum_reference",
           "coarse_minimum_matchtemplate", "pyramid_template", "pyramid_search", "METHODS"]

#: The coarse search's criteria: SSD minimum, or ZNCC maximum.
METHODS = ("ssd", "zncc")

def ssd_surface(image: np.ndarray, template: np.ndarray) -> np.ndarray:
    """SSD surface ``S(d)`` of ``template`` over every placement inside ``image``.

    Parameters
    ----------
    image : ndarray (H, W), float32
    template : ndarray (t_y, t_x), float32, no larger than ``image``

    Returns
    -------
    ndarray (H - t_y + 1, W - t_x + 1), float32
        ``S[j, i]`` for the template's top-left pixel at column ``i``, row ``j``
        (grey levels^2).
    """
    return cv2.matchTemplate(image, template, cv2.TM_SQDIFF)


def zncc_surface(image: np.ndarray, template: np.ndarray) -> np.ndarray:
    """ZNCC surface ``C(d)`` (in [-1, 1]) of ``template`` over every placement inside ``image``;
    shapes as :func:`ssd_surface`."""
    return cv2.matchTemplate(image, template, cv2.TM_CCOEFF_NORMED)


def _best(surface: np.ndarray, method: str):
    """Location (column, row) of the SSD minimum or the ZNCC maximum of a surface."""
    _, _, lo, hi = cv2.minMaxLoc(surface)
    return hi if method == "zncc" else lo


def _surface(image, template, method):
    return zncc_surface(image, template) if method == "zncc" else ssd_surface(image, template)


def ssd_minimum_reference(patch: np.ndarray, template: np.ndarray, border_px: int) -> tuple[int, int]:
    """Top-left ``(x, y)`` of the SSD minimum over the placements with ``border_px <= x <= W - border_px - t``
    (likewise ``y``), in numpy: the portable search, and the
    definition the compiled one (:mod:`microservo.native.ssd_search`) computes.

    Each ``S(x, y)`` in double: the differences ``patch - template`` of every pixel (exact for float32
    grey levels), their squares summed down each template column (rows in order), the column sums added
    left to right. The minimum is the first placement in row-major order below every earlier one
    (``cv2.minMaxLoc``'s rule); a NaN ``S`` is never the minimum (the first placement if all are).
    """
    t = template.shape[0]
    hgt, wid = patch.shape
    b = int(border_px)
    win = np.lib.stride_tricks.sliding_window_view(patch.astype(np.float64), (t, t))[b:hgt - b - t + 1,
                                                                                     b:wid - b - t + 1]
    tm = template.astype(np.float64)
    acc = np.zeros(win.shape[:2] + (t,))
    for r in range(t):
        d = win[:, :, r, :] - tm[r]
        acc += d * d
    ssd = np.zeros(win.shape[:2])
    for c in range(t):
        ssd += acc[:, :, c]
    if ssd.size == 0:
        raise ValueError(f"a {t} x {t} px template has no placement {b} px inside every edge of a {wid} x {hgt} px "
                         "patch; a patch of at least t + 2 border_px on each side is required")
    flat = ssd.ravel()
    j = int(np.nanargmin(flat)) if not np.isnan(flat).all() else 0
    return (b + j % ssd.shape[1], b + j // ssd.shape[1])


def coarse_minima(patches: np.ndarray, templates: np.ndarray, which, border_px: int) -> np.ndarray:
    """Template centres ``(M, 2)``, in patch coordinates, of the SSD minima of templates ``which`` (M,) in the
    float32 ``patches`` (M, H, W), over the placements that keep each template at least ``border_px`` px
    inside every edge: :func:`ssd_minimum_reference` of each, in one C call where the compiled backend is in
    use (:mod:`microservo.native.ssd_search`). ``templates`` (N, t, t) float32."""
    patches, templates, which, border_px = _compiled.checked(patches, templates, which, border_px)
    h = (templates.shape[1] - 1) / 2.0
    if _compiled.available() and len(patches):
        got = _compiled.minima(patches, templates, which, border_px)
        if got is not None:
            return got + h
    return np.array([ssd_minimum_reference(p, templates[i], border_px) for p, i in zip(patches, which.tolist())],
                    dtype=float).reshape(-1, 2) + h


def coarse_minimum(patch: np.ndarray, template: np.ndarray, border_px: int, method: str = "ssd") -> tuple[float, float]:
    """Template centre, in ``patch`` coordinates, of the SSD minimum over the integer
    placements that keep the template at least ``border_px`` px inside every edge.

    SSD: :func:`coarse_minima` of the one patch (the sums in double, a fixed order). ZNCC: the
    maximum of :func:`zncc_surface` on ``patch`` less ``border_px - 1`` px on each side, its
    outer ring of placements left out.

    Parameters
    ----------
    patch : ndarray (H, W), float32
        The (pre-smoothed) image searched.
    template : ndarray (t, t), float32
    border_px : int
        At least 1; pixels of ``patch`` kept free on each side of every candidate
        placement (room for the refinement and its interpolation).
    method : {"ssd", "zncc"}
        SSD minimum (the default) or ZNCC maximum (module docstring).

    Returns
    -------
    (x, y) : tuple of float
        Column and row of the template centre at the minimum; integers plus
        ``(t - 1) / 2``.
    """
    if method != "zncc":
        x, y = coarse_minima(patch[None], template[None], [0], border_px)[0].tolist()
        return (x, y)
    return coarse_minimum_matchtemplate(patch, template, border_px, method)


def coarse_minimum_matchtemplate(patch: np.ndarray, template: np.ndarray, border_px: int,
                                 method: str = "ssd") -> tuple[float, float]:
    """:func:`coarse_minimum` on ``cv2.matchTemplate``'s surface (:func:`ssd_surface` or
    :func:`zncc_surface`) of ``patch`` less ``border_px - 1`` px on each side, its outer ring of
    placements left out of the extremum. ZNCC's search; for SSD, the benchmarks' baseline: matchTemplate's single-precision sums can pick a placement
    whose SSD is a few parts in a million above the minimum's, where two are that close."""
    h = (template.shape[0] - 1) / 2.0
    b = border_px - 1
    sub = patch[b:patch.shape[0] - b, b:patch.shape[1] - b]
    loc = _best(_surface(sub, template, method)[1:-1, 1:-1], method)
    return (b + 1 + loc[0] + h, b + 1 + loc[1] + h)


def pyramid_template(frame: np.ndarray, centre, level: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``size x size`` template of pyramid level ``level`` nearest to a full-resolution centre.

    A square of ``2 * half + 1`` px, ``half = ceil(size * 2**level / 2 + 2 * 2**level)``,
    around ``floor(centre)`` is reduced ``level`` times by ``cv2.pyrDown``. Level-``level``
    pixel ``j`` of it lies at full-resolution ``origin + 2**level * j`` (``pyrDown`` keeps
    the even samples), so the level template whose centre is nearest to ``centre`` is cut
    and its centre mapped back to full resolution.

    Parameters
    ----------
    frame : ndarray (H, W)
        Full-resolution grey image; the square above must lie inside it.
    centre : array_like (2,)
        Full-resolution template centre (px), grid-aligned for a ``size`` template.
    level : int
        Pyramid level, at least 1.
    size : int
        Template side (px) at every level.

    Returns
    -------
    template : ndarray (size, size), float32
    delta : ndarray (2,)
        Full-resolution position of the level template's centre less ``centre`` (px).
    """
    s = 1 << level
    half = int(np.ceil(size * s / 2.0 + 2 * s))
    ox, oy = int(np.floor(centre[0])) - half, int(np.floor(centre[1])) - half
    n = 2 * half + 1
    img = frame[oy:oy + n, ox:ox + n].astype(np.float32)
    for _ in range(level):
        img = cv2.pyrDown(img)
    origin = np.array([ox, oy], float)
    h = (size - 1) / 2.0
    tl = np.round((centre - origin) / s - h).astype(int)
    tmpl = img[tl[1]:tl[1] + size, tl[0]:tl[0] + size].copy()
    return tmpl, origin + s * (tl + h) - centre


def pyramid_search(window: np.ndarray, origin, centre, templates, radius_px: int,
                   refine_radius_px: int = 2, method: str = "ssd") -> np.ndarray:
    """Coarse-to-fine SSD estimate of a template centre in ``window``.

    The window is reduced to ``len(templates) + 1`` levels by ``cv2.pyrDown``. From the
    top level down to level 1 the level template is searched ``radius_px`` (top level)
    or ``refine_radius_px`` (below it) integer shifts around the current estimate, the
    search clipped to the level image, and the estimate replaced by the minimum's
    full-resolution centre. A level whose clipped search area is smaller than the
    template leaves the estimate as it was. Level 0 is not searched.

    Parameters
    ----------
    window : ndarray (H, W)
        Full-resolution grey image region (not pre-smoothed).
    origin : array_like (2,)
        Frame position (column, row) of ``window``'s top-left pixel.
    centre : array_like (2,)
        Starting estimate of the full-resolution template centre, frame px.
    templates : sequence of (template, delta)
        Per level 1, 2, ...: the level template and its centre offset, as returned
        by :func:`pyramid_template`.
    radius_px : int
        Integer shifts searched per axis at the top level (level px).
    refine_radius_px : int
        Integer shifts searched per axis at each lower level (level px).
    method : {"ssd", "zncc"}
        SSD minimum or ZNCC maximum at each level.

    Returns
    -------
    ndarray (2,)
        Estimated full-resolution template centre, frame px.
    """
    levels = len(templates) + 1
    pyr = [window.astype(np.float32)]
    for _ in range(levels - 1):
        pyr.append(cv2.pyrDown(pyr[-1]))
    origin = np.asarray(origin, float)
    est = centre
    for lev in range(levels - 1, 0, -1):
        s = 1 << lev
        tmpl, delta = templates[lev - 1]
        t = tmpl.shape[0]
        h = (t - 1) / 2.0
        rad = radius_px if lev == levels - 1 else refine_radius_px
        img = pyr[lev]
        tl = np.round((est + delta - origin) / s - h).astype(int)  # level template's top-left
        a0 = np.clip(tl - rad, 0, None)
        a1 = np.minimum(tl + rad + t, img.shape[::-1])
        sub = img[a0[1]:a1[1], a0[0]:a1[0]]
        if sub.shape[0] < t or sub.shape[1] < t:
            continue
        loc = _best(_surface(sub, tmpl, method), method)
        est = origin + s * (a0 + np.array(loc) + h) - delta
    return est
