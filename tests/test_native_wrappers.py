"""No public function that reaches a compiled kernel can crash the process: hypothesis drives each with wrong
counts, out-of-range and negative indices, wrong dtypes and ranks, empty and tiny arrays, odd strides and windows
at or past the frame's edge, and the compiled backend and the portable path give the same outcome (the same
result, or the same exception type). A segfault in a kernel would end this test process.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from native_helpers import LAYOUTS, as_layout, blurred_noise, outcome, portable, require_compiled, same_outcome

from microservo.cosim.microscope import frame_draws as draws_mod
from microservo.cosim.microscope import optics, scene
from microservo.cosim.microscope.camera import Camera
from microservo.cosim.vision import focus, lk, ssd
from microservo.cosim.vision.tracker import SSDTracker
from microservo.native import fft_grid, frame_draws, lk_translation, render_windows, ssd_search, track_step

FUZZ = dict(deadline=None, derandomize=True, database=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

DTYPES = (np.float32, np.float64, np.int32, np.uint8)


@pytest.fixture(autouse=True)
def _compiled_backend():
    require_compiled()


def both(module, fn, *args, **kwargs):
    """The outcomes of ``fn(*args, **kwargs)`` with ``module``'s compiled kernel and with its portable path."""
    got = outcome(fn, *args, **kwargs)
    with portable(module):
        want = outcome(fn, *args, **kwargs)
    return got, want


@st.composite
def ssd_calls(draw):
    m, n = draw(st.integers(0, 4)), draw(st.integers(0, 4))
    t = draw(st.integers(1, 9))
    t2 = t if draw(st.integers(0, 5)) else draw(st.integers(1, 9))
    h, w = draw(st.integers(0, 24)), draw(st.integers(0, 24))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    patches = rng.normal(100, 30, (m, h, w)).astype(draw(st.sampled_from(DTYPES)))
    templates = rng.normal(100, 30, (n, t, t2)).astype(draw(st.sampled_from((np.float32, np.float32, np.float64))))
    k = max(0, m + draw(st.sampled_from([0, 0, 0, -1, 1])))
    lo, hi = (-n, n - 1) if n and draw(st.integers(0, 3)) else (-n - 2, n + 2)  # mostly valid indices
    which = draw(st.lists(st.integers(lo, hi), min_size=k, max_size=k))
    if draw(st.booleans()) and patches.ndim == 3:
        patches = as_layout(patches, draw(st.sampled_from(LAYOUTS)))
    return patches, templates, np.array(which, dtype=np.int64), draw(st.integers(-2, 6))


@settings(max_examples=300, **FUZZ)
@given(ssd_calls())
def test_coarse_minima_never_crashes(call):
    """ssd.coarse_minima: any counts, indices (negative, past the end), template shapes, border and layout."""
    got, want = both(ssd_search, ssd.coarse_minima, *call)
    same_outcome(got, want)


def test_coarse_minima_indices_as_numpy_reads_them():
    """An index past the last template raises IndexError on both paths; -1 is the last template; a which of the
    wrong length is a ValueError naming it."""
    rng = np.random.default_rng(3)
    patches = blurred_noise(rng, (4 * 20, 20)).reshape(4, 20, 20)
    templates = patches[:, 5:13, 5:13].copy()
    for which in ([4, 0, 1, 2], [0, 1, 2, -5]):
        got, want = both(ssd_search, ssd.coarse_minima, patches, templates, which, 1)
        assert got == want == ("raised", IndexError)
    got, want = both(ssd_search, ssd.coarse_minima, patches, templates, [-1, -1, -1, -1], 1)
    same_outcome(got, want)
    ok = ssd.coarse_minima(patches, templates, [3, 3, 3, 3], 1)
    np.testing.assert_array_equal(got[1], ok)
    with pytest.raises(ValueError, match="which"):
        ssd.coarse_minima(patches, templates, [0, 1], 1)


