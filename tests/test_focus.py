"""Focus measures (microservo.cosim.vision.focus): closed forms, brute-force windows, the fft band and bad input."""
import cv2
import numpy as np
import pytest

from microservo.cosim.vision.focus import (
    METHODS,
    _fft_patch_energy,
    _rfft_band_weights,
    fft_band,
    focus_measure,
    focus_measure_patches,
    hann_window,
    optical_cutoff_cyc_per_px,
    region_focus_measure,
    upsample_patch_grid,
)
from microservo.errors import InputError


class _Optics:
    """Stand-in with the attributes the fft band needs (microservo.cosim.microscope.optics.Optics has them too)."""

    def __init__(self, na, wavelength_m=0.55e-6, object_pixel_m=(0.875e-6, 0.875e-6)):
        self.numerical_aperture = na
        self.wavelength_m = wavelength_m
        self.object_pixel_m = object_pixel_m


def _texture(shape=(96, 128), seed=0, corr=1.0):
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), corr)
    return (128 + 40 * t / t.std()).astype(np.float32)


@pytest.mark.parametrize("method", METHODS)
def test_every_measure_falls_monotonically_with_blur(method):
    tex = _texture()
    sigmas = [0.5, 1.0, 1.5, 2.5, 4.0]
    stack = np.stack([cv2.GaussianBlur(tex, (0, 0), s) for s in sigmas])
    f = focus_measure(stack, method, window_px=15)
    assert f.shape == stack.shape and f.dtype == np.float32
    means = f[:, 20:-20, 20:-20].mean(axis=(1, 2))
    # strictly decreasing: blur removes detail whatever the family of the measure
    assert np.all(np.diff(means) < 0), means
    # and per pixel the sharpest frame wins almost everywhere (window noise aside)
    assert (np.argmax(f, axis=0) == 0).mean() > 0.99


def test_fft_energy_obeys_parseval_with_the_full_band():
    # With every DFT bin in the band, the measure is exactly sum(h^2 (P - m)^2) / sum(h^2)
    rng = np.random.default_rng(1)
    w = 15
    patch = rng.uniform(0, 255, (w, w)).astype(np.float32)
    h = hann_window(w).astype(float)
    m = (h * patch).sum() / h.sum()
    expected = (h ** 2 * (patch - m) ** 2).sum() / (h ** 2).sum()
    got = float(_fft_patch_energy(patch, w, (0.0, 1.0)))
    assert got == pytest.approx(expected, rel=1e-5)  # float32 FFT rounding


def test_fft_of_a_sinusoid_inside_the_band_is_its_variance():
    # A cosine of amplitude A has variance A^2/2; Hann leakage outside a band that
    # contains the main lobe (+-2 bins) is below 1e-3 of the energy (sidelobes -31 dB)
    w, a, f0 = 31, 20.0, 0.25
    x = np.arange(w)
    patch = np.tile(100 + a * np.cos(2 * np.pi * f0 * x + 0.3), (w, 1)).astype(np.float32)
    got = float(_fft_patch_energy(patch, w, (0.1, 0.45)))
    assert got == pytest.approx(a * a / 2, rel=0.02)  # 2 %: the windowed cos^2 average over a non-integer period
    # a band that excludes f0 sees almost nothing
    assert float(_fft_patch_energy(patch, w, (0.35, 0.5))) < 0.01 * a * a / 2


def test_fft_white_noise_floor_is_sigma_squared_times_band_fraction():
    # E|DFT(h n)|^2 = sigma^2 sum(h^2) at every bin, so E[F] = sigma^2 * (bins in band) / w^2
    w, sigma = 15, 2.0
    rng = np.random.default_rng(2)
    img = rng.normal(100, sigma, (480, 640)).astype(np.float32)
    band = fft_band(w)
    pm = focus_measure_patches(img, "fft", window_px=w)
    frac = _rfft_band_weights(w, band).sum() / (w * w)
    # ~2900 patches, each a sum of ~150 chi^2 terms: the mean is within 2 %; the mean
    # removal takes away one degree of freedom of 225 (0.4 %)
    assert pm.values.mean() == pytest.approx(sigma ** 2 * frac, rel=0.03)


def test_optical_cutoff_limits_the_band():
    o100, o500 = _Optics(0.28), _Optics(0.42, object_pixel_m=(0.175e-6, 0.175e-6))
    assert optical_cutoff_cyc_per_px(o100) == pytest.approx(2 * 0.28 / 0.55 * 0.875)
    assert fft_band(15, o100) == pytest.approx((2 / 15, 0.5))  # 0.89 cyc/px: Nyquist binds
    assert fft_band(15, o500) == pytest.approx((2 / 15, 2 * 0.42 / 0.55 * 0.175))  # 0.267: the optics bind
    with pytest.raises(InputError, match="optical cutoff"):
        fft_band(15, o500, (0.1, 0.4))
    with pytest.raises(InputError, match="Nyquist"):
        fft_band(15, None, (0.1, 0.6))
    # a pattern at 0.4 cyc/px, beyond the 500X cutoff, is not counted
    x = np.arange(64)
    img = np.tile(128 + 30 * np.cos(2 * np.pi * 0.4 * x), (64, 1))
    assert focus_measure(img, "fft", window_px=15, optics=o500).max() < 1.0
    assert focus_measure(img, "fft", window_px=15).min() > 100.0


def _window_brute(img, w, fn):
    r = w // 2
    out = np.full(img.shape, np.nan)
    for i in range(r, img.shape[0] - r):
        for j in range(r, img.shape[1] - r):
            out[i, j] = fn(img[i - r:i + r + 1, j - r:j + r + 1])
    return out


