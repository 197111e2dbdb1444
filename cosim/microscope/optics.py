"""Microscope optics: magnification, resolution, depth of field and the defocus blur model.

Pure functions plus one frozen dataclass, :class:`Optics`. SI units throughout
(metres, radians); the paper's Table 1 quotes µm, which only the tests and the
edges convert to.

The paper's four configurations (Table 1) are in :func:`catalog`. Their total
magnifications are given directly in the paper; to also describe the optical
train of eq. (4), ``m = g c / (f_o' f_e')``, each catalog entry keeps the
standard tube length g = 160 mm, a projection eyepiece of f_e' = 25 mm imaging at
c = 50 mm, and the objective focal length that eq. (4) then requires,
``f_o' = g c / (m f_e')`` (16 mm at 20X down to 0.64 mm at 500X).

The effective sensor pitch is 87.5 µm (frame-grabber resampling included): Table 1's
step column, 218.75 µm for 50 px at 20X, implies an object-space pixel of 4.375 µm
at 20X, scaling as 1/m (see design.md).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field

import numpy as np

from microservo.controllers.projection import check_mount
from microservo.controllers.projection import magnification as _magnification_eq4
from microservo.cosim.paper_table import TABLE1
from microservo.errors import InputError

#: Wavelength used by Table 1 (green light), metres.
DEFAULT_WAVELENGTH_M = 0.55e-6
#: Effective sensor pixel pitch (s_x = s_y) implied by Table 1, metres.
DEFAULT_PIXEL_PITCH_M = 87.5e-6
#: Standard tube length g, metres.
DEFAULT_TUBE_LENGTH_M = 0.160
#: Projection eyepiece focal length f_e', metres.
DEFAULT_EYEPIECE_FOCAL_M = 0.025
#: Distance c from the eyepiece to its image (the sensor), metres.
DEFAULT_EYEPIECE_IMAGE_DISTANCE_M = 0.050
#: Sensor size (width, height), pixels.
DEFAULT_IMAGE_SIZE = (640, 480)
#: 1/7 mm: the eye's resolving distance in the final image, used by eq. (19), metres.
EYE_RESOLVING_DISTANCE_M = 1e-3 / 7.0
#: FWHM = 2 sqrt(2 ln 2) sigma for a Gaussian.
_FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))
#: Geometric defocus: a uniform blur disc of radius rho has per-axis sigma rho / 2.
GEOMETRIC_SIGMA_PER_RADIUS = 0.5



def _positive(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} = {value!r} is not a number; it must be a positive number") from None
    if not math.isfinite(v) or v <= 0.0:
        raise InputError(f"{name} = {value!r} is not allowed; it must be a finite number > 0")
    return v


def resolution(wavelength_m: float, numerical_aperture: float) -> float:
    """Lateral resolution ``R = λ / (2 NA)`` (metres).

    This is the form Table 1 uses (5.0, 0.98, 0.65, 0.65 µm at λ = 0.55 µm);
    Rayleigh's ``0.61 λ / NA`` would give 6.1, 1.2, 0.80, 0.80 µm and does not match it.
    """
    return _positive("wavelength_m", wavelength_m) / (2.0 * _positive("numerical_aperture", numerical_aperture))


def depth_of_field_microscope(wavelength_m: float, refractive_index: float,
                              numerical_aperture: float, magnification: float) -> float:
    """Depth of field of a microscope, eq. (19): ``Δ = λ0 n / (2 A²) + n / (7 m A)`` (metres).

    Parameters
    ----------
    wavelength_m : float
        λ0, wavelength in vacuum, metres.
    refractive_index : float
        n, refractive index of the medium between the object and the objective.
    numerical_aperture : float
        A, numerical aperture of the objective.
    magnification : float
        m, total magnification.

    Notes
    -----
    The first term is the wave-optical depth of field. The second is the geometric
    term: 1/7 mm is the eye's resolving distance in the *final image*, so eq. (19)
    is written with that term in millimetres (``n / (7 m A)`` mm). Here it is
    evaluated as ``n · (1e-3 m / 7) / (m A)`` so the result is in metres. With
    λ0 = 0.55 µm and n = 1 this gives Table 1's 220.8, 8.6, 3.3 and 2.2 µm.
    """
    lam = _positive("wavelength_m", wavelength_m)
    n = _positive("refractive_index", refractive_index)
    a = _positive("numerical_aperture", numerical_aperture)
    m = _positive("magnification", magnification)
    return lam * n / (2.0 * a * a) + n * EYE_RESOLVING_DISTANCE_M / (m * a)


def depth_of_field_pinhole(focus_distance_m: float, aperture_m: float, focal_length_m: float,
                           pixel_size_m: float) -> float:
    """Depth of field of a lens well approximated by a pinhole model, eq. (18) (metres).

    ``Δ = D a f (1 / (a f - p (D - f)) - 1 / (a f + p (D - f)))``

    Parameters
    ----------
    focus_distance_m : float
        D, distance at which the lens is focused, metres (D > f).
    aperture_m : float
        a, diameter of the lens aperture, metres.
    focal_length_m : float
        f, focal length of the lens, metres.
    pixel_size_m : float
        p, the smaller of the x and y pixel dimensions on the sensor, metres: the
        blur-circle diameter that is still taken as sharp.

    Notes
    -----
    The near and far limits of sharpness are ``D a f / (a f ± p (D - f))``; Δ is their
    difference. When ``p (D - f) >= a f`` the far limit is at infinity and a
    :class:`InputError` is raised (the depth of field is unbounded).
    """
    d = _positive("focus_distance_m", focus_distance_m)
    a = _positive("aperture_m", aperture_m)
    f = _positive("focal_length_m", focal_length_m)
    p = _positive("pixel_size_m", pixel_size_m)
    if d <= f:
        raise InputError(f"focus_distance_m = {d!r} is not allowed; it must exceed focal_length_m = {f!r}")
    near, far = a * f + p * (d - f), a * f - p * (d - f)
    if far <= 0.0:
        raise InputError(
            f"pixel_size_m = {p!r} is not allowed for this lens: p (D - f) >= a f, the depth of field "
            "extends to infinity (beyond the hyperfocal distance)")
    return d * a * f * (1.0 / far - 1.0 / near)


def aperture_half_angle(numerical_aperture: float, refractive_index: float = 1.0) -> float:
    """Half-angle θ of the objective's acceptance cone, ``NA = n sin θ`` (radians)."""
    a = _positive("numerical_aperture", numerical_aperture)
    n = _positive("refractive_index", refractive_index)
    if a >= n:
        raise InputError(f"numerical_aperture = {a!r} is not allowed; it must be in (0, refractive_index = {n!r})")
    return math.asin(a / n)


