"""The camera's per-frame noise draws: each frame's noise-bank offset and sign from its own seeded generator.

Frame ``j`` of a camera seeded ``seed`` takes ``rng = numpy.random.default_rng([seed, j])`` and draws
``rng.integers(0, margin + 1, size=2)`` (the bank's row and column offsets) and ``rng.random() < 0.5`` (the
noise's sign), so any frame's noise is known without drawing the frames before it. Building a generator costs
some 30-90 µs; where the compiled backend is in use (:mod:`microservo.native.frame_draws`) one C call gives
the same numbers for many frames, else numpy's generator itself draws them.
"""
from __future__ import annotations

import numpy as np

from microservo.native import frame_draws as _compiled

__all__ = ["frame_draw", "frame_draws"]


def frame_draw(seed: int, frame_index: int, margin: int) -> tuple[int, int, bool]:
    """``(oy, ox, negative)`` of frame ``frame_index``: numpy's generator ``default_rng([seed, frame_index])``."""
    rng = np.random.default_rng([seed, frame_index])
    oy, ox = (int(v) for v in rng.integers(0, margin + 1, size=2))
    return oy, ox, bool(rng.random() < 0.5)


def frame_draws(seed: int, frame0: int, count: int, margin: int) -> list[tuple[int, int, bool]]:
    """:func:`frame_draw` of frames ``frame0 .. frame0 + count - 1``."""
    got = _compiled.draws(seed, frame0, count, margin) if _compiled.available() else None
    if got is not None:
        return [(oy, ox, bool(neg)) for oy, ox, neg in got.tolist()]
    return [frame_draw(seed, j, margin) for j in range(frame0, frame0 + count)]
