"""The camera's per-frame noise draws in one C call (``src/frame_draws.c``): its typed, checked wrapper.

The kernel computes what ``numpy.random.default_rng([seed, frame])`` draws for
:func:`microservo.cosim.microscope.frame_draws.frame_draws`: numpy's ``SeedSequence`` hash and mix, ``PCG64``
seeded by it, ``integers(0, margin + 1, size=2)`` by Lemire's bounded method and ``random() < 0.5`` as the
next output's top bit; the tests hold it equal to numpy's generator. :func:`draws` declines (returns None)
where the kernel does not take the arguments, so the caller's numpy draws answer.
"""
from __future__ import annotations

import ctypes

import numpy as np

from microservo.native import backend

__all__ = ["available", "draws"]

_MAX_SEED_WORDS = 16  # the kernel's MAX_SEED_WORDS
_FN = []


def _fn():
    if not _FN:
        _FN.append(backend.function("frame_draws", "frame_draws", ctypes.c_int,
                                    [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint64, ctypes.c_int, ctypes.c_uint32,
                                     ctypes.c_void_p]))
    return _FN[0]


def available() -> bool:
    """Whether the compiled draws are this process's backend (:mod:`microservo.native.backend`)."""
    return _fn() is not None


def _words(x: int) -> list[int]:
    """A non-negative int as SeedSequence takes it: its 32-bit words, least significant first ([0] for 0)."""
    out = []
    while x:
        out.append(x & 0xFFFFFFFF)
        x >>= 32
    return out or [0]


def draws(seed, frame0, count, margin) -> np.ndarray | None:
    """``(count, 3)`` int64: per frame ``frame0 + k`` the draws ``(oy, ox, negative)`` of
    ``default_rng([seed, frame0 + k])`` (two integers in ``[0, margin]``, then ``random() < 0.5``); None where
    the kernel does not take the arguments (not integers, negative, a seed over 512 bits, a margin of 2**32 - 1
    or more, frames past 2**64)."""
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (seed, frame0, count, margin)):
        return None
    seed, frame0, count, margin = int(seed), int(frame0), int(count), int(margin)
    if seed < 0 or frame0 < 0 or count < 1 or not 0 <= margin < 0xFFFFFFFF or frame0 + count > 1 << 64:
        return None
    words = _words(seed)
    if len(words) > _MAX_SEED_WORDS or count > 1 << 30:
        return None
    seed_words = np.array(words, np.uint32)
    out = np.empty((count, 3), np.int64)
    if _fn()(seed_words.ctypes.data, len(words), frame0, count, margin, out.ctypes.data) != 0:
        return None
    return out