def diffraction_sigma(wavelength_m: float, numerical_aperture: float) -> float:
    """Standard deviation (metres, object space) of the in-focus Gaussian PSF.

    The in-focus PSF is a Gaussian whose full width at half maximum equals the
    resolution ``R = λ / (2 NA)``: ``σ_diff = R / (2 sqrt(2 ln 2)) ≈ 0.425 R``. (The
    best-fitting Gaussian to an Airy pattern has σ ≈ 0.21 λ/NA = 0.42 R, so the two
    readings of "width matches R" agree.)
    """
    return resolution(wavelength_m, numerical_aperture) / _FWHM_PER_SIGMA


def defocus_sigma(dz_m, wavelength_m: float, numerical_aperture: float, refractive_index: float = 1.0):
    """Standard deviation (metres, object space) of the defocus PSF at distance ``dz_m`` from focus.

    Geometric + diffraction model, a Gaussian of variance

    ``σ² = σ_diff² + (k |dz| tan θ)²``,  θ = asin(NA / n),  k = 1/2,

    where ``|dz| tan θ`` is the radius of the geometric blur disc of the marginal
    ray at distance dz from the focal plane, and k = 1/2 matches that uniform
    disc's per-axis second moment (ρ² / 4). σ_diff is :func:`diffraction_sigma`.
    Symmetric in dz; accepts scalars or arrays.
    """
    tan_theta = math.tan(aperture_half_angle(numerical_aperture, refractive_index))
    s0 = diffraction_sigma(wavelength_m, numerical_aperture)
    geo = GEOMETRIC_SIGMA_PER_RADIUS * np.abs(np.asarray(dz_m, dtype=float)) * tan_theta
    out = np.sqrt(s0 * s0 + geo * geo)
    return float(out) if out.ndim == 0 else out


def defocus_from_sigma(sigma_m, wavelength_m: float, numerical_aperture: float, refractive_index: float = 1.0):
    """The distance from focus ``|dz|`` (metres) at which :func:`defocus_sigma` is ``sigma_m``: its inverse,
    ``|dz| = sqrt(max(σ² - σ_diff², 0)) / (k tan θ)`` (0 for σ at or below σ_diff). Scalars or arrays."""
    tan_theta = math.tan(aperture_half_angle(numerical_aperture, refractive_index))
    s0 = diffraction_sigma(wavelength_m, numerical_aperture)
    s = np.asarray(sigma_m, dtype=float)
    out = np.sqrt(np.maximum(s * s - s0 * s0, 0.0)) / (GEOMETRIC_SIGMA_PER_RADIUS * tan_theta)
    return float(out) if out.ndim == 0 else out


