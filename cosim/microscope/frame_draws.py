"""A frame's noise draw without building a numpy Generator: the same numbers in about half the time.

The camera draws each frame's noise-bank offset and sign from ``numpy.random.default_rng([seed,
frame])`` (:meth:`microservo.cosim.microscope.camera.Camera._noise_draw`): two integers in
``[0, margin]`` and one ``random() < 0.5``. Building that generator (its ``SeedSequence`` and
``PCG64``) and asking it for three numbers costs some 30-90 µs a frame, about a tenth of a
region-of-interest frame of the servo. :func:`frame_draw` computes the same three numbers from their
definitions in Python integers:

* ``SeedSequence([seed, frame]).generate_state(4, uint64)``: the entropy's 32-bit words hashed into a
  pool of four and mixed (numpy's ``hashmix`` and ``mix`` constants), then eight output words;
* ``PCG64`` seeded by them (state and increment, two steps) and its XSL-RR 64-bit outputs;
* ``integers(0, margin + 1, size=2)``: Lemire's bounded method on 32-bit halves of those outputs
  (low half first), with its rejection rule; ``random()``: the next output's top 53 bits times 2**-53,
  so ``random() < 0.5`` is the output's top bit being 0.

:func:`usable` checks it against numpy's generator on seeded pairs once per process (large seeds,
frame 0, margins of several sizes); only if every draw is the same is it used, so another numpy whose
streams differ keeps numpy's draws and the same frames.

:func:`frame_draws` gives the draws of several successive frames at once: ``kernels/frame_draws.c``
(the same steps in C, built like the stage FMU by :mod:`microservo.fmus.native`) where it is checked to
give numpy's numbers on those pairs, else :func:`frame_draw` per frame. The Python integers cost about
27 µs a frame, a tenth of a region-of-interest frame of the servo; the C call about 1 µs.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from microservo.fmus import native

__all__ = ["frame_draw", "frame_draw_reference", "frame_draws", "usable"]

_M32 = 0xFFFFFFFF
_M64 = (1 << 64) - 1
_M128 = (1 << 128) - 1
# SeedSequence's constants (numpy/random/bit_generator.pyx)
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_MULT_L, _MIX_MULT_R, _XSHIFT = 0xCA01F9DD, 0x4973F715, 16
_POOL = 4
# PCG64's multiplier (numpy/random/src/pcg64)
_PCG_MULT = 0x2360ED051FC65DA44385DF649FCCF645


def _words(x: int) -> list[int]:
    """A non-negative int as SeedSequence takes it: its 32-bit words, least significant first ([0] for 0)."""
    if x == 0:
        return [0]
    out = []
    while x:
        out.append(x & _M32)
        x >>= 32
    return out


def _seed_state(entropy: list[int]) -> tuple[int, int]:
    """``SeedSequence(entropy).generate_state(4, uint64)`` as PCG64 reads it: (128-bit seed, 128-bit increment).
    numpy's ``hashmix`` (``h`` the running hash constant) and ``mix``, written out in the loops."""
    words = [w for x in entropy for w in _words(x)]
    m32, ma, sh = _M32, _MULT_A, _XSHIFT
    h = _INIT_A
    pool = []
    for i in range(_POOL):  # hashmix of each entropy word (0 past the end)
        v = (words[i] if i < len(words) else 0) ^ h
        h = (h * ma) & m32
        v = (v * h) & m32
        pool.append(v ^ (v >> sh))
    ml, mr = _MIX_MULT_L, _MIX_MULT_R
    for i_src in range(_POOL):
        for i_dst in range(_POOL):
            if i_src != i_dst:
                v = pool[i_src] ^ h  # hashmix(pool[i_src])
                h = (h * ma) & m32
                v = (v * h) & m32
                v ^= v >> sh
                r = (ml * pool[i_dst] - mr * v) & m32  # mix(pool[i_dst], v)
                pool[i_dst] = r ^ (r >> sh)
    for i_src in range(_POOL, len(words)):
        for i_dst in range(_POOL):
            v = words[i_src] ^ h
            h = (h * ma) & m32
            v = (v * h) & m32
            v ^= v >> sh
            r = (ml * pool[i_dst] - mr * v) & m32
            pool[i_dst] = r ^ (r >> sh)
    hb = _INIT_B
    out = []
    for i in range(8):  # generate_state: 8 uint32 words, read as 4 little-endian uint64
        v = pool[i % _POOL] ^ hb
        hb = (hb * _MULT_B) & m32
        v = (v * hb) & m32
        out.append(v ^ (v >> sh))
    return (((out[0] | (out[1] << 32)) << 64) | out[2] | (out[3] << 32),
            ((out[4] | (out[5] << 32)) << 64) | out[6] | (out[7] << 32))


