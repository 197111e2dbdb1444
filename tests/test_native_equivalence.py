"""The compiled kernels of microservo.native give the portable numpy/OpenCV bodies' results, kernel by kernel,
in one process (tests/native_helpers.py swaps the wrapper's ``_FN`` to run the portable body).

Bit for bit: the SSD search, the Lucas-Kanade loop, the fft focus grid, the noise draws and the FMU's sample
loop (the same IEEE operations in the same order). The window render and the tracker's smoothing emulate
OpenCV's AVX2 code (``cv2.remap``, ``cv2.GaussianBlur``): bit for bit where OpenCV runs that code, within a
tight tolerance elsewhere. Seeded inputs, hypothesis-drawn shapes, borders and memory layouts (padded, strided,
Fortran, negative strides), sizes at the kernels' limits, and the SIMD-off build of each kernel against the
default one.
"""
from __future__ import annotations

import contextlib
import functools
import math

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from native_helpers import (
    LAYOUTS,
    as_layout,
    blurred_noise,
    close_floats,
    counting,
    lk_inputs,
    opencv_runs_avx2,
    portable,
    require_compiled,
    same,
    simd_off_function,
    texture_frame,
    with_function,
)

from microservo.cosim.microscope import frame_draws as draws_mod
from microservo.cosim.microscope import optics, scene
from microservo.cosim.microscope.camera import Camera
from microservo.cosim.vision import focus, lk, ssd
from microservo.cosim.vision.tracker import SSDTracker
from microservo.native import (
    backend,
    fft_grid,
    fmi2_samples,
    frame_draws,
    lk_translation,
    render_windows,
    ssd_search,
    track_step,
)

