"""The fast paths of depth from focus and of the height-map render compute what the
plain paths compute, bit for bit: depth_maps against depth_from_focus_reference (the previous
implementation), the shared noise draws and texture energy against the per-measure ones, the
counted median against np.median, and the camera's rectangle-wise blend of blur levels (and its
resampling kept across a focal stack, its rasters and levels shared across cameras) against
_blend_levels_reference and fresh cameras. The fft measure's separable transform is not bitwise its
FFT reference (focus_measure_fft_reference): the tests at the end bound it at float32 rounding, and the
depth maps made from the two."""
from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest
from reference import blend_levels_reference, depth_from_focus_reference, focus_measure_fft_reference

from microservo.cosim.loop.focal_stack import synthetic_focal_stack
from microservo.cosim.microscope import camera as camera_mod
from microservo.cosim.microscope import scene as scene_mod
from microservo.cosim.microscope.camera import Camera
from microservo.cosim.microscope.optics import objective
from microservo.cosim.vision import depth as depth_mod
from microservo.cosim.vision import focus as focus_mod
from microservo.cosim.vision.depth import INTERPOLATIONS, depth_from_focus, depth_maps, stack_model, stack_shared
from microservo.cosim.vision.focus import (
    METHODS,
    _integer_median,
    fft_band,
    focus_measure,
    focus_noise,
    image_noise_sigma,
    noise_probe,
    texture_centroid_offset,
    texture_energy,
)

W = 15


def assert_same_map(a, b):
    """Every field of two DepthMaps equal, arrays bit for bit (NaN where NaN, the sign of zeros)."""
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            assert np.array_equal(x, y, equal_nan=True), f.name
            if x.dtype.kind == "f":
                assert np.array_equal(np.signbit(x), np.signbit(y)), f.name
        elif isinstance(x, float) and np.isnan(x):
            assert np.isnan(y), f.name
        else:
            assert x == y, f.name


@pytest.fixture(scope="module")
def stack():
    """A seeded synthetic stack of a slope with a step (second focus peaks at the step), a flat zero
    patch (every measure 0 there: ties) and a bright saturated corner."""
    rng = np.random.default_rng(4)
    h, w = 96, 128
    cols = np.arange(w)[None, :]
    depth = 20e-6 + 0.6e-6 * cols + np.zeros((h, 1))
    depth[:, 70:] += 60e-6  # a step: windows across it see two foci
    z = np.cumsum(np.r_[0.0, rng.uniform(7.5e-6, 9.5e-6, 19)])  # 20 frames, uneven steps
    fs = synthetic_focal_stack(depth, z, seed=3)
    frames = fs.frames.copy()
    frames[:, 5:30, 5:35] = 0  # textureless black: measures exactly 0
    frames[:, 70:90, 100:120] = 255
    return frames, z