@st.composite
def lk_calls(draw):
    n = draw(st.integers(0, 4))
    n_p, n_g, n_c = n, n, n
    if draw(st.integers(0, 3)) == 0:  # one count of four off by one
        wrong = draw(st.sampled_from(["p", "g", "c"]))
        delta = draw(st.sampled_from([-1, 1, 3]))
        n_p, n_g, n_c = (max(0, k + delta * (wrong == name)) for k, name in ((n, "p"), (n, "g"), (n, "c")))
    t = draw(st.integers(1, 8))
    tt = t * t + (draw(st.sampled_from([1, -1])) if draw(st.integers(0, 9)) == 0 else 0)
    side = draw(st.integers(t, 24))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    patches = rng.normal(100, 30, (n_p, side, side)).astype(draw(st.sampled_from(DTYPES[:2])))
    templates = rng.normal(100, 30, (n, max(tt, 0)))
    gains = rng.normal(0, 0.01, (n_g, 2, max(tt, 0)))
    centres = rng.uniform(-3, side + 3, (n_c, 2))
    if draw(st.booleans()) and n_c:
        centres[0, 0] = draw(st.sampled_from([np.nan, np.inf, -np.inf, 1e300]))
    if draw(st.booleans()):
        patches = as_layout(patches, draw(st.sampled_from(LAYOUTS)))
    return (patches, templates, gains, centres, draw(st.integers(-1, 6)), draw(st.sampled_from([0.0, 1e-3, -1.0, np.nan])),
            draw(st.integers(-1, 4)))


@settings(max_examples=300, **FUZZ)
@given(lk_calls())
def test_refine_translation_never_crashes(call):
    """lk.refine_translation: mismatched counts of patches, templates, gains and centres (5 patches for 2
    templates among them), non-square template lengths, non-finite starts, negative iterations and borders."""
    got, want = both(lk_translation, lk.refine_translation, *call)
    same_outcome(got, want)


def test_refine_translation_more_patches_than_templates_raises_on_both_paths():
    rng = np.random.default_rng(5)
    patches = blurred_noise(rng, (5 * 24, 24)).reshape(5, 24, 24)
    templates = rng.normal(size=(2, 64))
    gains = rng.normal(size=(2, 2, 64))
    got, want = both(lk_translation, lk.refine_translation, patches, templates, gains, np.full((2, 2), 11.5), 5, 1e-3)
    assert got == want == ("raised", ValueError)
    with pytest.raises(ValueError, match=r"patches have shape \(5, 24, 24\)"):
        lk.refine_translation(patches, templates, gains, np.full((2, 2), 11.5), 5, 1e-3)


@st.composite
def fft_calls(draw):
    k, h, w = draw(st.integers(0, 3)) if draw(st.integers(0, 9)) == 0 else 1, draw(st.integers(1, 64)), draw(st.integers(1, 64))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    shape = (k, h, w) if draw(st.booleans()) else (h, w)
    stack = rng.normal(100, 20, shape).astype(draw(st.sampled_from((np.float32, np.float64, np.uint8))))
    if draw(st.booleans()):
        stack = as_layout(stack, draw(st.sampled_from(LAYOUTS)))
    window = draw(st.integers(-1, 45)) if draw(st.integers(0, 3)) == 0 else draw(st.sampled_from([5, 7, 9, 15, 21]))
    return stack, dict(window_px=window, stride_px=draw(st.sampled_from([None, None, 0, 1, 3, 7, 50])))


@settings(max_examples=200, **FUZZ)
@given(fft_calls())
def test_fft_focus_measure_never_crashes(call):
    """focus.focus_measure_patches(method="fft"): windows of -1..45 px on 1..40 px frames, strides of 0..50."""
    stack, kw = call
    def values():
        m = focus.focus_measure_patches(stack, "fft", **kw)
        return m.values, m.centre_rows_px, m.centre_cols_px, m.window_px, m.stride_px

    got, want = both(fft_grid, values)
    same_outcome(got, want)


@settings(max_examples=200, **FUZZ)
@given(seed=st.one_of(st.integers(-5, 2 ** 70), st.just(True), st.floats(-1, 1)), frame0=st.integers(-3, 2 ** 65),
       count=st.integers(-2, 40), margin=st.integers(-3, 600))
def test_noise_draws_never_crash(seed, frame0, count, margin):
    """frame_draws: negative, huge and non-integer seeds, frame indices past 64 bits, negative counts and margins."""
    got, want = both(frame_draws, draws_mod.frame_draws, seed, frame0, count, margin)
    same_outcome(got, want)


_CAMERA = []


def camera() -> Camera:
    if not _CAMERA:
        _CAMERA.append(Camera(optics.objective("100X"), scene.electrostatic_column(), seed=11))
    return _CAMERA[0]


@st.composite
def window_calls(draw):
    n = draw(st.integers(0, 4))
    w, h = draw(st.integers(-2, 64)), draw(st.integers(-2, 64))
    edge = draw(st.sampled_from([0, 0, 0, 2, 40]))  # how far a window may reach past the 640 x 480 frame
    rows = [[draw(st.integers(-edge, 640 - max(w, 0) + edge)), draw(st.integers(-edge, 480 - max(h, 0) + edge)), w, h]
            for _ in range(n)]
    wins = np.array(rows, dtype=draw(st.sampled_from((np.int64, np.int64, np.int32, np.float64)))).reshape(n, 4)
    if draw(st.integers(0, 5)) == 0:
        wins = wins[:, :draw(st.integers(0, 4))]
    px = 1e-6 * draw(st.floats(-40, 40))
    return (px, -px, 0.0, 0.0), draw(st.integers(0, 5)), wins