@dataclass(frozen=True)
class Optics:
    """A microscope configuration: optical train, aperture and sensor.

    Construct with :meth:`from_magnification` (m given directly) or :meth:`from_train`
    (m from g, c, f_o', f_e' by eq. 4). The plain constructor takes every field and
    checks that they satisfy eq. (4).

    Attributes
    ----------
    name : str
    magnification : float
        Total linear magnification m, eq. (4).
    numerical_aperture : float
        A (NA), in (0, refractive_index).
    wavelength_m : float
        λ0, metres (0.55 µm).
    refractive_index : float
        n of the object medium (1.0, air).
    pixel_pitch_m : tuple of float
        Effective sensor pitch (s_x, s_y), metres.
    image_size : tuple of int
        Sensor size (width, height), pixels.
    tube_length_m, eyepiece_image_distance_m, objective_focal_m, eyepiece_focal_m : float
        g, c, f_o', f_e' of eq. (4), metres.
    camera_rotation_rad : float
        How the camera is turned on its mount: its image columns are the stage's +X
        turned by this angle, counter-clockwise as seen from above (0). Radians.
    camera_flip : str
        Mirror of the read-out after the rotation: "none", "horizontal" (columns
        reversed) or "vertical" (rows reversed), about the image centre. The mount's
        full convention is in :mod:`microservo.controllers.projection`.
    """

    name: str
    magnification: float
    numerical_aperture: float
    wavelength_m: float = DEFAULT_WAVELENGTH_M
    refractive_index: float = 1.0
    pixel_pitch_m: tuple[float, float] = (DEFAULT_PIXEL_PITCH_M, DEFAULT_PIXEL_PITCH_M)
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE
    tube_length_m: float = DEFAULT_TUBE_LENGTH_M
    eyepiece_image_distance_m: float = DEFAULT_EYEPIECE_IMAGE_DISTANCE_M
    objective_focal_m: float = field(default=float("nan"))
    eyepiece_focal_m: float = DEFAULT_EYEPIECE_FOCAL_M
    camera_rotation_rad: float = 0.0
    camera_flip: str = "none"

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        if not isinstance(self.name, str) or not self.name:
            raise InputError(f"name = {self.name!r} is not allowed; it must be a non-empty string")
        for k in ("magnification", "wavelength_m", "refractive_index", "tube_length_m",
                  "eyepiece_image_distance_m", "eyepiece_focal_m"):
            set_(k, _positive(k, getattr(self, k)))
        na = _positive("numerical_aperture", self.numerical_aperture)
        if na >= self.refractive_index:
            raise InputError(f"numerical_aperture = {na!r} is not allowed; it must be in "
                              f"(0, refractive_index = {self.refractive_index!r})")
        set_("numerical_aperture", na)
        try:
            sx, sy = self.pixel_pitch_m
        except (TypeError, ValueError):
            raise InputError(f"pixel_pitch_m = {self.pixel_pitch_m!r} is not allowed; it must be (s_x, s_y) "
                              "in metres, both > 0") from None
        set_("pixel_pitch_m", (_positive("pixel_pitch_m[0] (s_x)", sx), _positive("pixel_pitch_m[1] (s_y)", sy)))
        try:
            w, h = self.image_size
            ok = all(isinstance(v, int) or (float(v).is_integer()) for v in (w, h)) and int(w) >= 2 and int(h) >= 2
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise InputError(f"image_size = {self.image_size!r} is not allowed; it must be (width, height) "
                              "in pixels, integers >= 2")
        set_("image_size", (int(w), int(h)))
        rot, _ = check_mount(self.camera_rotation_rad, self.camera_flip, ("camera_rotation_rad", "camera_flip"))
        set_("camera_rotation_rad", rot)
        fo = self.objective_focal_m
        if fo is None or (isinstance(fo, float) and math.isnan(fo)):
            fo = self.tube_length_m * self.eyepiece_image_distance_m / (self.magnification * self.eyepiece_focal_m)
        fo = _positive("objective_focal_m", fo)
        set_("objective_focal_m", fo)
        m4 = _magnification_eq4(self.tube_length_m, self.eyepiece_image_distance_m, fo, self.eyepiece_focal_m)
        if abs(m4 - self.magnification) > 1e-9 * self.magnification:
            raise InputError(
                f"magnification = {self.magnification!r} is not allowed with this optical train: eq. (4) "
                f"g c / (f_o' f_e') gives {m4!r}; give consistent tube_length_m, eyepiece_image_distance_m, "
                "objective_focal_m, eyepiece_focal_m or leave objective_focal_m out")

    @classmethod
    def from_magnification(cls, name: str, magnification: float, numerical_aperture: float, **kwargs) -> "Optics":
        """Optics with total magnification m given directly; f_o' = g c / (m f_e') (eq. 4)."""
        kwargs.pop("objective_focal_m", None)
        return cls(name=name, magnification=_positive("magnification", magnification),
                   numerical_aperture=numerical_aperture, **kwargs)

    @classmethod
    def from_train(cls, name: str, tube_length_m: float, eyepiece_image_distance_m: float,
                   objective_focal_m: float, eyepiece_focal_m: float, numerical_aperture: float,
                   **kwargs) -> "Optics":
        """Optics from the optical train: ``m = g c / (f_o' f_e')`` (eq. 4), all lengths in metres."""
        g = _positive("tube_length_m", tube_length_m)
        c = _positive("eyepiece_image_distance_m", eyepiece_image_distance_m)
        fo = _positive("objective_focal_m", objective_focal_m)
        fe = _positive("eyepiece_focal_m", eyepiece_focal_m)
        return cls(name=name, magnification=_magnification_eq4(g, c, fo, fe), numerical_aperture=numerical_aperture,
                   tube_length_m=g, eyepiece_image_distance_m=c, objective_focal_m=fo, eyepiece_focal_m=fe,
                   **kwargs)

    @property
    def mount(self) -> dict:
        """The camera mount as the projection's keywords: ``{"rotation_rad": ..., "flip": ...}``
        (``project_part_points(..., **optics.mount)``)."""
        return {"rotation_rad": self.camera_rotation_rad, "flip": self.camera_flip}

    def without_mount(self) -> "Optics":
        """The same optics with the camera square on the stage (no rotation, no flip): what the
        datasheet gives, and what a controller that does not know the mount computes with."""
        if self.camera_rotation_rad == 0.0 and self.camera_flip == "none":
            return self
        return dataclasses.replace(self, camera_rotation_rad=0.0, camera_flip="none")

    @property
    def object_pixel_m(self) -> tuple[float, float]:
        """Object-space size of one pixel ``(s_x / m, s_y / m)``, metres (4.375 µm at 20X)."""
        return self.pixel_pitch_m[0] / self.magnification, self.pixel_pitch_m[1] / self.magnification

    @property
    def field_of_view_m(self) -> tuple[float, float]:
        """Object-space field of view (width, height), metres (2.8 mm × 2.1 mm at 20X)."""
        px, py = self.object_pixel_m
        return self.image_size[0] * px, self.image_size[1] * py

    @property
    def resolution_m(self) -> float:
        """``R = λ / (2 NA)``, metres (see :func:`resolution`)."""
        return resolution(self.wavelength_m, self.numerical_aperture)

    @property
    def depth_of_field_m(self) -> float:
        """Eq. (19) depth of field, metres (see :func:`depth_of_field_microscope`)."""
        return depth_of_field_microscope(self.wavelength_m, self.refractive_index, self.numerical_aperture,
                                         self.magnification)

    @property
    def aperture_half_angle_rad(self) -> float:
        """θ = asin(NA / n), radians."""
        return aperture_half_angle(self.numerical_aperture, self.refractive_index)

    def blur_sigma_m(self, dz_m):
        """Object-space PSF σ (metres) at distance ``dz_m`` from the focal plane (:func:`defocus_sigma`)."""
        return defocus_sigma(dz_m, self.wavelength_m, self.numerical_aperture, self.refractive_index)


def catalog() -> dict[str, Optics]:
    """The paper's four configurations (Table 1): ``{"20X": Optics, "100X": ..., "200X": ..., "500X": ...}``."""
    return dict(_catalog())


@functools.cache
def _catalog() -> dict[str, Optics]:
    """:func:`catalog`, made once (the optics are frozen: every caller may share them)."""
    return {name: Optics.from_magnification(name, float(row["total_magnification"]), row["numerical_aperture"])
            for name, row in TABLE1.items()}


def objective(name: str) -> Optics:
    """One catalog configuration by name ("20X", "100X", "200X", "500X")."""
    cat = catalog()
    if name not in cat:
        raise InputError(f"objective = {name!r} is not known; known objectives: {', '.join(cat)}")
    return cat[name]
