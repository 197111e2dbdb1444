"""The tracker's lean-path kernel (microservo.cosim.vision.lean_native, kernels/track_lean.c): its smoothing
gives cv2.GaussianBlur's bits, it refuses a setting where its bits differ, it follows the tracker's other
smoothing radii, and its library's cache key covers the sources it includes. (Its results against the
general path, for every frame dtype and both of its inputs: tests/test_fast_paths.py.)"""
from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest

from microservo.cosim.vision import lean_native
from microservo.cosim.vision.tracker import SSDTracker
from microservo.fmus import build, native


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32, np.float64])
def test_smoothing_gives_opencvs_bits_at_every_width(dtype):
    """Widths from 5 to 44 px: the whole blocks of eight, the pairs and the odd last column of OpenCV's
    row and column filters; sigmas across the 5-tap kernel's range; one window and several stacked."""
    rng = np.random.default_rng(31)
    top = 4095 if dtype == np.uint16 else 255
    for w in range(5, 45):
        n, h = 1 + w % 3, 5 + (7 * w) % 30
        sigma = (0.45, 0.6, 0.8)[w % 3]
        vals = rng.uniform(0, top, (n, h, w))
        stack = (np.round(vals) if np.dtype(dtype).kind == "u" else vals).astype(dtype)
        got = lean_native.windows(stack.reshape(n * h, w), np.arange(n, dtype=np.int64) * (h * w), h, w,
                                  lean_native.smoothing_taps(sigma, 2))
        want = cv2.GaussianBlur(stack.reshape(n * h, w).astype(np.float32), (5, 5), sigma,
                                borderType=cv2.BORDER_REFLECT_101).reshape(n, h, w)
        np.testing.assert_array_equal(got, want, err_msg=f"w={w} h={h} n={n} sigma={sigma}")
    assert lean_native.smoothing_usable(5, 40, 40, 0.8, 2, dtype)  # the tracker's setting, as checked in use


def test_windows_are_read_at_their_offsets_and_converted():
    rng = np.random.default_rng(32)
    frame = rng.integers(0, 4096, (60, 70)).astype(np.uint16)
    at = [(3, 5), (40, 11), (0, 0), (57, 39)]  # (x0, y0) of 13 x 21 windows
    offsets = np.array([y * 70 + x for x, y in at], np.int64)
    got = lean_native.windows(frame, offsets, 21, 13, None)
    want = np.stack([frame[y:y + 21, x:x + 13] for x, y in at]).astype(np.float32)
    np.testing.assert_array_equal(got, want)


def test_smoothing_refuses_a_setting_whose_bits_differ(monkeypatch):
    monkeypatch.setattr(lean_native.WINDOWS, "verdicts", {})
    monkeypatch.setattr(lean_native, "smooth_reference",
                        lambda *a, _f=lean_native.smooth_reference: np.nextafter(_f(*a), np.inf))
    assert not lean_native.smoothing_usable(5, 40, 40, 0.8, 2, np.uint8)
    assert "C smoothing" not in lean_native.status()
    assert not lean_native.smoothing_usable(5, 40, 40, 1.2, 3, np.uint8)  # a radius it does not implement
    assert not lean_native.smoothing_usable(5, 40, 40, 0.8, 2, np.int16)  # a dtype it does not read


def test_kernel_refuses_a_template_size_whose_bits_differ(monkeypatch):
    def other(*args, _ref=lean_native.reference):  # a "multi-call path" rounding every residual's last bit otherwise
        got = _ref(*args)
        return None if got is None else (got[0], np.nextafter(got[1], np.inf), got[2], got[3])

    monkeypatch.setattr(lean_native.TRACK, "verdicts", {})
    monkeypatch.setattr(lean_native, "reference", other)
    assert not lean_native.usable(16)
    assert "the multi-call path for template sizes (px) [16]" in lean_native.status()