def test_local_measures_match_brute_force_windows():
    img = _texture((30, 34), seed=3)
    w = 7
    r = w // 2
    inner = (slice(r + 1, -r - 1), slice(r + 1, -r - 1))  # away from the mirrored border
    var = _window_brute(img.astype(float), w, lambda p: p.var())
    np.testing.assert_allclose(focus_measure(img, "variance", window_px=w)[inner], var[inner], rtol=2e-4)
    nv = _window_brute(img.astype(float), w, lambda p: p.var() / p.mean())
    np.testing.assert_allclose(focus_measure(img, "normalized_variance", window_px=w)[inner], nv[inner], rtol=2e-4)
    i64 = img.astype(float)
    gx = np.zeros_like(i64)
    gy = np.zeros_like(i64)
    gx[1:-1, 1:-1] = ((i64[:-2, 2:] + 2 * i64[1:-1, 2:] + i64[2:, 2:]) - (i64[:-2, :-2] + 2 * i64[1:-1, :-2] + i64[2:, :-2]))
    gy[1:-1, 1:-1] = ((i64[2:, :-2] + 2 * i64[2:, 1:-1] + i64[2:, 2:]) - (i64[:-2, :-2] + 2 * i64[:-2, 1:-1] + i64[:-2, 2:]))
    ten = _window_brute(gx ** 2 + gy ** 2, w, np.mean)
    np.testing.assert_allclose(focus_measure(img, "tenengrad", window_px=w)[inner], ten[inner], rtol=2e-4)
    ml = np.zeros_like(i64)
    ml[1:-1, 1:-1] = (np.abs(2 * i64[1:-1, 1:-1] - i64[1:-1, :-2] - i64[1:-1, 2:])
                      + np.abs(2 * i64[1:-1, 1:-1] - i64[:-2, 1:-1] - i64[2:, 1:-1]))
    sml = _window_brute(ml, w, np.mean)
    np.testing.assert_allclose(focus_measure(img, "sml", window_px=w)[inner], sml[inner], rtol=2e-4)
    # rtol 2e-4: float32 box sums of ~50 terms of size ~1e4


def test_fft_per_patch_per_pixel_and_grid_are_consistent():
    img = _texture((64, 80), seed=4)
    w = 11
    pm = focus_measure_patches(img, "fft", window_px=w, stride_px=5)
    # patch (i, j) equals the direct measure of its pixels
    i, j = 3, 7
    patch = img[i * 5:i * 5 + w, j * 5:j * 5 + w]
    assert pm.values[0, i, j] == pytest.approx(float(_fft_patch_energy(patch, w, fft_band(w))), rel=1e-6)
    assert (pm.centre_rows_px[i], pm.centre_cols_px[j]) == (i * 5 + 5, j * 5 + 5)
    # the per-pixel map passes through the grid values at the patch centres
    full = upsample_patch_grid(pm, img.shape)[0]
    np.testing.assert_allclose(full[5:5 + 5 * pm.values.shape[1]:5, 5:5 + 5 * pm.values.shape[2]:5],
                               pm.values[0], rtol=1e-5)
    # stride 1 is the exact sliding window: equal to the patch values at every centre
    exact = focus_measure(img, "fft", window_px=w, stride_px=1)
    np.testing.assert_allclose(exact[5:-5, 5:-5], focus_measure_patches(img, "fft", window_px=w, stride_px=1).values[0],
                               rtol=1e-6)


def test_local_measures_per_patch_equal_per_pixel_at_centres():
    img = _texture((50, 60), seed=5)
    for method in ("tenengrad", "variance", "sml"):
        pm = focus_measure_patches(img, method, window_px=9, stride_px=4)
        full = focus_measure(img, method, window_px=9)
        np.testing.assert_array_equal(pm.values[0], full[4::4, 4::4][:pm.values.shape[1], :pm.values.shape[2]])


def test_region_measure_is_the_single_window_value():
    img = _texture((31, 31), seed=6)
    assert region_focus_measure(img, "fft") == pytest.approx(
        float(focus_measure_patches(img, "fft", window_px=31).values[0, 0, 0]), rel=1e-6)
    assert region_focus_measure(img, "variance") == pytest.approx(float(img.astype(float).var()), rel=1e-9)
    blurred = cv2.GaussianBlur(img, (0, 0), 2.0)
    for m in METHODS:
        assert region_focus_measure(img, m) > region_focus_measure(blurred, m)


def test_uniform_image_measures_zero():
    flat = np.full((40, 40), 77, np.uint8)
    for m in METHODS:
        assert np.abs(focus_measure(flat, m, window_px=9)).max() < 1e-3  # float32 rounding of 77^2 terms


def test_bad_input_is_named():
    a, b = np.zeros((20, 30)), np.zeros((20, 31))
    with pytest.raises(InputError, match="different sizes.*frame 1 is 31x20"):
        focus_measure([a, b], "variance")
    with pytest.raises(InputError, match="window_px=8"):
        focus_measure(a, "variance", window_px=8)
    with pytest.raises(InputError, match="window_px=41"):
        focus_measure(a, "variance", window_px=41)
    with pytest.raises(InputError, match="method='laplace'"):
        focus_measure(a, "laplace")
    with pytest.raises(InputError, match="NaN"):
        focus_measure(np.full((20, 20), np.nan), "variance", window_px=5)
    with pytest.raises(InputError, match="has 0 images"):
        focus_measure([], "variance")
    assert issubclass(InputError, ValueError)
