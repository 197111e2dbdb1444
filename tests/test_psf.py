"""The pupil defocus PSF (microservo.cosim.microscope.psf): the Airy pattern, the circular OTF, defocus symmetry."""
import math

import numpy as np
import pytest
from scipy.special import j1

from microservo.cosim.microscope import psf
from microservo.cosim.microscope.optics import objective
from microservo.errors import InputError

LAM = 0.55e-6


@pytest.mark.parametrize("na", [0.055, 0.28, 0.42])
def test_in_focus_psf_is_the_airy_pattern_with_its_first_zero_at_0_61_lambda_over_na(na):
    p = 0.02 * LAM / na  # fine sampling: Nyquist 25 NA/λ, far above the cutoff 2 NA/λ
    n = 301
    img = psf.psf_image(0.0, LAM, na, p, n)
    assert img.sum() == pytest.approx(1.0)
    c = n // 2
    r = (np.arange(n) - c) * p
    row = img[c] / img[c, c]
    v = 2 * math.pi * na * np.abs(r) / LAM
    airy = np.where(v > 0, (2 * j1(v) / np.where(v > 0, v, 1.0)) ** 2, 1.0)
    # the band-limited Airy pattern on a finite grid: within 0.3 % of the peak everywhere on the axis
    assert np.max(np.abs(row - airy)) < 3e-3
    zero = psf.airy_first_zero_m(LAM, na)
    assert zero == pytest.approx(0.61 * LAM / na, rel=2e-3)
    k = int(np.argmin(row[c:c + int(1.3 * zero / p)]))
    assert abs(k * p - zero) <= p  # the first minimum of the computed PSF, within one sample
    assert row[c + k] < 1e-3


def test_in_focus_otf_is_the_circular_pupils_autocorrelation():
    na = 0.28
    f, otf = psf.radial_otf(0.0, LAM, na)
    s = f / (2 * na / LAM)
    inside = s < 1
    exact = (2 / math.pi) * (np.arccos(s[inside]) - s[inside] * np.sqrt(1 - s[inside] ** 2))
    # a disc of 48 samples on a square grid: its area and edge to a few parts in a thousand
    np.testing.assert_allclose(otf[inside], exact, atol=6e-3)
    assert otf[0] == 1.0 and np.all(otf[~inside] == 0.0)


@pytest.mark.parametrize("dz_um", [2.0, 10.0, 40.0])
def test_defocus_is_symmetric_and_never_beats_focus(dz_um):
    na = 0.28
    f0, o0 = psf.radial_otf(0.0, LAM, na)
    fp, op = psf.radial_otf(dz_um * 1e-6, LAM, na)
    fm, om = psf.radial_otf(-dz_um * 1e-6, LAM, na)
    np.testing.assert_array_equal(op, om)
    np.testing.assert_array_equal(fp, fm)
    # Hopkins: an aberration-free pupil's defocused OTF is at most the in-focus one, at every frequency
    at = np.interp(fp, f0, o0)
    assert np.all(np.abs(op) <= at + 5e-3)
    a = psf.psf_image(dz_um * 1e-6, LAM, na, 0.1e-6, 255)
    b = psf.psf_image(-dz_um * 1e-6, LAM, na, 0.1e-6, 255)
    np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(a, a[::-1, ::-1], atol=1e-12)  # centrosymmetric


def test_far_from_focus_the_light_fills_the_geometric_blur_disc():
    o = objective("100X")
    dz = 60e-6
    rho = dz * math.tan(o.aperture_half_angle_rad)  # marginal-ray radius, 17.5 µm
    p = 0.25e-6
    n = 241
    img = psf.psf_image(dz, o.wavelength_m, o.numerical_aperture, p, n)
    c = n // 2
    yy, xx = (np.mgrid[0:n, 0:n] - c) * p
    r = np.hypot(xx, yy)
    # all but the diffraction fringes (about a wavelength / NA wide) inside the disc; its centre
    # about as bright as a uniform disc's, which holds (1/2)^2 of the light within rho / 2
    assert img[r <= 1.25 * rho].sum() > 0.95
    assert img[r <= 0.5 * rho].sum() == pytest.approx(0.25, abs=0.06)
    # its per-axis second moment is the disc's rho^2 / 4: the Gaussian model's geometric term
    var = float((img * xx ** 2).sum())
    assert math.sqrt(var) == pytest.approx(rho / 2, rel=0.05)


def test_bad_arguments_name_the_field():
    with pytest.raises(InputError, match="numerical_aperture"):
        psf.radial_otf(0.0, LAM, 1.2)
    with pytest.raises(InputError, match="wavelength_m"):
        psf.radial_otf(0.0, -1.0, 0.3)
    with pytest.raises(InputError, match="dz_m"):
        psf.radial_otf(float("nan"), LAM, 0.3)
    with pytest.raises(InputError, match="size"):
        psf.psf_image(0.0, LAM, 0.3, 1e-7, 2)