@pytest.mark.parametrize("method", METHODS)
def test_depth_maps_equal_the_reference_bit_for_bit(stack, method):
    frames, z = stack
    f = focus_measure(frames, method, window_px=W)
    model = stack_model(frames, method, measures=f, window_px=W)
    for kw in ({"border_px": W // 2, **model}, {"border_px": 0}, {"border_px": W // 2, "noise": model["noise"]},
               {"border_px": 3, "noise": model["noise"], "min_contrast": 1.5, "min_confidence": 3.0}):
        maps = depth_maps(f, z, method=method, **kw)
        assert list(maps) == list(INTERPOLATIONS)
        for it in INTERPOLATIONS:
            ref = depth_from_focus_reference(f, z, it, method=method, **kw)
            assert_same_map(maps[it], ref)
            assert_same_map(depth_from_focus(f, z, it, method=method, **kw), ref)
        if "noise" in kw:  # the walk for second peaks was exercised where the curves have two foci
            assert ref.confidence is not None


def test_second_peaks_are_found_and_match(stack):
    frames, z = stack
    f = focus_measure(frames, "variance", window_px=W)
    noise = stack_model(frames, "variance", measures=f, window_px=W)["noise"]
    new = depth_maps(f, z, ("gaussian",), method="variance", border_px=W // 2, noise=noise)["gaussian"]
    ref = depth_from_focus_reference(f, z, "gaussian", method="variance", border_px=W // 2, noise=noise)
    inner = np.zeros(f.shape[1:], bool)
    inner[W // 2:-(W // 2), W // 2:-(W // 2)] = True
    second = inner & (ref.peak_index > 0) & (ref.peak_index < len(z) - 1) & (ref.confidence == 0)
    assert second.sum() > 20  # the step gives curves with a second focus: the check means something
    assert np.array_equal(new.confidence, ref.confidence)


def test_detail_false_keeps_depth_and_reliability(stack):
    frames, z = stack
    f = focus_measure(frames, "fft", window_px=W)
    model = stack_model(frames, "fft", measures=f, window_px=W)
    full = depth_maps(f, z, method="fft", border_px=W // 2, **model)
    lean = depth_maps(f, z, method="fft", border_px=W // 2, detail=False, **model)
    for it in INTERPOLATIONS:
        assert np.array_equal(full[it].depth_m, lean[it].depth_m, equal_nan=True)
        assert np.array_equal(full[it].reliable, lean[it].reliable)
        assert np.array_equal(full[it].depth_all_m, lean[it].depth_all_m, equal_nan=True)
        assert lean[it].sigma_all_m is None and lean[it].contrast is None
    # a contrast criterion keeps the contrast
    lean_c = depth_maps(f, z, ("argmax",), method="fft", detail=False, min_contrast=2.0, **model)["argmax"]
    ref_c = depth_from_focus_reference(f, z, "argmax", method="fft", min_contrast=2.0, **model)
    assert np.array_equal(lean_c.contrast, ref_c.contrast) and np.array_equal(lean_c.reliable, ref_c.reliable)


def test_depth_maps_rejects_an_unknown_interpolation(stack):
    frames, z = stack
    f = focus_measure(frames, "variance", window_px=W)
    with pytest.raises(Exception, match="interpolation='cubic'"):
        depth_maps(f, z, ("gaussian", "cubic"))
    assert list(depth_maps(f, z, "argmax")) == ["argmax"]


def test_shared_noise_draws_and_texture_give_the_same_model(stack):
    frames, _ = stack
    shared = stack_shared(frames)
    for m in METHODS:
        f = focus_measure(frames, m, window_px=W)
        a = stack_model(frames, m, measures=f, window_px=W)
        b = stack_model(frames, m, measures=f, window_px=W, shared=shared)
        assert a["noise"] == b["noise"]
        assert all(np.array_equal(x, y) for x, y in zip(a["centroid_offset_px"], b["centroid_offset_px"]))
    # a probe is a function of the stack and the seed
    p1, p2 = noise_probe(frames, seed=2), noise_probe(frames, seed=2)
    assert np.array_equal(p1.noisy, p2.noisy) and p1.generator().random() == p2.generator().random()
    assert focus_noise(frames, "sml", seed=2) == focus_noise(frames, "sml", probe=p1)
    e = texture_energy(frames)
    assert all(np.array_equal(x, y) for x, y in zip(texture_centroid_offset(frames, "fft", window_px=W),
                                                     texture_centroid_offset(frames, "fft", window_px=W, energy=e)))


def test_a_workspace_kept_across_measures_gives_the_same_maps(stack):
    """depth_maps(workspace=) reusing the slope fit's arrays from measure to measure (as Figure 6 does) and
    across frame sizes: every map bit for bit the reference's."""
    frames, z = stack
    ws = {}
    for fr in (frames, frames[:, :80, :112], frames):
        for method in ("fft", "variance", "sml"):
            f = focus_measure(fr, method, window_px=W)
            model = stack_model(fr, method, measures=f, window_px=W)
            maps = depth_maps(f, z, method=method, border_px=W // 2, workspace=ws, **model)
            for it in INTERPOLATIONS:
                assert_same_map(maps[it], depth_from_focus_reference(f, z, it, method=method, border_px=W // 2,
                                                                     **model))


def _increments_above_before(base, again, threshold, rng, n_max, chunk=1 << 15):
    """focus._increments_above as it was (float64 copies of both chunks, 0.5 (b + a) >= threshold)."""
    parts = []
    for s0 in range(0, base.size, chunk):
        a, b = again[s0:s0 + chunk].astype(np.float64), base[s0:s0 + chunk].astype(np.float64)
        parts.append(np.flatnonzero(0.5 * (b + a) >= threshold) + s0)
    keep = np.concatenate(parts) if parts else np.empty(0, np.intp)
    if keep.size > n_max:
        keep = keep[rng.choice(keep.size, n_max, replace=False)]
    a, b = again[keep].astype(np.float64), base[keep].astype(np.float64)
    return 0.5 * (b + a), a - b


def test_increments_above_are_the_previous_selection_bit_for_bit():
    rng = np.random.default_rng(11)
    base = (rng.gamma(0.7, 40.0, 300_001) * rng.choice([1e-3, 1.0, 1e4], 300_001)).astype(np.float32)
    again = (base * rng.uniform(0.5, 1.5, base.size)).astype(np.float32)
    again[:50] = base[:50] = 0.0  # zeros, and sums exactly at the threshold below
    again[50:60], base[50:60] = np.float32(3.0), np.float32(5.0)
    for thr in (4.0, 0.0, float(np.median(base)), 3e5, 1e-30, float("inf")):
        for n_max in (10, 40_000, 10**9):
            old = _increments_above_before(base, again, thr, np.random.default_rng(5), n_max, chunk=4099)
            new = focus_mod._increments_above(base, again, thr, np.random.default_rng(5), n_max, chunk=4099)
            assert all(x.dtype == y.dtype and np.array_equal(x, y) for x, y in zip(old, new)), (thr, n_max)
    # the bins' stable order by bytes (a radix sort) is the one by int64
    which = rng.integers(0, 48, 200_003)
    assert np.array_equal(np.argsort(which, kind="stable"), np.argsort(which.astype(np.uint8), kind="stable"))


def test_masked_copy_and_nanmean_are_numpys():
    rng = np.random.default_rng(2)
    mask = (rng.random((37, 53)) < 0.3).astype(np.uint8)
    for dtype in (np.uint8, np.uint16, np.int64, np.float32, np.float64):
        dst = (rng.standard_normal((37, 53)) * 50).astype(dtype)
        src = (rng.standard_normal((37, 53)) * 50).astype(dtype)
        src[0, :5] = -0.0 if dtype in (np.float32, np.float64) else src[0, :5]
        want = dst.copy()
        np.copyto(want, src, where=mask.view(bool))
        depth_mod._copy_where(dst, src, mask)
        assert np.array_equal(dst.view(np.uint8), want.view(np.uint8)), dtype
    for n in (1, 7, 129, 1000, 100_003):
        x = rng.standard_normal(n) * 1e-5 + 3e-4
        assert depth_mod._nanmean(x) == np.nanmean(x)
        x[1::3] = np.nan  # some NaN (none in a 1-sample array)
        assert np.array_equal(depth_mod._nanmean(x), np.nanmean(x), equal_nan=True)


def test_counted_median_is_np_median():
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 10, 11, 4096, 4097):
        for top in (1, 3, 1000, 60000):
            v = rng.integers(0, top, n).astype(np.float32)
            assert _integer_median(v) == float(np.median(v))
    frames = rng.integers(0, 256, (4, 40, 50)).astype(np.uint8)
    floats = frames.astype(np.float32)  # the float path (np.median); integer frames floor at 1/sqrt(12)
    assert image_noise_sigma(frames) == max(image_noise_sigma(floats), 1 / np.sqrt(12.0))


# --------------------------------------------------------------------------- render

O100 = objective("100X")
ZS = -235e-6 + np.arange(0, 30, 4) * O100.depth_of_field_m


def blends(cam, pose, blocks):
    m_window, z, _ = cam._frame_state(pose)
    return [(cam._blend_levels(m_window.copy(), z, *b), blend_levels_reference(cam, m_window.copy(), z, *b))
            for b in blocks]


@pytest.mark.parametrize("angle, theta, psf", [(0.0, 0.0, "gaussian"), (0.6, 0.0, "gaussian"),
                                               (0.0, 0.02, "gaussian"), (0.0, 0.0, "pupil")])
@pytest.mark.slow
def test_blend_equals_the_reference_bit_for_bit(angle, theta, psf):
    cam = Camera(O100, scene_mod.file_serration(ridge_angle_rad=angle), seed=1, psf=psf)
    blocks = [(0, 0, cam.width, cam.height), (10, 20, 48, 48), (600, 400, 40, 80)]
    zs = ZS if psf == "gaussian" else ZS[::3]
    for z in zs:
        for new, ref in blends(cam, (1e-6, -2e-6, float(z), theta), blocks):
            assert new.dtype == ref.dtype == np.float32
            assert np.array_equal(new, ref)  # the bound: 0 (the same pixels)


@pytest.mark.slow
def test_a_stack_through_one_camera_equals_the_plain_path():
    """The resampled levels kept across frames, and the rasters and levels shared between cameras,
    do not change a pixel: a stack (Z moves, then X) through a camera whose window another camera
    blurred already equals the same stack through a camera with nothing cached or shared and the
    reference blend. (A frame depends on the window the camera rasterized for its first frame, so the
    two replay the same poses.)"""
    poses = [(0.0, 0.0, float(z), 0.0) for z in ZS[:4]] + [(3e-7, 0.0, float(ZS[3]), 0.0),
                                                           (3e-7, 1e-7, float(ZS[2]), 0.0)]
    first = Camera(O100, scene_mod.file_serration(), seed=4)
    first.render(poses[0], 0)
    cam = Camera(O100, scene_mod.file_serration(), seed=3)
    frames = [cam.render(p, k) for k, p in enumerate(poses)]
    assert cam._levels is first._levels  # the second camera of the window blurred nothing itself
    scene_mod._RASTERS.clear()
    camera_mod._SHARED_WINDOWS.clear()
    plain = Camera(O100, scene_mod.file_serration(), seed=3)
    plain._blend_levels = lambda *a: blend_levels_reference(plain, *a)
    plain._level_store = lambda refl: ([refl], camera_mod.OrderedDict())
    for k, p in enumerate(poses):
        assert np.array_equal(plain.render(p, k), frames[k])
    assert plain._levels is not cam._levels


def test_raster_cache_returns_copies_of_the_same_raster():
    s = scene_mod.file_serration(seed=2)
    args = ((1e-6, 1e-6), (-50e-6, 40e-6), (64, 80))
    scene_mod._RASTERS.clear()
    r1, h1 = s.raster(*args)
    r2, h2 = scene_mod.file_serration(seed=2).raster(*args)  # a hit: a copy of the kept raster
    assert not np.shares_memory(r1, r2) and not np.shares_memory(r2, next(iter(scene_mod._RASTERS.values()))[0])
    scene_mod._RASTERS.clear()
    r3, h3 = s.raster(*args)
    assert np.array_equal(r2, r3) and np.array_equal(h2, h3) and r2.max() > 0
    r4, _ = scene_mod.file_serration(seed=3).raster(*args)  # another texture seed: another raster
    assert not np.array_equal(r4, r3)
    assert scene_mod.uniform(0.5).cache_key() is None


# --------------------------------------------------------------------------- the fft measure's transform

#: The separable real transform (focus._fft_grid_stack) against the FFT of every patch (the reference):
#: float32 sums in another order. Measured on the fixture and on Figure 6's 100X stacks: at most 9e-6
#: relative (the reference's own error against a float64 computation is 6-7e-6, the new one's 5-6e-6).
#: A uniform window that is not 0 (the saturated corner) measures a rounding residue in both, below
#: ``(1e-6 max grey)^2``; an exactly zero window measures exactly 0 in both.
FFT_RTOL = 2e-5


def fft_atol(frames) -> float:
    return (1e-6 * float(np.max(frames))) ** 2


@pytest.mark.parametrize("stride", [None, 1, 4])
def test_fft_measure_is_the_reference_to_float32_rounding(stack, stride):
    frames, _ = stack
    new = focus_measure(frames, "fft", window_px=W, stride_px=stride)
    ref = focus_measure_fft_reference(frames, window_px=W, stride_px=stride)
    assert new.dtype == ref.dtype == np.float32 and new.shape == ref.shape
    zero = ref == 0
    assert zero.any() and np.array_equal(new == 0, zero)  # the black patch: exactly 0 in both (ties)
    np.testing.assert_allclose(new[~zero], ref[~zero], rtol=FFT_RTOL, atol=fft_atol(frames))
    assert np.max(np.abs(new - ref)[ref > 1e-3] / ref[ref > 1e-3]) <= FFT_RTOL  # the textured windows
    assert not np.array_equal(new, ref)  # not the bits: the bound above is what holds


def test_fft_measure_other_windows_and_bands():
    rng = np.random.default_rng(8)
    img = (rng.normal(120, 25, (3, 61, 83))).astype(np.float32)
    for w, band in ((5, (0.0, 0.5)), (9, (0.05, 0.3)), (31, None), (15, (0.0, 0.5))):
        new = focus_measure(img, "fft", window_px=w, band_cyc_per_px=band)
        ref = focus_measure_fft_reference(img, window_px=w, band_cyc_per_px=band)
        np.testing.assert_allclose(new, ref, rtol=FFT_RTOL, atol=fft_atol(img))
    flat = np.full((2, 40, 50), 77.0, np.float32)
    # a uniform window: a rounding residue, as the reference's (0 only where the window is 0)
    assert focus_measure(flat, "fft", window_px=15).max() <= fft_atol(flat)
    assert focus_measure_fft_reference(flat, window_px=15).max() <= fft_atol(flat)


def test_fft_depth_maps_match_the_reference_measure(stack):
    """The maps from the new measure and from the reference measure: the same reliable pixels and peak
    frames, depths within 1e-5 of a step (Figure 6's stacks: 3e-6 of Δ at most)."""
    frames, z = stack
    new = focus_measure(frames, "fft", window_px=W)
    ref = focus_measure_fft_reference(frames, window_px=W)
    step = float(np.min(np.diff(z)))
    for kw in ({"border_px": W // 2}, {"border_px": W // 2, "noise": stack_model(frames, "fft", measures=ref,
                                                                                  window_px=W)["noise"]}):
        a = depth_maps(new, z, method="fft", **kw)
        b = depth_maps(ref, z, method="fft", **kw)
        for it in INTERPOLATIONS:
            same = a[it].reliable == b[it].reliable
            assert same.mean() >= 0.999, it
            assert (a[it].peak_index == b[it].peak_index).mean() >= 0.999, it
            both = a[it].reliable & b[it].reliable
            assert both.sum() > 1000
            assert np.max(np.abs(a[it].depth_m[both] - b[it].depth_m[both])) <= 1e-5 * step, it


@pytest.mark.parametrize("w", [5, 7, 15, 17, 31])
def test_fft_kernel_gives_the_numpy_sums_bits(w):
    """The compiled fft grid (native/src/fft_grid.c) against _fft_grid_sums, the numpy definition of its sums:
    the same bits, for windows on its fast path (m <= 16 coefficients) and its general one, strides from 1 to
    a whole window, uneven frame sizes, a zero and a flat frame."""
    from microservo.native import fft_grid

    assert fft_grid.available()
    rng = np.random.default_rng([21, w])
    stack = rng.normal(110, 35, (4, w + 29, w + 41)).astype(np.float32)
    stack[1] = 0.0
    stack[2, : w + 5] = 64.0
    for s in (1, 2, max(1, w // 2), w):
        for band in (fft_band(w), (0.0, 0.5)):
            got = focus_mod._fft_grid_stack(stack, w, s, band)
            want = focus_mod._fft_grid_sums(stack, w, s, band)
            assert got.dtype == np.float32 and np.array_equal(got, want), (s, band)
    assert (got[1] == 0).all() and got[0].min() > 0


def test_fft_grid_is_the_blas_products_to_float32_rounding(stack):
    """The grid's fixed-order sums against float32 BLAS products of the same transform
    (reference.fft_grid_blas), on the fixture's 100X stack: within 1e-6 relative of the
    largest value (Figure 6's outputs moved in their 8th significant digit)."""
    from reference import fft_grid_blas

    frames, _ = stack
    arr = np.ascontiguousarray(frames, dtype=np.float32)
    band = fft_band(W)
    new = focus_mod._fft_grid_stack(arr, W, W // 2, band)
    old = fft_grid_blas(arr, W, W // 2, band)
    assert np.max(np.abs(new - old)) <= 1e-6 * np.max(old)
    assert np.array_equal(new == 0, old == 0)


@pytest.mark.parametrize("threads", [2, 3])
def test_fft_measure_is_the_same_on_any_number_of_threads(threads):
    """The fft measure's frames shared among threads (frame_threads: OpenCV's thread count) give the one
    thread's numbers bit for bit, with frames left over (5 frames on 2 or 3 threads) and a stride grid."""
    import cv2

    rng = np.random.default_rng(14)
    stack = (rng.random((5, 61, 83)) * 255).astype(np.float32)
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(1)
        assert focus_mod.frame_threads() == 1
        one = focus_mod.focus_measure(stack, "fft", window_px=9, stride_px=2)
        cv2.setNumThreads(threads)
        assert focus_mod.frame_threads() == min(threads, os.cpu_count())
        many = focus_mod.focus_measure(stack, "fft", window_px=9, stride_px=2)
    finally:
        cv2.setNumThreads(before)
    assert many.dtype == np.float32 and np.array_equal(one, many)
    assert np.all(one[:, 4:-4, 4:-4] > 0)  # a textured stack: every window has band energy


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("k", [7, 30])
def test_upper_median_on_threads_is_numpys_selection(threads, k):
    """The contrast's upper median, its row blocks shared among threads: np.partition's K // 2-th value of
    every curve bit for bit, with ties and an odd and an even number of frames."""
    import cv2

    rng = np.random.default_rng(k)
    f = rng.integers(0, 50, (k, 37, 53)).astype(np.float32)  # many equal values
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(threads)
        got = depth_mod._upper_median(f)
    finally:
        cv2.setNumThreads(before)
    assert np.array_equal(got, np.partition(f, k // 2, axis=0)[k // 2])