@settings(max_examples=150, **FUZZ)
@given(window_calls())
def test_render_windows_never_crashes(call):
    """Camera.render_windows: windows partly or wholly outside the frame, of zero or negative size, of the wrong
    column count, as floats."""
    got, want = both(render_windows, camera().render_windows, *call)
    same_outcome(got, want)


def test_stacks_and_track_steps_are_new_arrays_each_frame():
    """The compiled render and track step work in buffers they keep; what they return is the caller's: a stack,
    a result, stay as they were when the next frame is rendered and tracked into the same buffers."""
    require_compiled(render_windows, track_step)
    cam = camera()
    px = cam.object_pixel_m[0]
    wins = np.array([[100, 80, 40, 40], [300, 200, 40, 40], [500, 400, 40, 40]])
    first = cam.render_windows((3 * px, -2 * px, 0.0, 0.0), 1, wins)
    kept = first.copy()
    second = cam.render_windows((7 * px, 5 * px, 0.0, 0.0), 2, wins)
    assert not np.array_equal(first, second)  # two different frames ...
    np.testing.assert_array_equal(first, kept)  # ... the first untouched by the second
    tr = SSDTracker(template_size=16, search_radius_px=4)
    f = frame()
    tr.select(f, [(40, 40), (90, 60)])
    steps = []
    for shift in (0.0, 1.5):
        pred = tr.positions + shift
        stack = np.stack([f[y0:y0 + h, x0:x0 + w] for x0, y0, w, h in tr.window_array(pred).tolist()])
        got = tr.track_windows(stack, pred)
        steps.append((got, got.positions.copy(), got.residuals.copy()))
    (r0, p0, res0), (r1, _, _) = steps
    np.testing.assert_array_equal(r0.positions, p0)
    np.testing.assert_array_equal(r0.residuals, res0)
    assert r0.positions is not r1.positions


_FRAME = []


def frame() -> np.ndarray:
    if not _FRAME:
        _FRAME.append(np.clip(blurred_noise(np.random.default_rng(8), (120, 140)), 0, 255).astype(np.uint8))
    return _FRAME[0]


@st.composite
def track_calls(draw):
    kw = dict(template_size=draw(st.sampled_from([4, 8, 16])), search_radius_px=draw(st.sampled_from([1, 4, 8])))
    n = draw(st.integers(1, 4))
    points = [(draw(st.integers(20, 120)), draw(st.integers(20, 100))) for _ in range(n)]
    k = max(0, n + draw(st.sampled_from([0, 0, 0, -1, 1])))
    pred = [(draw(st.floats(-30, 170)), draw(st.floats(-30, 150))) for _ in range(k)]
    kind = draw(st.sampled_from(["frame", "frame", "stack"]))
    dtype = draw(st.sampled_from((np.uint8, np.uint16, np.float32, np.float64, np.int16, np.float16, bool)))
    cut = draw(st.sampled_from([None, (0, 0), (5, 0), (0, 7), (200, 200)]))
    return kw, points, np.array(pred).reshape(k, 2), kind, dtype, cut, draw(st.sampled_from(LAYOUTS))


@settings(max_examples=200, **FUZZ)
@given(track_calls())
def test_tracker_frame_step_never_crashes(call):
    """SSDTracker.track and track_windows: predictions of the wrong count or off the frame, frames cut to nothing,
    stacks of the wrong shape or dtype, any layout."""
    kw, points, pred, kind, dtype, cut, layout = call
    f = frame()

    def run():
        tr = SSDTracker(**kw)
        tr.select(f, points)
        if kind == "frame":
            img = f if cut is None else f[cut[0]:, cut[1]:]
            return tr.track(as_layout(img.astype(dtype), layout), pred)
        wins = tr.window_array(pred)
        stack = np.zeros((len(wins), int(wins[0, 3]), int(wins[0, 2])), dtype)
        if cut is not None:
            stack = stack[:, cut[0]:, cut[1]:]
        return tr.track_windows(as_layout(stack, layout), pred)

    def result():
        r = run()
        return r.positions, r.residuals, r.lost

    got, want = both(track_step, result)
    same_outcome(got, want)
