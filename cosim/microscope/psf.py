"""The incoherent defocus PSF of a circular pupil: its OTF from the defocused pupil's autocorrelation.

The objective's pupil, in object-space spatial frequency ``ν`` (cycles per metre), is
the disc ``|ν| <= NA / λ`` carrying the defocus phase of the angular spectrum,

.. math:: P(ν; dz) = \\mathrm{circ}(|ν| λ / \\mathrm{NA}) \\exp(2 π i\\, dz \\sqrt{(n/λ)^2 - |ν|^2}),

(exact for any NA: a plane wave of transverse frequency ``ν`` advances by that phase
over ``dz``; the marginal ray's slope is ``tan θ``, θ = asin(NA/n), the geometric
blur of :func:`microservo.cosim.microscope.optics.defocus_sigma`). The amplitude PSF is
the Fourier transform of ``P``, the intensity PSF its squared modulus, and the optical
transfer function (OTF) the autocorrelation of ``P`` normalised to 1 at ``ν = 0``:

.. math:: \\mathrm{OTF}(f; dz) = \\int P(ν + f/2) P^*(ν - f/2)\\, dν \\,/\\, \\int |P|^2 dν,

real (the PSF is centrosymmetric), radially symmetric, zero beyond the incoherent cutoff
``2 NA / λ``, and the same for ``+dz`` and ``-dz``. In focus the PSF is the Airy pattern
``[2 J_1(v) / v]^2``, ``v = 2 π NA r / λ``, whose first zero is at ``r = 0.61 λ / NA``.

:func:`radial_otf` computes the OTF's radial profile numerically: the pupil sampled on a
square grid fine enough for the defocus phase (at most a quarter wave per sample at the
rim) and zero-padded to twice its diameter, one FFT to the amplitude PSF, its modulus
squared, one inverse FFT back (the autocorrelation, without wrap-around); the profile is
the ``f_y = 0`` row. Profiles are cached per (dz, λ, NA, n).

Units: metres, cycles per metre; PSF images sum to 1.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from microservo.errors import InputError

__all__ = ["radial_otf", "otf", "psf_image", "airy_first_zero_m", "PUPIL_MIN_SAMPLES"]

#: Fewest pupil samples across the pupil's radius (the disc's edge on the grid).
PUPIL_MIN_SAMPLES = 48
#: Most pupil samples across the radius (a defocus of about 300 λ/NA² at the default rule).
PUPIL_MAX_SAMPLES = 1024


def airy_first_zero_m(wavelength_m: float, numerical_aperture: float) -> float:
    """Radius of the in-focus Airy pattern's first zero, ``0.61 λ / NA`` (exactly ``j_{1,1} λ / (2 π NA)``), m."""
    return 3.8317059702075125 * wavelength_m / (2.0 * math.pi * numerical_aperture)


def _check(wavelength_m, numerical_aperture, refractive_index):
    lam, na, n = float(wavelength_m), float(numerical_aperture), float(refractive_index)
    if not (lam > 0 and math.isfinite(lam)):
        raise InputError(f"wavelength_m = {wavelength_m!r} is not allowed; it must be a finite number > 0")
    if not (n > 0 and math.isfinite(n)):
        raise InputError(f"refractive_index = {refractive_index!r} is not allowed; it must be a finite number > 0")
    if not (0 < na < n):
        raise InputError(f"numerical_aperture = {numerical_aperture!r} is not allowed; it must be in "
                         f"(0, refractive_index = {n!r})")
    return lam, na, n


def pupil_samples(dz_m: float, wavelength_m: float, numerical_aperture: float,
                  refractive_index: float = 1.0) -> int:
    """Pupil samples across the radius: the defocus phase's slope at the rim, ``2 π |dz| tan θ`` rad per
    cycle/m, kept under π/2 rad per sample, and at least :data:`PUPIL_MIN_SAMPLES`."""
    lam, na, n = _check(wavelength_m, numerical_aperture, refractive_index)
    tan_t = na / math.sqrt(n * n - na * na)
    need = 4.0 * abs(float(dz_m)) * tan_t * na / lam
    return int(min(PUPIL_MAX_SAMPLES, max(PUPIL_MIN_SAMPLES, math.ceil(need))))


