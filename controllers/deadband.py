"""Deadband on the tracker's feature error, as in the paper's vision tracker (section 5).

The paper introduced a deadband "in the vision tracker in order to reduce
oscillations in commanded motion due to image tracking noise"; Table 1's
repeatability column is two object-space pixels, i.e. a 2 px deadband.
"""
from __future__ import annotations

import math

import numpy as np

from microservo.errors import InputError

DEADBAND_MODES = ("set", "feature")


def apply_deadband(error_px, deadband_px: float, mode: str = "feature") -> np.ndarray:
    """Zero the feature errors that lie within the deadband.

    ``mode="feature"`` treats each feature on its own (below). ``mode="set"`` treats
    the feature set as one: all errors are zeroed when the RMS of the features' error
    norms, ``sqrt(mean_i ||e_i||^2)``, is within the deadband, and all pass unchanged
    otherwise. With several features moving together (a translation) the per-feature
    deadband lets single features cross it one at a time, each pulling only 1/M of a
    correction, so a slowly drifting part (thermal growth) creeps past the deadband;
    the set deadband corrects the whole set at once and holds it inside.

    Per feature, for feature ``i`` with error ``e_i = (e_x, e_y)`` (pixels)::

        d(e_i) = 0        if ||e_i||_2 <= deadband_px
        d(e_i) = e_i      otherwise

    The deadband is a disc (norm), not a square (per axis): it does not depend on
    how the image axes happen to be oriented against the motion, and a feature
    outside the disc keeps its full error vector, so the direction of the
    correction is not distorted. The error is passed unchanged outside the
    deadband (no subtraction of the deadband width), which is what a tracker that
    "reports zero error inside a deadband" does.

    Parameters
    ----------
    error_px : array_like, shape (N, 2) or (2,)
        Feature errors in pixels (x(k) - x_D, eq. 17's sign). NaN rows (lost
        features) stay NaN.
    deadband_px : float
        Radius of the deadband in pixels, finite and >= 0.
    mode : {"feature", "set"}
        Per feature, or for the whole set by its RMS error norm.

    Returns
    -------
    numpy.ndarray
        Array of the same shape as ``error_px`` (float).

    Examples
    --------
    >>> apply_deadband([[1.0, 1.0], [3.0, 0.0]], 2.0)
    array([[0., 0.],
           [3., 0.]])
    """
    try:
        db = float(deadband_px)
    except (TypeError, ValueError):
        raise InputError(f"deadband_px={deadband_px!r} is not a number; a finite value >= 0 px is allowed") from None
    if not math.isfinite(db) or db < 0:
        raise InputError(f"deadband_px={db!r} is not allowed; a finite value >= 0 px is required")
    e = np.array(error_px, dtype=float)
    if e.ndim not in (1, 2) or e.shape[-1] != 2:
        raise InputError(f"error_px has shape {e.shape}; shape (N, 2) or (2,) is required")
    if mode not in DEADBAND_MODES:
        raise InputError(f"mode={mode!r} is not allowed; one of {', '.join(map(repr, DEADBAND_MODES))}")
    # np.linalg.norm(e, axis=-1) and np.mean(norms ** 2) by the ufuncs they call (the same bits, a
    # fifth of the cost: the loop calls this every frame)
    norms = np.sqrt(np.add.reduce(e * e, axis=-1))
    if mode == "set":
        if e.ndim == 2 and np.sqrt(np.add.reduce(norms * norms) / len(norms)) <= db:  # NaN (lost) compares False
            e[:] = 0.0
        elif e.ndim == 1 and norms <= db:
            e[:] = 0.0
        return e
    inside = norms <= db  # NaN norms compare False: lost rows stay NaN
    e[inside] = 0.0
    return e