def frame_draw(seed: int, frame_index: int, margin: int) -> tuple[int, int, bool]:
    """``(oy, ox, negative)`` of ``rng = default_rng([seed, frame_index])``: ``rng.integers(0, margin + 1,
    size=2)`` and ``rng.random() < 0.5``, from their definitions (module docstring). ``0 <= margin < 2**32 - 1``
    (numpy draws 64-bit words beyond it: numpy's own draw is taken there)."""
    if not 0 <= margin < _M32:
        return frame_draw_reference(seed, frame_index, margin)
    init, initseq = _seed_state([int(seed), int(frame_index)])
    inc = ((initseq << 1) | 1) & _M128
    state = inc  # srandom: state 0, one step
    state = (state + init) & _M128
    state = (state * _PCG_MULT + inc) & _M128
    outputs = []

    def next64():
        nonlocal state
        state = (state * _PCG_MULT + inc) & _M128
        rot = state >> 122
        x = ((state >> 64) ^ state) & _M64
        return ((x >> rot) | (x << (64 - rot))) & _M64

    def next32():  # the bit generator's 32-bit halves: the low one, then the kept high one
        if outputs:
            return outputs.pop()
        r = next64()
        outputs.append(r >> 32)
        return r & _M32

    if margin == 0:  # numpy returns the lower bound without drawing
        return 0, 0, next64() < (1 << 63)
    rng_excl = margin + 1
    threshold = (_M32 - margin) % rng_excl
    pair = []
    for _ in range(2):
        m = next32() * rng_excl
        if (m & _M32) < rng_excl:
            while (m & _M32) < threshold:
                m = next32() * rng_excl
        pair.append(m >> 32)
    return pair[0], pair[1], next64() < (1 << 63)


def frame_draw_reference(seed: int, frame_index: int, margin: int) -> tuple[int, int, bool]:
    """:func:`frame_draw` by numpy's generator itself (what the camera did, and what it is checked against)."""
    rng = np.random.default_rng([seed, frame_index])
    oy, ox = (int(v) for v in rng.integers(0, margin + 1, size=2))
    return oy, ox, bool(rng.random() < 0.5)


_verdict: bool | None = None

KERNEL = native.Kernel(Path(__file__).resolve().parent / "kernels" / "frame_draws.c", "frame_draws",
                       "the frame draw kernel", ctypes.c_int,
                       [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint64, ctypes.c_int, ctypes.c_uint32,
                        ctypes.c_void_p])
_MAX_SEED_WORDS = 16  # the kernel's MAX_SEED_WORDS
_CHECK_PAIRS = [(s, j, m) for s in (0, 1, 7, 2 ** 31 + 3, 2 ** 40 + 9, 123456789012345678901)
                for j in (0, 1, 2, 31, 1000, 2 ** 32 - 1, 2 ** 33) for m in (256, 0, 1, 65535)]


def usable() -> bool:
    """Whether :func:`frame_draw` gives numpy's draws here (checked once per process on seeded pairs)."""
    global _verdict
    if _verdict is None:
        _verdict = all(frame_draw(*p) == frame_draw_reference(*p) for p in _CHECK_PAIRS)
    return _verdict


def _native(seed: int, frame0: int, count: int, margin: int) -> list[tuple[int, int, bool]] | None:
    """The kernel's draws of frames ``frame0 .. frame0 + count - 1``, or None where it does not take them."""
    if seed < 0:
        return None
    words = _words(int(seed))
    if (KERNEL.load() is None or not 0 <= margin < _M32 or len(words) > _MAX_SEED_WORDS or frame0 < 0
            or frame0 + count > 1 << 64 or count < 1):
        return None
    seed_words = np.array(words, np.uint32)
    out = np.empty((count, 3), np.int64)
    if KERNEL.fn(seed_words.ctypes.data, len(words), frame0, count, margin, out.ctypes.data) != 0:
        return None
    return [(oy, ox, bool(neg)) for oy, ox, neg in out.tolist()]


def _native_agrees() -> bool:
    return all(_native(s, j, 1, m) == [frame_draw_reference(s, j, m)] for s, j, m in _CHECK_PAIRS) and \
        _native(5, 40, 8, 256) == [frame_draw_reference(5, j, 256) for j in range(40, 48)]


def frame_draws(seed: int, frame0: int, count: int, margin: int) -> list[tuple[int, int, bool]]:
    """:func:`frame_draw` of frames ``frame0 .. frame0 + count - 1``: numpy's draws, by the C kernel where it
    is checked to give them (once per process), else by :func:`frame_draw` (or numpy where that is not)."""
    if KERNEL.usable("draws", _native_agrees):
        got = _native(seed, frame0, count, margin)
        if got is not None:
            return got
    draw = frame_draw if usable() else frame_draw_reference
    return [draw(seed, j, margin) for j in range(frame0, frame0 + count)]


def status() -> str:
    """Whether the C kernel draws the frames, or why not."""
    if KERNEL.error is not None:
        return f"C kernel unavailable ({KERNEL.error}): the draws in Python integers"
    return {None: "C kernel not checked yet", True: "C kernel in use",
            False: "the draws in Python integers (the kernel's differed from numpy's)"}[KERNEL.verdicts.get("draws")]