@lru_cache(maxsize=256)
def _radial_otf_cached(dz_m: float, lam: float, na: float, n: float) -> tuple[np.ndarray, np.ndarray]:
    import scipy.fft  # deliberate lazy import: a run with the Gaussian PSF never needs it (0.3-0.5 s a process)

    nr = pupil_samples(dz_m, lam, na, n)
    step = (na / lam) / nr  # cycles/m per pupil sample
    m = scipy.fft.next_fast_len(4 * nr + 4)
    k = np.fft.fftfreq(m, 1.0 / m)  # integer frequency indices, FFT order
    nu2 = ((k[:, None] ** 2 + k[None, :] ** 2) * step * step)
    inside = nu2 <= (na / lam) ** 2 * (1 + 1e-12)
    phase = 2.0 * math.pi * dz_m * (np.sqrt(np.maximum((n / lam) ** 2 - nu2, 0.0)) - n / lam)
    pupil = np.where(inside, np.exp(1j * phase), 0.0)
    amp = scipy.fft.fft2(pupil)
    psf = (amp.real ** 2 + amp.imag ** 2)
    acf = scipy.fft.ifft2(psf)
    row = acf[0, :m // 2 + 1].real
    prof = np.clip(row / row[0], -1.0, 1.0)
    f = np.arange(len(prof)) * step
    cut = 2.0 * na / lam
    prof = np.where(f <= cut, prof, 0.0)
    f.setflags(write=False)
    prof.setflags(write=False)
    return f, prof


def radial_otf(dz_m: float, wavelength_m: float, numerical_aperture: float,
               refractive_index: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The defocused pupil's OTF along a radius (module docstring).

    Parameters
    ----------
    dz_m : float
        Distance from the focal plane, object space, metres (sign irrelevant).
    wavelength_m, numerical_aperture, refractive_index : float
        λ (metres), NA and the object medium's n.

    Returns
    -------
    f : ndarray
        Radial frequencies, cycles per metre, from 0 past the cutoff ``2 NA / λ``.
    otf : ndarray
        The OTF at ``f`` (1 at 0, 0 beyond the cutoff; read-only, cached).
    """
    lam, na, n = _check(wavelength_m, numerical_aperture, refractive_index)
    dz = abs(float(dz_m))
    if not math.isfinite(dz):
        raise InputError(f"dz_m = {dz_m!r} is not allowed; it must be a finite number of metres")
    dz = float(np.float32(dz))  # one cache entry per float32-distinct defocus
    return _radial_otf_cached(dz, lam, na, n)


def otf(fx, fy, dz_m: float, wavelength_m: float, numerical_aperture: float, refractive_index: float = 1.0):
    """The OTF at object-space frequencies ``(fx, fy)`` (cycles/m, broadcast), by linear interpolation of
    :func:`radial_otf` in ``|f|``; float64."""
    f, prof = radial_otf(dz_m, wavelength_m, numerical_aperture, refractive_index)
    r = np.hypot(np.asarray(fx, float), np.asarray(fy, float))
    return np.interp(r, f, prof, right=0.0)


def psf_image(dz_m: float, wavelength_m: float, numerical_aperture: float, pixel_m: float, size: int,
              refractive_index: float = 1.0) -> np.ndarray:
    """The intensity PSF sampled at ``pixel_m`` on a ``size x size`` grid centred on sample
    ``size // 2`` (float64, sums to 1).

    It is the inverse DFT of the OTF on the grid's frequencies, i.e. the PSF itself when
    the grid's Nyquist frequency ``1 / (2 pixel_m)`` is above the cutoff ``2 NA / λ`` and the
    grid holds the PSF (otherwise the periodic, band-limited copy of it).
    """
    size = int(size)
    if size < 3:
        raise InputError(f"size = {size!r} is not allowed; it must be an integer >= 3")
    p = float(pixel_m)
    if not (p > 0 and math.isfinite(p)):
        raise InputError(f"pixel_m = {pixel_m!r} is not allowed; it must be a finite number > 0")
    fr = np.fft.fftfreq(size, p)
    h = otf(fr[None, :], fr[:, None], dz_m, wavelength_m, numerical_aperture, refractive_index)
    img = np.real(np.fft.ifft2(h))
    img = np.fft.fftshift(img)  # the origin to sample size // 2
    return img / img.sum()
