"""Sampled axes of a tolerance study: quasi-random points in the unit cube (scipy.stats.qmc) mapped to each axis's distribution.

A sample of ``d`` axes is ``count`` points u in (0, 1)^d, drawn by a scrambled Sobol' sequence
or a Latin hypercube seeded by ``seed`` (``numpy.random.default_rng(seed)``), so the same
sweep file gives the same samples (for one scipy version). Each coordinate is mapped to its
axis by the inverse of the axis's distribution function:

* ``uniform = [lo, hi]``:  x = lo + u (hi - lo);
* ``normal = [mean, sd]``: x = mean + sd * Phi^-1(u)  (Phi: the standard normal distribution).
"""
from __future__ import annotations

import numpy as np

METHODS = ("sobol", "lhs")
DISTRIBUTIONS = ("uniform", "normal")


def _engine(method: str, dims: int, seed: int):
    from scipy.stats import qmc  # deliberate lazy import: scipy.stats costs seconds, and only sampling needs it

    cls = qmc.Sobol if method == "sobol" else qmc.LatinHypercube
    rng = np.random.default_rng(seed)
    try:
        return cls(dims, scramble=True, rng=rng)
    except TypeError:  # scipy before 1.15 names the generator ``seed``
        return cls(dims, scramble=True, seed=rng)


def unit_points(method: str, count: int, dims: int, seed: int) -> np.ndarray:
    """``count`` points in (0, 1)^``dims`` (shape (count, dims)); Sobol' needs ``count`` a power of 2."""
    engine = _engine(method, dims, seed)
    if method == "sobol":
        return engine.random_base2(int(count).bit_length() - 1)
    return engine.random(count)


def from_unit(u: np.ndarray, distribution: str, a: float, b: float) -> np.ndarray:
    """Coordinates ``u`` in (0, 1) mapped to ``uniform = [a, b]`` or ``normal = [a (mean), b (sd)]``."""
    u = np.asarray(u, dtype=float)
    if distribution == "uniform":
        return a + u * (b - a)
    from scipy.stats import norm  # deliberate lazy import (as in _engine)

    return norm.ppf(u, loc=a, scale=b)