#: Deterministic hypothesis runs (the same examples every run), no example database in the tree.
FUZZ = dict(deadline=None, derandomize=True, database=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

AVX2 = opencv_runs_avx2()
OPENCV_NOTE = ("exact where OpenCV runs its AVX2 code (cv2.useOptimized() and the CPU has AVX2), which the kernels "
               "emulate; elsewhere OpenCV's scalar or SSE code may round a bilinear sample or a smoothing tap "
               "differently (one float ulp), which moves a grey level by at most 1 and a float by ~1e-6 relative")


@pytest.fixture(autouse=True)
def _compiled_backend():
    """Every test here compares against the compiled backend: it must be this process's."""
    require_compiled()


def assert_opencv_like(a, b, what=""):
    """Equal where OpenCV runs its AVX2 code; else uint frames within 1 grey level, floats within 1e-4 relative
    (module docstring)."""
    a, b = np.asarray(a), np.asarray(b)
    if AVX2:
        same(a, b, what)
    elif a.dtype.kind == "u":
        assert a.dtype == b.dtype and a.shape == b.shape, what
        assert np.abs(a.astype(np.int64) - b.astype(np.int64)).max(initial=0) <= 1, what
    else:
        close_floats(a, b, 1e-4, what)


# ----------------------------------------------------------------------------------------------- SSD search


def ssd_case(rng, n, t, border, ph, pw, n_t, kind):
    """Patches (n, ph, pw) and templates (n_t, t, t) float32 of one kind of content (see the strategy)."""
    p = blurred_noise(rng, (n * ph, pw), 1.2).reshape(n, ph, pw)
    tm = np.empty((n_t, t, t), np.float32)
    for i in range(n_t):  # templates cut from a patch (a near match) plus a little noise
        y, x = rng.integers(0, ph - t + 1), rng.integers(0, pw - t + 1)
        tm[i] = p[i % n, y:y + t, x:x + t] + rng.normal(0, 2.0, (t, t)).astype(np.float32)
    if kind == "flat":  # every S equal: the first placement
        p[:] = 100.0
    elif kind == "integers":  # integer grey levels of a coarse texture: exact ties between placements
        p = np.round(p / 40.0).astype(np.float32)
        tm = np.round(tm / 40.0).astype(np.float32)
    elif kind == "periodic":  # a texture repeating every 3 px: exact copies of the match
        base = np.round(rng.uniform(0, 255, (n, 3, 3))).astype(np.float32)
        p = np.tile(base, (1, ph // 3 + 1, pw // 3 + 1))[:, :ph, :pw].copy()
        tm[:] = p[0, :t, :t]
    elif kind == "nan":  # NaN pixels: the S they touch are never the minimum
        p[rng.random(p.shape) < 0.02] = np.nan
    elif kind == "all_nan":
        p[0] = np.nan
    elif kind == "inf":
        p[rng.random(p.shape) < 0.01] = np.inf
        tm[0, 0, 0] = -np.inf
    elif kind == "huge":  # squares near 1e76: no overflow in double
        p *= np.float32(1e36)
        tm *= np.float32(1e36)
    return p, tm


@st.composite
def ssd_cases(draw):
    t = draw(st.integers(4, 24))
    border = draw(st.integers(0, 4))
    n, n_t = draw(st.integers(1, 5)), draw(st.integers(1, 4))
    ph = t + 2 * border + draw(st.integers(0, 10))
    pw = t + 2 * border + draw(st.integers(0, 40))
    kind = draw(st.sampled_from(["texture", "flat", "integers", "periodic", "nan", "all_nan", "inf", "huge"]))
    which = draw(st.lists(st.integers(-n_t, n_t - 1), min_size=n, max_size=n))
    return (t, border, n, n_t, ph, pw, kind, which, draw(st.sampled_from(LAYOUTS)), draw(st.sampled_from(LAYOUTS)),
            draw(st.integers(0, 2 ** 32 - 1)))


@settings(max_examples=120, **FUZZ)
@given(ssd_cases())
def test_ssd_search_is_the_reference_search(case):
    """ssd.coarse_minima by the compiled search equals the numpy reference (ssd_minimum_reference per patch) bit for
    bit, for template sizes 4..24, borders 0..4, patches from exactly one placement wide to 40 more, negative
    template indices, ties (flat, integer and periodic content: the first placement in row-major order), NaN and
    infinite pixels, huge values, and patches and templates in any memory layout; the kernel ran (did not
    decline)."""
    t, border, n, n_t, ph, pw, kind, which, lay_p, lay_t, seed = case
    p, tm = ssd_case(np.random.default_rng(seed), n, t, border, ph, pw, n_t, kind)
    pv, tv = as_layout(p, lay_p), as_layout(tm, lay_t)
    assert ssd_search.minima(pv, tv, which, border) is not None  # the kernel's sizes
    got = ssd.coarse_minima(pv, tv, which, border)
    with portable(ssd_search):
        want = ssd.coarse_minima(pv, tv, which, border)
    same(got, want)
    assert got.shape == (n, 2) and (got >= border + (t - 1) / 2).all()
    if kind == "flat":
        np.testing.assert_array_equal(got, border + (t - 1) / 2)  # the first placement


def test_ssd_search_at_its_size_limits():
    """The widest search the kernel takes (256 placements a row) and its largest template (64 px) give the reference's
    minima; one placement wider, or a 65 px template, is declined (None) and the portable search answers the
    same as without the kernel."""
    rng = np.random.default_rng(101)
    for t, nx, ny, border, declined in ((16, 256, 3, 2, False), (16, 257, 2, 2, True), (64, 8, 2, 1, False),
                                        (65, 4, 1, 0, True), (4, 256, 1, 0, False), (24, 1, 1, 3, False)):
        ph, pw = ny + t - 1 + 2 * border, nx + t - 1 + 2 * border
        p, tm = ssd_case(rng, 2, t, border, ph, pw, 2, "texture")
        assert (ssd_search.minima(p, tm, [1, 0], border) is None) == declined, (t, nx)
        got = ssd.coarse_minima(p, tm, [1, 0], border)
        with portable(ssd_search):
            want = ssd.coarse_minima(p, tm, [1, 0], border)
        same(got, want, f"t={t} nx={nx}")


def test_ssd_search_of_a_tracker_feature_finds_the_shift():
    """A seeded texture shifted by whole pixels: both paths put every template at its true shift (a number that can
    fail), through ssd.coarse_minimum (one patch) and coarse_minima (several)."""
    rng = np.random.default_rng(102)
    img = blurred_noise(rng, (90, 90), 1.5)
    shifts = [(3, -2), (-5, 4), (0, 0), (6, 6)]
    patches = np.stack([np.roll(img, (dy, dx), axis=(0, 1))[20:60, 20:60] for dx, dy in shifts])
    templates = np.stack([img[32:48, 32:48]] * len(shifts))
    for paths in ((), (ssd_search,)):
        with portable(*paths) if paths else contextlib.nullcontext():
            got = ssd.coarse_minima(patches, templates, np.arange(4), 2)
            one = ssd.coarse_minimum(patches[1], templates[1], 2)
        np.testing.assert_array_equal(got, [[12 + dx + 7.5, 12 + dy + 7.5] for dx, dy in shifts])
        assert one == (12 - 5 + 7.5, 12 + 4 + 7.5)


# --------------------------------------------------------------------------------------------- Lucas-Kanade


@st.composite
def lk_cases(draw):
    t = draw(st.integers(4, 24))
    border = draw(st.integers(0, 3))
    side = t + 2 + 2 * border + draw(st.integers(0, 12))
    return dict(t=t, border=border, side=side, n=draw(st.integers(1, 5)),
                spread=draw(st.sampled_from([0.2, 1.0, 2.5, 40.0])),  # 40 px: leaves the patch
                iterations=draw(st.integers(0, 12)), tolerance=draw(st.sampled_from([0.0, 1e-3, 5e-3, 0.1, 10.0])),
                first=draw(st.sampled_from([None, (1.0, math.inf), (0.3, 50.0), (1.0, 1e-3)])),
                nan=draw(st.booleans()), layouts=draw(st.tuples(*[st.sampled_from(LAYOUTS)] * 4)),
                seed=draw(st.integers(0, 2 ** 32 - 1)))


@settings(max_examples=120, **FUZZ)
@given(lk_cases())
def test_lk_loop_is_the_python_loop(case):
    """lk.refine_translation by the compiled loop equals the Python loop bit for bit (centres, residuals, inside,
    converged), for template sizes 4..24, borders 0..3, starts that converge, that stop on the first-step rule,
    that leave the patch, 0..12 iterations, tolerances from 0 to 10 px, NaN pixels, and every argument in any memory
    layout; the kernel ran (did not decline)."""
    rng = np.random.default_rng(case["seed"])
    patches, tmpls, gains, starts, _ = lk_inputs(rng, case["n"], case["t"], case["side"], case["spread"])
    if case["nan"]:
        patches[rng.random(patches.shape) < 0.01] = np.nan
    lp, lt, lg, lc = case["layouts"]
    args = (as_layout(patches, lp), as_layout(tmpls, lt), as_layout(gains, lg), as_layout(starts, lc),
            case["iterations"], case["tolerance"], case["border"])
    kw = {} if case["first"] is None else {"first_step_px": case["first"][0], "first_residual": case["first"][1]}
    assert lk_translation.refine(*args, **kw) is not None
    got = lk.refine_translation(*args, **kw)
    with portable(lk_translation):
        want = lk.refine_translation(*args, **kw)
    same_lk(got, want)


def same_lk(got, want):
    """LK's results bit for bit; or, where a warp came within a few float ulps of a pixel (a bilinear weight of
    1 - 2^-22), where cv2.getRectSubPix may round a sample one ulp apart from the kernel's fmaf chain: the same
    inside flags and centres within 1e-6 px, residuals within 1e-4 relative."""
    try:
        same(got, want)
        return
    except AssertionError:
        pass
    (cg, rg, ig, _), (cw, rw, iw, _) = got, want
    same(ig, iw, "inside")
    assert np.nanmax(np.abs(cg - cw), initial=0.0) <= 1e-6, (cg, cw)
    close_floats(rg, rw, 1e-4, "residuals")


def test_lk_loop_converges_to_the_truth_on_both_paths():
    """Features started 1.5 px off a seeded texture's sub-pixel shift converge on both paths to the same bits and to
    the shift within 0.08 px; one started 30 px off leaves its patch (not inside, NaN residual) on both."""
    rng = np.random.default_rng(103)
    img = blurred_noise(rng, (120, 120), 1.6)
    t, side = 16, 40
    shift = np.array([0.37, -0.21])
    moved = cv2.warpAffine(img, np.array([[1, 0, shift[0]], [0, 1, shift[1]]]), (120, 120), flags=cv2.INTER_CUBIC)
    origins = [(30, 30), (50, 40), (60, 70)]
    patches = np.stack([moved[y:y + side, x:x + side] for x, y in origins])
    tmpls, gains = [], []
    for x, y in origins:
        big = img[y + 11:y + 11 + t + 2, x + 11:x + 11 + t + 2].astype(np.float64)
        tmpls.append(big[1:-1, 1:-1].ravel())
        gains.append(lk.prepare_gain(*lk.central_gradients(big)))
    truth = 12 + 7.5 + shift
    starts = np.array([truth + [1.5, -1.0], truth + [-1.2, 1.4], truth + [30.0, 0.0]])
    got = lk.refine_translation(patches, np.array(tmpls), np.array(gains), starts, 20, 1e-4, 2)
    with portable(lk_translation):
        want = lk.refine_translation(patches, np.array(tmpls), np.array(gains), starts, 20, 1e-4, 2)
    same(got, want)
    c, r, inside, conv = got
    assert inside.tolist() == [True, True, False] and conv[:2].all() and np.isnan(r[2])
    np.testing.assert_allclose(c[:2], [truth, truth], atol=0.08)  # LK's bilinear model of a cubic resampling


# ------------------------------------------------------------------------------------------- fft focus grid


@st.composite
def fft_cases(draw):
    w = draw(st.integers(2, 40))
    s = draw(st.integers(1, w + 3))
    rows, cols = draw(st.integers(1, 4)), draw(st.integers(1, 5))
    return dict(w=w, s=s, k=draw(st.integers(1, 3)), h=(rows - 1) * s + w + draw(st.integers(0, s - 1 + 2)),
                wi=(cols - 1) * s + w + draw(st.integers(0, 3)),
                band=draw(st.sampled_from([(0.0, 0.5), (0.05, 0.3), (0.2, 0.45)])),
                content=draw(st.sampled_from(["texture", "zeros", "nan", "huge", "integers"])),
                layout=draw(st.sampled_from(LAYOUTS)), seed=draw(st.integers(0, 2 ** 32 - 1)))


def fft_frames(rng, k, h, wi, content):
    arr = blurred_noise(rng, (k * h, wi), 1.0).reshape(k, h, wi)
    if content == "zeros":
        arr[:] = 0.0
    elif content == "nan":
        arr[rng.random(arr.shape) < 0.01] = np.nan
    elif content == "huge":
        arr *= np.float32(1e15)
    elif content == "integers":
        arr = np.round(arr).astype(np.float32)
    return arr


@settings(max_examples=80, **FUZZ)
@given(fft_cases())
def test_fft_grid_is_the_numpy_sums(case):
    """The "fft" focus grid (_fft_grid_stack) by the compiled kernel equals the numpy sums (_fft_grid_sums) bit for bit,
    for windows of 2..40 px (both of the kernel's loops: up to 16 coefficients and beyond), strides from 1 to more
    than the window, grids of 1..4 x 1..5 patches with unused rows and columns, zero, NaN, huge and integer frames,
    and frames in any memory layout; the kernel ran (did not decline), and a zero window gives exactly 0."""
    rng = np.random.default_rng(case["seed"])
    arr = as_layout(fft_frames(rng, case["k"], case["h"], case["wi"], case["content"]), case["layout"])
    w, s, band = case["w"], case["s"], case["band"]
    with counting(fft_grid) as calls:
        got = focus._fft_grid_stack(arr, w, s, band)
    assert calls.ran >= 1 and calls.ran == len(calls.codes)
    with portable(fft_grid):
        want = focus._fft_grid_stack(arr, w, s, band)
    same(got, want)
    same(want, focus._fft_grid_sums(np.ascontiguousarray(arr), w, s, band))
    if case["content"] == "zeros":
        assert (got == 0).all()


def test_fft_grid_at_its_window_limit():
    """Windows of 63 and 64 px (the kernel's largest, 63 coefficients) give the numpy sums; 65 px is declined (False,
    out untouched) and the portable sums answer."""
    rng = np.random.default_rng(104)
    for w, declined in ((63, False), (64, False), (65, True)):
        arr = fft_frames(rng, 1, w + 3, w + 5, "texture")
        basis = focus._real_dft_basis(w, (0.05, 0.45))
        want = focus._fft_grid_sums(arr, w, 2, (0.05, 0.45))
        out = np.full(want.shape, -1.0, np.float32)
        assert fft_grid.grid(arr, w, 2, basis, out) is (not declined)
        if declined:
            assert (out == -1.0).all()
        else:
            same(out, want)
        same(focus._fft_grid_stack(arr, w, 2, (0.05, 0.45)), want)


# --------------------------------------------------------------------------------------------- noise draws


@settings(max_examples=100, **FUZZ)
@given(seed=st.one_of(st.integers(0, 2 ** 64), st.integers(0, 2 ** 600)),
       frame0=st.one_of(st.integers(0, 1000), st.integers(0, 2 ** 64 - 1)), count=st.integers(1, 6),
       margin=st.one_of(st.sampled_from([0, 1, 2, 255, 256, 2 ** 31, 2 ** 32 - 2, 2 ** 32 - 1, 2 ** 32]),
                        st.integers(0, 2 ** 33)))
def test_noise_draws_are_numpys_generator(seed, frame0, count, margin):
    """frame_draws by the compiled draws equals numpy's default_rng([seed, frame]) draws for seeds of 1..19 words
    (beyond 16 the kernel declines), frame indices up to and past 2**64, and margins 0 .. 2**33 (the kernel takes
    margins under 2**32 - 1)."""
    got = draws_mod.frame_draws(seed, frame0, count, margin)
    with portable(frame_draws):
        want = draws_mod.frame_draws(seed, frame0, count, margin)
    assert got == want
    assert want == [draws_mod.frame_draw(seed, j, margin) for j in range(frame0, frame0 + count)]
    takes = seed < 2 ** 512 and margin < 2 ** 32 - 1 and frame0 + count <= 2 ** 64
    assert (frame_draws.draws(seed, frame0, count, margin) is not None) == takes


# ------------------------------------------------------------------------------------------- window render


@functools.lru_cache(maxsize=None)
def camera(config: str) -> Camera:
    """A 100X camera of the electrostatic column (flat scene) with one of the noise settings the kernel has."""
    kw = {"shot8": {}, "shot12": {"bit_depth": 12}, "read16": {"bit_depth": 16, "full_well_e": None},
          "quiet": {"full_well_e": None, "read_noise_grey": 0.0}, "read10": {"bit_depth": 10, "full_well_e": None},
          "oversample3": {"oversample": 3}, "oversample1": {"oversample": 1, "bit_depth": 12}}[config]
    return Camera(optics.objective("100X"), scene.electrostatic_column(), seed=5, **kw)


CONFIGS = ("shot8", "shot12", "read16", "quiet", "read10")


def kernel_takes(level_shape, s, tx, ty, wins, w, h) -> bool:
    """Whether every window's bilinear neighbours lie inside the level (the kernel's own test, in float32)."""
    lh, lw = level_shape
    f = np.float32
    for x0, y0 in wins[:, :2].tolist():
        cx0, cx1 = f(s * x0 + tx), f(s * (x0 + w - 1) + tx)
        cy0, cy1 = f(s * y0 + ty), f(s * (y0 + h - 1) + ty)
        if not (math.floor(cx0) >= 0 and math.floor(cx1) + 1 <= lw - 1 and math.floor(cy0) >= 0
                and math.floor(cy1) + 1 <= lh - 1):
            return False
    return True


@st.composite
def render_cases(draw):
    s = draw(st.sampled_from([1, 2, 3]))
    w, h, n = draw(st.integers(1, 70)), draw(st.integers(1, 5)), draw(st.integers(1, 4))
    lw, lh = s * (w + 4) + draw(st.integers(2, 20)), s * (h + 4) + draw(st.integers(2, 12))
    return dict(config=draw(st.sampled_from(CONFIGS)), s=s, w=w, h=h, n=n, lw=lw, lh=lh,
                tx=draw(st.integers(-8, 32 * 6)) / 32.0, ty=draw(st.integers(-8, 32 * 4)) / 32.0,
                oy=draw(st.integers(0, 256)), ox=draw(st.integers(0, 256)), negative=draw(st.booleans()),
                content=draw(st.sampled_from(["texture", "texture", "dark", "bright", "nan", "huge", "negative"])),
                seed=draw(st.integers(0, 2 ** 32 - 1)))


@pytest.mark.parametrize("config", CONFIGS)
def test_render_stack_is_the_render_kernel_into_a_new_array(config):
    """render_windows.render_stack (the kernel into the buffer it keeps, copied out) gives render's pixels into the
    caller's array, for strides 1..3 and windows of 3..40 px, and declines (None) exactly where render does."""
    require_compiled(render_windows)
    cam = camera(config)
    rng = np.random.default_rng(23)
    top = cam.full_scale_grey
    for s, w, h, n in ((1, 40, 40, 5), (2, 17, 3, 2), (3, 3, 9, 4), (1, 36, 36, 1)):
        level = blurred_noise(rng, (s * (h + 4) + 60, s * (w + 4) + 80), 1.0, mean=top * 0.45, std=top * 0.2)
        for tx, ty in ((0.0, 0.0), (1.25, 3.5), (-0.5, 0.0)):
            wins = np.column_stack([rng.integers(0, 20, n), rng.integers(0, 15, n), np.full(n, w), np.full(n, h)])
            args = (level, s, tx, ty, wins, cam._bank, int(rng.integers(0, 256)), int(rng.integers(0, 256)),
                    bool(rng.integers(0, 2)), cam._kernel_noise())
            out = np.empty((n, h, w), cam.dtype)
            took = render_windows.render(*args, out)
            stack = render_windows.render_stack(*args, cam.dtype)
            assert (stack is not None) == took == kernel_takes(level.shape, s, tx, ty, wins, w, h)
            if took:
                assert stack.dtype == cam.dtype and stack.shape == (n, h, w)
                np.testing.assert_array_equal(stack, out)


@settings(max_examples=150, **FUZZ)
@given(render_cases())
def test_render_kernel_is_the_translation_path(case):
    """render_windows.render of a seeded level equals Camera._windows_translation (cv2.remap at the translation's
    coordinates, then the noise of _add_noise) for strides 1..3, offsets on OpenCV's 1/32-sample grid, windows of
    1..70 px (the 8- and 16-pixel vector blocks and their tails), 8-, 10-, 12- and 16-bit frames with shot, read or
    no noise and either sign, grey levels that saturate at 0 and at full scale, NaN and huge samples; windows
    whose neighbours leave the level are declined (False), exactly those. Exact where OpenCV runs its AVX2 code, else
    at most 1 grey level (module docstring)."""
    cam = camera(case["config"])
    rng = np.random.default_rng(case["seed"])
    s, w, h, n = case["s"], case["w"], case["h"], case["n"]
    top = cam.full_scale_grey
    level = blurred_noise(rng, (case["lh"], case["lw"]), 1.0, mean=top * 0.45, std=top * 0.2)
    content = case["content"]
    if content == "dark":
        level -= np.float32(top * 0.45)
    elif content == "bright":
        level += np.float32(top * 0.6)
    elif content == "nan":
        level[rng.random(level.shape) < 0.03] = np.nan
    elif content == "huge":
        level[rng.random(level.shape) < 0.1] = np.float32(3e9)
    elif content == "negative":
        level[rng.random(level.shape) < 0.2] = np.float32(-5e9)
    x_hi = max(0, (case["lw"] - 1 - case["tx"]) // s - w + 2)
    y_hi = max(0, (case["lh"] - 1 - case["ty"]) // s - h + 2)
    wins = np.column_stack([rng.integers(0, x_hi + 1, n), rng.integers(0, y_hi + 1, n), np.full(n, w), np.full(n, h)])
    args = (level, s, case["tx"], case["ty"], wins, cam._bank, case["oy"], case["ox"], case["negative"])
    out = np.empty((n, h, w), cam.dtype)
    took = render_windows.render(*args[:8], args[8], cam._kernel_noise(), out)
    assert took == kernel_takes(level.shape, s, case["tx"], case["ty"], wins, w, h)
    if took:
        assert_opencv_like(out, cam._windows_translation(*args))


@pytest.mark.parametrize("config", ["shot8", "shot12", "read16", "quiet", "read10", "oversample3", "oversample1"])
def test_camera_windows_and_frames_are_the_portable_paths(config):
    """A flat scene at translations: Camera.render_windows (windows at the frame's corners and edges, overlapping) and
    Camera.render (whole frames) by the compiled render equal the portable paths (_windows_translation; _grey_block
    and _add_noise) for 8-, 10-, 12- and 16-bit cameras, shot, read and no noise, strides 1, 2 and 3; the kernel
    rendered every one of them; the frames are textured (not flat)."""
    cam = camera(config)
    px = cam.object_pixel_m[0]
    rng = np.random.default_rng(105)
    with counting(render_windows) as calls:
        for k in range(3):
            pose = (rng.uniform(-30, 30) * px, rng.uniform(-30, 30) * px, 1e-6 * k, 0.0)
            wins = np.column_stack([rng.integers(0, 600, 5), rng.integers(0, 440, 5), np.full(5, 40), np.full(5, 40)])
            wins[1, :2] = wins[0, :2] + 7  # overlapping
            wins[2, :2] = (600, 440)  # the bottom-right corner
            wins[3, :2] = (0, 0)  # the top-left corner
            wins[4, :2] = (0, 440)
            got = cam.render_windows(pose, k + 1, wins)
            frame = cam.render(pose, k + 1)
            with portable(render_windows):
                want = cam.render_windows(pose, k + 1, wins)
                want_frame = cam.render(pose, k + 1)
            assert got.dtype == want.dtype == frame.dtype == cam.dtype
            assert_opencv_like(got, want, f"windows {k}")
            assert_opencv_like(frame, want_frame, f"frame {k}")
            assert frame.std() > 5 * (cam.full_scale_grey + 1) / 256
            for (x, y, w, h), win in zip(wins.tolist(), got):
                assert_opencv_like(win, want_frame[y:y + h, x:x + w])
    assert calls.ran == 6 == len(calls.codes)


def test_render_kernel_at_its_width_limit():
    """Windows 4096 px wide (the kernel's MAX_WIDTH_PX) are rendered by the kernel as the translation path does; 4097 px
    are declined (False) without being read."""
    cam = camera("shot12")
    rng = np.random.default_rng(106)
    for w, takes in ((render_windows.MAX_WIDTH_PX, True), (render_windows.MAX_WIDTH_PX + 1, False)):
        level = blurred_noise(rng, (12, w + 8), 1.0, mean=1600.0, std=600.0)
        bank = rng.standard_normal((12, w + 8), dtype=np.float32)
        wins = np.array([[0, 0, w, 3], [2, 4, w, 3]])
        out = np.zeros((2, 3, w), cam.dtype)
        assert render_windows.render(level, 1, 0.25, 0.5, wins, bank, 1, 3, True, cam._kernel_noise(), out) is takes
        if takes:
            assert_opencv_like(out, cam._windows_translation(level, 1, 0.25, 0.5, wins, bank, 1, 3, True))


# -------------------------------------------------------------------------------------------------- tracker

H, W = 160, 200
POINTS = np.array([[50.3, 45.0], [140.0, 50.7], [100.5, 80.2], [55.0, 115.0], [150.0, 118.0]])
SHIFTS = np.random.default_rng(21).uniform(-6, 6, (12, 2))


@functools.lru_cache(maxsize=None)
def tracker_frames():
    """The selection frame and 12 frames of the texture moved by SHIFTS (uint8), each with its own noise."""
    f0 = texture_frame((H, W))
    return f0, [texture_frame((H, W), d, noise_seed=200 + i) for i, d in enumerate(SHIFTS)]


def as_dtype(frame, dtype):
    scale = {np.uint16: 16.0, np.float32: 1.25, np.float64: 0.75}.get(dtype, 1.0)
    return (frame * scale).astype(dtype)


def predictions(rng, i):
    """The i-th frame's prediction: near (LK from it converges), beyond LK's reach (the coarse search), 20 px off (the
    search's minimum is elsewhere: LK may leave the patch), one feature's window outside the frame."""
    d = SHIFTS[i]
    pred = POINTS + d + (rng.uniform(-0.3, 0.3, 2) if i % 3 else rng.uniform(-5, 5, 2))
    if i == 9:
        pred[0] += (20.0, -20.0)
    if i == 7:
        pred[2] = (W - 12.0, 8.5)  # feature 2's window leaves the frame: lost, the general path
    return pred


RESULT_FIELDS = ("positions", "residuals", "lost", "angles_rad", "scales", "gains")
STATE_FIELDS = ("_positions", "_angles", "_scales", "_lost")


def assert_same_tracking(ra, rb, ta, tb, smoothing, what=""):
    for name in RESULT_FIELDS:
        a, b = getattr(ra, name), getattr(rb, name)
        if smoothing and name in ("positions", "residuals"):
            assert_opencv_like(a, b, f"{what} {name}")
        else:
            same(a, b, f"{what} {name}")
        assert not a.flags.writeable
    for name in STATE_FIELDS:
        if smoothing and name == "_positions":
            assert_opencv_like(getattr(ta, name), getattr(tb, name), f"{what} {name}")
        else:
            same(getattr(ta, name), getattr(tb, name), f"{what} {name}")


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32, np.float64])
@pytest.mark.parametrize("kw", [{}, {"template_size": 8, "search_radius_px": 3}, {"template_size": 24,
                                                                                  "search_radius_px": 10},
                                {"presmooth_px": 0.0}, {"presmooth_px": 0.5, "lk_first_residual": 20.0},
                                {"max_iterations": 4, "tolerance_px": 0.05}])
def test_tracker_frame_step_is_the_general_path(dtype, kw):
    """SSDTracker.track and track_windows by the compiled frame step equal the general path (the frame step portable,
    the search and LK compiled) and the all-portable path, frame after frame, for every frame dtype, template sizes
    8, 16 and 24, no smoothing and the 5-tap smoothing at two sigmas, other iteration limits: near predictions,
    ones beyond LK's reach (the coarse search), one 20 px off, a window outside the frame (the general path), a flat
    occluder (lost) and, for float frames, NaN pixels in a window (lost); the results, the state after and the
    coarse-search counts agree. Exact where OpenCV runs its AVX2 smoothing; elsewhere positions and residuals
    within 1e-4 relative (module docstring)."""
    f0, fs = tracker_frames()
    full = 4095.0 if dtype == np.uint16 else 255.0
    trackers = [SSDTracker(full_scale_grey=full, **kw) for _ in range(3)]  # compiled, general, all portable
    for tr in trackers:
        tr.select(as_dtype(f0, dtype), POINTS)
    smoothing = trackers[0]._rk > 0 and not AVX2
    rng = np.random.default_rng(107)
    lost_seen = set()
    with counting(track_step) as calls:
        for i, f in enumerate(fs):
            pred = predictions(rng, i)
            f = as_dtype(f, dtype)
            wins = trackers[0].window_array(pred)
            if i == 4:
                x, y, w, h = wins[1].tolist()
                f[y:y + h, x:x + w] = 0  # a flat black occluder: feature 1 lost
            if i == 5 and f.dtype.kind == "f":
                x, y, w, h = wins[3].tolist()
                f[y + h // 2, x + w // 2] = np.nan
            inside = all(x >= 0 and y >= 0 and x + w <= W and y + h <= H for x, y, w, h in wins.tolist())
            results = []
            for k, tr in enumerate(trackers):
                paths = {0: (), 1: (track_step,), 2: (track_step, ssd_search, lk_translation)}[k]
                with portable(*paths) if paths else contextlib.nullcontext():
                    if inside and i % 2:
                        stack = np.stack([f[y:y + h, x:x + w] for x, y, w, h in wins.tolist()])
                        results.append(tr.track_windows(stack, predicted=pred))
                    else:
                        results.append(tr.track(f, predicted=pred))
            for k in (1, 2):
                assert_same_tracking(results[0], results[k], trackers[0], trackers[k], smoothing, f"frame {i} path {k}")
            if results[0].lost.any():
                lost_seen.add(i)
    assert {4, 7} <= lost_seen
    assert trackers[0].coarse_searches == trackers[1].coarse_searches == trackers[2].coarse_searches > 0
    if trackers[0]._compiled_step() is not None:
        assert calls.ran >= 10  # the compiled step answered (the frame with a window outside: the general path)


@pytest.mark.parametrize("layout", ["padded", "step2", "fortran", "reversed", "rows2", "cols2"])
def test_track_windows_of_a_view_is_the_contiguous_stack(layout):
    """track_windows of a stack in another memory layout (big[:, :, :w] of a wider buffer, every other window, Fortran
    order, negative strides, every other row or column) gives the C-contiguous stack's results on the compiled step
    and on the portable path, and the two paths agree; every feature is found (an earlier frame step lost them all
    on a padded view) within 0.06 px of the truth."""
    f0, fs = tracker_frames()
    trs = {name: SSDTracker() for name in ("view", "contiguous", "portable view", "portable contiguous")}
    for tr in trs.values():
        tr.select(f0, POINTS)
    rng = np.random.default_rng(108)
    with counting(track_step) as calls:
        for i in (1, 2, 4, 5):
            pred = POINTS + SHIFTS[i] + rng.uniform(-0.3, 0.3, 2)
            wins = trs["view"].window_array(pred)
            stack = np.stack([fs[i][y:y + h, x:x + w] for x, y, w, h in wins.tolist()])
            view = as_layout(stack, layout)
            assert not view.flags.c_contiguous
            got = {"view": trs["view"].track_windows(view, pred),
                   "contiguous": trs["contiguous"].track_windows(np.ascontiguousarray(view), pred)}
            with portable():
                got["portable view"] = trs["portable view"].track_windows(view, pred)
                got["portable contiguous"] = trs["portable contiguous"].track_windows(np.ascontiguousarray(view), pred)
            for name in ("contiguous", "portable view", "portable contiguous"):
                assert_same_tracking(got["view"], got[name], trs["view"], trs[name], False, f"{layout} {name} {i}")
            assert not got["view"].lost.any()
            np.testing.assert_allclose(got["view"].positions, POINTS + SHIFTS[i], atol=0.06)
    assert calls.ran == 8  # the view and its contiguous copy, four frames each


@pytest.mark.parametrize("layout", ["padded", "step2", "fortran", "reversed", "rows2", "cols2"])
def test_track_of_a_frame_view_is_the_contiguous_frame(layout):
    """track of a frame in another memory layout (rows cut from a wider buffer, every other row or column, Fortran
    order, negative strides) gives the contiguous frame's results, compiled and portable, and the frame step run
    directly on the view (no copy first for rows of any pitch) gives the contiguous frame's output; nothing lost."""
    f0, fs = tracker_frames()
    a, b, c = SSDTracker(), SSDTracker(), SSDTracker()
    for tr in (a, b, c):
        tr.select(f0, POINTS)
    rng = np.random.default_rng(109)
    for i in (3, 6, 8):
        pred = POINTS + SHIFTS[i] + rng.uniform(-0.3, 0.3, 2)
        view = as_layout(fs[i], layout)
        ra, rb = a.track(view, pred), b.track(np.ascontiguousarray(view), pred)
        with portable():
            rc = c.track(view, pred)
        assert_same_tracking(ra, rb, a, b, False, layout)
        assert_same_tracking(ra, rc, a, c, False, layout)
        assert not ra.lost.any()
        step = a._compiled_step()
        centres = a._predicted_centres(np.array(pred, float))
        direct = step.run(centres, view, from_stack=False)
        copied = step.run(centres, np.ascontiguousarray(view), from_stack=False)
        assert direct is not None
        same(direct, copied, layout)


def test_frame_step_reads_rows_of_any_pitch_without_a_copy():
    """TrackStep.run on a frame whose rows are cut from a wider buffer reads them in place (its stride is the buffer's
    pitch) and gives the contiguous frame's output; rows of a pitch that is not a whole number of pixels, and
    negative pitches, are copied first and give the same."""
    f0, fs = tracker_frames()
    tr = SSDTracker()
    tr.select(f0, POINTS)
    pred = POINTS + SHIFTS[0]
    tr.track(fs[0], pred)
    step = tr._compiled_step()
    centres = tr._predicted_centres(pred)
    want = step.run(centres, fs[0], from_stack=False)
    big = np.zeros((H, W + 13), np.uint8)
    big[:, 5:5 + W] = fs[0]
    view = big[:, 5:5 + W]
    assert view.strides == (W + 13, 1)
    same(step.run(centres, view, from_stack=False), want)
    assert step.args.stride == W + 13
    raw = np.zeros(H * (2 * W + 1) + 4, np.uint8)  # uint16 rows 2 W + 1 bytes apart: not a whole pixel
    rows16 = np.ndarray((H, W), np.uint16, buffer=raw, offset=1, strides=(2 * W + 1, 2))
    rows16[:] = fs[0]
    same(step.run(centres, rows16, from_stack=False), want)
    upside = fs[0][::-1].copy()[::-1]  # the same rows, a negative pitch
    assert upside.strides[0] < 0
    same(step.run(centres, upside, from_stack=False), want)


# ------------------------------------------------------------------------------------------ FMU sample loop


def test_stage_sample_loop_is_the_python_loop():
    """StageFMU.step_samples by the compiled FMI loop equals the Python loop (_step_samples_python) bit for bit: times,
    positions, encoders, velocities, following errors, currents, saturation flags and ticks, over jogs and position
    moves at 7, 1 and 13 points a frame with X saturating."""
    from microservo.fmus.stage import StageFMU

    rng = np.random.default_rng(110)
    cmds = rng.uniform(-5e-3, 5e-3, (24, 4))
    runs = {}
    for name in ("compiled", "portable"):
        with portable(fmi2_samples) if name == "portable" else contextlib.nullcontext():
            with StageFMU({"x.i_max": 0.3}) as stage:
                runs[name] = [stage.step_samples(1 / 30 / n, n, v_cmd=cmds[k], x_target=cmds[k] * 4e-3,
                                                 mode=(k // 6) % 2) for k in range(24) for n in (7, 1, 13)]
                runs[name + " time"] = stage.time
    for a, b in zip(runs["compiled"], runs["portable"]):
        for name in ("t_s", "x_true", "x_enc", "v", "following_error", "current", "saturated"):
            same(getattr(a, name), getattr(b, name), name)
        assert (a.last.time, a.last.ticks) == (b.last.time, b.last.ticks)
    assert runs["compiled time"] == runs["portable time"]
    assert any(r.saturated.any() for r in runs["compiled"]) and np.ptp(runs["compiled"][-1].x_true[:, 0]) > 0


def test_stage_sample_loop_failures_are_the_python_loops():
    """A failing step (a NaN communication step) and a failing closing tick read raise the same FMUError on the compiled
    loop and the Python loop, with the stage's time after the steps taken the same."""
    from microservo.errors import FMUError
    from microservo.fmus.stage import StageFMU

    seen = {}
    for name in ("compiled", "portable"):
        with portable(fmi2_samples) if name == "portable" else contextlib.nullcontext():
            with StageFMU() as stage:
                stage.step_samples(1e-3, 4, v_cmd=[1e-3, 0, 0, 0])
                with pytest.raises(FMUError) as nan_step:
                    stage.step_samples(float("nan"), 5)
                t_nan = stage.time
                good = stage._vr_int_out[0]
                stage._vr_int_out[0] = 9999
                with pytest.raises(FMUError) as bad_tick:
                    stage.step_samples(1e-3, 3)
                stage._vr_int_out[0] = good
                seen[name] = (str(nan_step.value), t_nan, str(bad_tick.value), stage.time,
                              stage.step_samples(1e-3, 2).x_true.tolist())
    assert seen["compiled"] == seen["portable"]
    assert seen["compiled"][1] == pytest.approx(4e-3, abs=1e-15) and seen["compiled"][3] == pytest.approx(7e-3, abs=1e-15)


# ------------------------------------------------------------------------------------------- SIMD-off build


def test_simd_off_builds_are_separate_and_have_no_dispatch():
    """The MICROSERVO_NO_SIMD build of each kernel is its own cached library, and has none of the AVX2/FMA clones or
    AVX2 helpers the default build has (on x86-64 with GCC, where the default build has them)."""
    for name, module in (("ssd_search", ssd_search), ("lk_translation", lk_translation), ("fft_grid", fft_grid),
                         ("render_windows", render_windows), ("track_step", track_step)):
        fn, path = simd_off_function(name)
        default = module._fn()
        default_path = backend.library_path(name)
        assert path != default_path and "microservo_no_simd" in path.name
        marks = (b".avx2\0", b".fma\0", b"_avx2\0")
        if any(m in default_path.read_bytes() for m in marks):
            assert not any(m in path.read_bytes() for m in marks), name
        assert fn.__name__ == default.__name__


def test_simd_off_ssd_and_lk_are_the_default_builds():
    """The SSD search and the LK loop built without SIMD dispatch give the default build's bits (the same IEEE
    operations: the vector extensions' lanes and libm's exact fmaf), on hypothesis-style seeded cases."""
    ssd_fn, _ = simd_off_function("ssd_search")
    lk_fn, _ = simd_off_function("lk_translation")
    rng = np.random.default_rng(111)
    for trial in range(30):
        t, border = int(rng.integers(4, 25)), int(rng.integers(0, 4))
        ph, pw = t + 2 * border + int(rng.integers(0, 10)), t + 2 * border + int(rng.integers(0, 60))
        kind = ("texture", "flat", "integers", "nan", "periodic")[trial % 5]
        p, tm = ssd_case(rng, 3, t, border, ph, pw, 2, kind)
        want = ssd_search.minima(p, tm, [0, 1, -1], border)
        with with_function(ssd_search, ssd_fn):
            same(ssd_search.minima(p, tm, [0, 1, -1], border), want, f"ssd {trial}")
        patches, tmpls, gains, starts, _ = lk_inputs(rng, 4, t, t + 2 + 2 * border + 8, (0.3, 2.0, 40.0)[trial % 3])
        first = {} if trial % 2 else {"first_step_px": 1.0, "first_residual": 50.0}
        want = lk_translation.refine(patches, tmpls, gains, starts, 10, 1e-3, border, **first)
        assert want is not None
        with with_function(lk_translation, lk_fn):
            same(lk_translation.refine(patches, tmpls, gains, starts, 10, 1e-3, border, **first), want, f"lk {trial}")


def test_simd_off_fft_grid_is_the_default_build():
    """The fft grid built without SIMD dispatch gives the default build's bits, for windows on both of its loops."""
    fn, _ = simd_off_function("fft_grid")
    rng = np.random.default_rng(112)
    for w in (3, 8, 15, 16, 17, 24, 33, 64):
        s = max(1, w // 3)
        arr = fft_frames(rng, 2, w + 2 * s + 1, w + 3 * s + 2, ("texture", "nan", "integers")[w % 3])
        basis = focus._real_dft_basis(w, (0.05, 0.45))
        want = np.empty((2, 3, 4), np.float32)
        assert fft_grid.grid(arr, w, s, basis, want)
        got = np.empty_like(want)
        with with_function(fft_grid, fn):
            assert fft_grid.grid(arr, w, s, basis, got)
        same(got, want, f"w={w}")


def test_simd_off_render_is_the_default_build():
    """The window render built without SIMD dispatch (no AVX2 samplers, square roots or stores; no FMA clone) gives the
    default build's bits: each build's operations are the same IEEE operations (fmaf is exact in libm as in the FMA
    instruction; the square root is correctly rounded in SSE, AVX and sqrtf), so the C builds agree on any CPU; only
    the comparison with OpenCV needs AVX2. Widths 1..70 (every vector block and tail), strides 1..3, every noise
    setting; and a camera's windows and frames."""
    fn, _ = simd_off_function("render_windows")
    rng = np.random.default_rng(113)
    for trial in range(60):
        cam = camera(CONFIGS[trial % len(CONFIGS)])
        s, w, h, n = 1 + trial % 3, 1 + (trial * 7) % 70, 1 + trial % 4, 1 + trial % 3
        level = blurred_noise(rng, (s * (h + 4) + 3, s * (w + 4) + 3), 1.0, mean=cam.full_scale_grey * 0.45,
                              std=cam.full_scale_grey * 0.25)
        if trial % 7 == 0:
            level[rng.random(level.shape) < 0.05] = np.nan
        wins = np.column_stack([rng.integers(0, 3, n), rng.integers(0, 3, n), np.full(n, w), np.full(n, h)])
        args = (level, s, (trial % 32) / 32.0, ((trial * 5) % 32) / 32.0, wins, cam._bank, int(rng.integers(0, 256)),
                int(rng.integers(0, 256)), bool(trial % 2), cam._kernel_noise())
        want = np.empty((n, h, w), cam.dtype)
        assert render_windows.render(*args, want)
        got = np.empty_like(want)
        with with_function(render_windows, fn):
            assert render_windows.render(*args, got)
        same(got, want, f"trial {trial}")
    cam = camera("shot12")
    px = cam.object_pixel_m[0]
    pose = (3.3 * px, -7.1 * px, 0.0, 0.0)
    wins = np.array([[0, 0, 40, 40], [600, 440, 40, 40], [17, 300, 40, 40]])
    want = cam.render_windows(pose, 3, wins), cam.render(pose, 3)
    with with_function(render_windows, fn):
        got = cam.render_windows(pose, 3, wins), cam.render(pose, 3)
    same(got, want)


def test_simd_off_frame_step_is_the_default_build():
    """The tracker's frame step built without SIMD dispatch (its smoothing's and LK's fmaf from libm, the search's
    lanes in SSE2 halves) gives the default build's results, for every frame dtype, frame after frame."""
    fn, _ = simd_off_function("track_step")
    f0, fs = tracker_frames()
    for dtype in (np.uint8, np.uint16, np.float32, np.float64):
        full = 4095.0 if dtype == np.uint16 else 255.0
        a, b = SSDTracker(full_scale_grey=full), SSDTracker(full_scale_grey=full)
        a.select(as_dtype(f0, dtype), POINTS)
        b.select(as_dtype(f0, dtype), POINTS)
        rng = np.random.default_rng(114)
        for i, f in enumerate(fs[:8]):
            pred = predictions(rng, i)
            ra = a.track(as_dtype(f, dtype), pred)
            with with_function(track_step, fn):
                rb = b.track(as_dtype(f, dtype), pred)
            assert_same_tracking(ra, rb, a, b, False, f"{dtype.__name__} frame {i}")
        assert a.coarse_searches == b.coarse_searches > 0