def _texture(shift, seed=5, size=(120, 150)):
    g = np.random.default_rng(seed)
    spec = np.fft.fft2(g.normal(size=size))
    fy, fx = np.fft.fftfreq(size[0])[:, None], np.fft.fftfreq(size[1])[None, :]
    spec *= np.exp(-2 * (np.pi * 1.5) ** 2 * (fx ** 2 + fy ** 2))
    spec *= 40.0 / np.real(np.fft.ifft2(spec)).std()
    img = 128 + np.real(np.fft.ifft2(spec * np.exp(-2j * np.pi * (fx * shift[0] + fy * shift[1]))))
    return np.clip(np.round(img + g.normal(0, 2.0, size)), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("presmooth_px,modes", [(0.0, {0}), (0.4, {2}), (0.8, {0}), (1.2, {2})])
def test_lean_kernel_follows_the_smoothing_radius(monkeypatch, presmooth_px, modes):
    """No smoothing: the windows read as they are (mode 0, no taps); the 5-tap filter in C (mode 0); other
    radii smoothed by OpenCV and handed over (mode 2). Each the general path's results."""
    pts = np.array([[40.2, 35.0], [100.0, 40.6], [75.5, 80.1]])
    lean, plain = SSDTracker(presmooth_px=presmooth_px), SSDTracker(presmooth_px=presmooth_px)
    f0 = _texture((0, 0))
    lean.select(f0, pts)
    plain.select(f0, pts)
    plain._lean_on = False
    assert lean_native.usable(16), lean_native.status()  # checked first (its own calls are not counted)
    seen = []
    monkeypatch.setattr(lean_native.Plan, "run", lambda self, c, src, mode, _f=lean_native.Plan.run:
                        seen.append(mode) or _f(self, c, src, mode))
    for k, d in enumerate(((1.3, -0.4), (4.0, 2.5), (-2.2, 6.0))):
        f = _texture(d)
        pred = pts + d + (0.2 if k % 2 else 3.0)
        a, b = lean.track(f, predicted=pred), plain.track(f, predicted=pred)
        np.testing.assert_array_equal(a.positions, b.positions)
        np.testing.assert_array_equal(a.residuals, b.residuals)
    assert set(seen) == modes and lean.coarse_searches == plain.coarse_searches > 0


def test_library_key_covers_the_included_sources(tmp_path):
    cc = build.find_compiler()
    main, part = tmp_path / "main.c", tmp_path / "part.c"
    part.write_text("static int two(void) { return 2; }\n")
    main.write_text('#include "part.c"\n#include <math.h>\nint f(void) { return two(); }\n')
    first = native.library_path(main, cc)
    part.write_text("static int two(void) { return 3; }\n")
    assert native.library_path(main, cc) != first  # an included file changed: another library
    alone = tmp_path / "alone.c"
    alone.write_text("int g(void) { return 1; }\n")
    h = hashlib.sha256(alone.read_bytes())
    h.update(" ".join((cc, *build.CFLAGS, *build.LIBS)).encode())
    assert native.library_path(alone, cc).name == f"alone-{h.hexdigest()[:16]}.so"  # one file: the key as before


def test_a_copied_or_unpickled_tracker_uses_its_own_buffers():
    """The lean plan keeps its arrays' addresses: a deep copy or an unpickled tracker must take its own
    (the kernel would otherwise write into the original's buffers, or freed ones)."""
    import copy
    import pickle

    pts = np.array([[40.2, 35.0], [100.0, 40.6], [75.5, 80.1]])
    a = SSDTracker()
    a.select(_texture((0, 0)), pts)
    a.track(_texture((0.5, 0.3)), predicted=pts + 0.5)  # the plan made
    plan = a._lean_plan[1]
    assert plan is not False
    for b in (copy.deepcopy(a), pickle.loads(pickle.dumps(a))):
        other = b._lean_plan[1]
        assert other._args[3] == other.centres.ctypes.data != plan.centres.ctypes.data
        assert other._args[10] == other.out.ctypes.data != plan.out.ctypes.data
        before = plan.out.copy()
        f, pred = _texture((2.0, -1.0)), pts + (2.0, -1.0)
        rb, ra = b.track(f, predicted=pred), copy.deepcopy(a).track(f, predicted=pred)
        np.testing.assert_array_equal(rb.positions, ra.positions)
        np.testing.assert_array_equal(plan.out, before)  # the original's buffers untouched


@pytest.mark.parametrize("kw", [{"template_size": 8, "search_radius_px": 3}, {"template_size": 12},
                                {"template_size": 24, "search_radius_px": 12}, {"template_size": 16, "max_iterations": 4,
                                                                                "tolerance_px": 0.05},
                                {"template_size": 16, "presmooth_px": 0.5, "lk_first_residual": 20.0}])
def test_lean_kernel_is_the_general_path_across_settings(kw):
    """Other template sizes, search radii, iteration limits, tolerances, smoothing and acceptance settings:
    the lean kernel's results and state are the general path's, frame after frame."""
    size = (160, 200)
    f0 = _texture((0, 0), seed=9, size=size)
    lean, plain = SSDTracker(**kw), SSDTracker(**kw)
    pts = lean.select(f0, n=4)
    plain.select(f0, pts)
    plain._lean_on = False
    rng = np.random.default_rng(41)
    for k in range(8):
        d = rng.uniform(-4, 4, 2)
        f = _texture(d, seed=9, size=size)
        pred = pts + d + rng.uniform(-0.4, 0.4, 2) * (1 if k % 2 else 6)
        a, b = lean.track(f, predicted=pred), plain.track(f, predicted=pred)
        for name in ("positions", "residuals", "lost"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{name} {kw}")
        np.testing.assert_array_equal(lean.positions, plain.positions)
    assert lean._lean_plan[1] is not False and lean.coarse_searches == plain.coarse_searches
