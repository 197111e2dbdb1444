"""Optics: eq. (4) train, eqs. (18)/(19), resolution, the defocus PSF model and Table 1."""
import csv
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from microservo.controllers.projection import magnification
from microservo.cosim.microscope import optics
from microservo.cosim.microscope.optics import Optics
from microservo.errors import InputError

# a copy of ../shared/paper/table1.csv, kept in the repo so this test always runs
# (tests/test_paper_table.py checks the copy against the shared original when it is there)
TABLE1 = Path(__file__).resolve().parent / "data" / "table1.csv"


def _half_unit(text: str) -> float:
    """Half a unit in the last printed digit of a table entry: the table's rounding."""
    decimals = len(text.split(".")[1]) if "." in text else 0
    return 0.5 * 10.0 ** -decimals


@pytest.fixture(scope="module")
def table1():
    with TABLE1.open(newline="") as fh:
        return {row["objective"]: row for row in csv.DictReader(fh)}


def test_catalog_matches_table1_magnification_and_na(table1):
    cat = optics.catalog()
    assert list(cat) == ["20X", "100X", "200X", "500X"]
    for name, row in table1.items():
        assert cat[name].magnification == float(row["total_magnification"])
        assert cat[name].numerical_aperture == float(row["numerical_aperture"])


def test_table1_resolution_and_depth_of_field_to_rounding(table1):
    for name, row in table1.items():
        o = optics.objective(name)
        r_um, d_um = o.resolution_m * 1e6, o.depth_of_field_m * 1e6
        # the table prints R and Δ to 0.1 µm: agreement to half a unit in that digit (+ float slack)
        assert abs(r_um - float(row["resolution_um"])) <= _half_unit(row["resolution_um"]) + 1e-9, name
        assert abs(d_um - float(row["depth_of_field_um"])) <= _half_unit(row["depth_of_field_um"]) + 1e-9, name


def test_table1_step_and_repeatability(table1):
    for name, row in table1.items():
        o = optics.objective(name)
        px_um = o.object_pixel_m[0] * 1e6
        step_um = int(row["step_px"]) * px_um
        rep_um = 2 * px_um  # the controller deadband: 2 pixels
        if name == "100X":
            # The printed 100X row (43.21 µm, 1.73 µm) is inconsistent with the others: 4.375 µm / 5 * 50 px
            # = 43.75 µm, and with m = 100 eq. (19) gives the printed Δ = 8.6 µm, so m = 100 is right and
            # we assert the consistent value; the printed one is within its 1.3 % discrepancy (1.25 %).
            assert step_um == pytest.approx(43.75, abs=1e-9)
            assert rep_um == pytest.approx(1.75, abs=1e-9)
            assert abs(step_um / float(row["step_um"]) - 1) < 0.013
            assert abs(rep_um / float(row["repeatability_um"]) - 1) < 0.013
            continue
        assert abs(step_um - float(row["step_um"])) <= _half_unit(row["step_um"]) + 1e-9, name
        assert abs(rep_um - float(row["repeatability_um"])) <= _half_unit(row["repeatability_um"]) + 1e-9, name


def test_eq19_second_term_is_in_millimetres():
    # 20X: λ n / (2 A²) = 0.55 µm / (2 · 0.055²) = 90.909 µm; n / (7 m A) = 1 / 7.7 mm = 129.870 µm
    d = optics.depth_of_field_microscope(0.55e-6, 1.0, 0.055, 20.0)
    assert d == pytest.approx(90.909e-6 + 129.870e-6, rel=1e-5)  # rel 1e-5: the hand values' 5 digits
    # doubling n doubles both terms
    assert optics.depth_of_field_microscope(0.55e-6, 2.0, 0.055, 20.0) == pytest.approx(2 * d, rel=1e-12)


def test_resolution_is_lambda_over_2na_not_rayleigh():
    assert optics.resolution(0.55e-6, 0.28) == pytest.approx(0.55e-6 / 0.56, rel=1e-15)
    assert optics.resolution(0.55e-6, 0.28) != pytest.approx(0.61 * 0.55e-6 / 0.28, rel=0.05)


def _blur_diameter(u, d, a, f):
    """Thin lens focused at d: blur-circle diameter on the sensor of a point at distance u."""
    v_sensor = f * d / (d - f)
    v_point = f * u / (u - f)
    return a * abs(v_point - v_sensor) / v_point


def test_eq18_is_the_span_where_the_thin_lens_blur_circle_is_below_a_pixel():
    d, a, f, p = 0.5, 0.01, 0.025, 10e-6
    near = brentq(lambda u: _blur_diameter(u, d, a, f) - p, f * 1.0001, d)
    far = brentq(lambda u: _blur_diameter(u, d, a, f) - p, d, 100.0)
    # 1e-9 relative: brentq's default tolerance on a well-conditioned root
    assert optics.depth_of_field_pinhole(d, a, f, p) == pytest.approx(far - near, rel=1e-9)


def test_eq18_beyond_hyperfocal_is_refused():
    with pytest.raises(InputError, match="pixel_size_m"):
        optics.depth_of_field_pinhole(100.0, 0.001, 0.05, 1e-3)


def test_train_eq4_and_catalog_focal_lengths():
    o = Optics.from_train("x", 0.160, 0.050, 0.004, 0.025, 0.28)
    assert o.magnification == pytest.approx(magnification(0.160, 0.050, 0.004, 0.025), rel=1e-15)
    assert o.magnification == pytest.approx(80.0, rel=1e-12)
    for o in optics.catalog().values():  # f_o' = g c / (m f_e'): 16 mm at 20X
        assert o.objective_focal_m == pytest.approx(0.160 * 0.050 / (o.magnification * 0.025), rel=1e-12)
    assert optics.objective("20X").objective_focal_m == pytest.approx(0.016, rel=1e-12)
    assert optics.objective("20X").field_of_view_m[0] == pytest.approx(2.8e-3, rel=1e-12)
    assert optics.objective("500X").field_of_view_m[0] == pytest.approx(112e-6, rel=1e-12)


@pytest.mark.parametrize("kwargs, field", [
    (dict(numerical_aperture=1.0), "numerical_aperture"),
    (dict(numerical_aperture=-0.1), "numerical_aperture"),
    (dict(wavelength_m=0.0), "wavelength_m"),
    (dict(pixel_pitch_m=(87.5e-6, -1.0)), "pixel_pitch_m"),
    (dict(image_size=(640.5, 480)), "image_size"),
    (dict(magnification=float("nan")), "magnification"),
    (dict(objective_focal_m=0.001), "magnification"),
])
def test_bad_optics_name_the_field(kwargs, field):
    base = dict(name="t", magnification=20.0, numerical_aperture=0.055)
    base.update(kwargs)
    with pytest.raises(InputError, match=field):
        Optics(**base)


def test_unknown_objective_lists_the_known_ones():
    with pytest.raises(InputError) as exc:
        optics.objective("50X")
    for name in ("20X", "100X", "200X", "500X"):
        assert name in str(exc.value)


def test_defocus_psf_model():
    o = optics.objective("100X")
    s0 = o.blur_sigma_m(0.0)
    # in focus the Gaussian's FWHM equals R
    assert 2 * math.sqrt(2 * math.log(2)) * s0 == pytest.approx(o.resolution_m, rel=1e-12)
    dz = np.array([-50e-6, -8.6e-6, 8.6e-6, 50e-6])
    s = o.blur_sigma_m(dz)
    assert s[0] == pytest.approx(s[3], rel=1e-15) and s[1] == pytest.approx(s[2], rel=1e-15)
    assert s[1] < s[0]
    # far from focus σ -> |dz| tan(asin NA) / 2 (the blur disc's second moment)
    far = o.blur_sigma_m(1e-2)
    assert far == pytest.approx(0.5 * 1e-2 * math.tan(math.asin(0.28)), rel=1e-6)  # σ_diff²/σ² ≈ 1e-7


# ---------------------------------------------------------------- your own objective and camera
def _build(*overrides):
    from microservo.cosim import components, scenario
    return components.build_optics(scenario.load(None, list(overrides)))


def test_custom_objective_from_the_magnification_closed_forms():
    o = _build("optics.magnification=50", "optics.numerical_aperture=0.2", "optics.wavelength_um=0.6",
               "camera.pixel_pitch_um=6.5", "camera.width_px=1024", "camera.height_px=768")
    assert (o.name, o.magnification, o.numerical_aperture, o.image_size) == ("custom", 50.0, 0.2, (1024, 768))
    assert o.resolution_m == pytest.approx(0.6e-6 / (2 * 0.2), rel=1e-15)
    # eq. 19: 0.6 µm / (2 · 0.04) = 7.5 µm; (1/7 mm) / (50 · 0.2) = 14.2857 µm
    assert o.depth_of_field_m == pytest.approx(7.5e-6 + 1e-3 / 7 / 10, rel=1e-12)
    assert o.object_pixel_m == pytest.approx((0.13e-6, 0.13e-6), rel=1e-12)
    assert o.field_of_view_m == pytest.approx((1024 * 0.13e-6, 768 * 0.13e-6), rel=1e-12)


def test_custom_objective_from_the_lens_data_is_eq4():
    o = _build("optics.numerical_aperture=0.4", "optics.tube_length_mm=200", "optics.eyepiece_image_distance_mm=60",
               "optics.objective_focal_mm=2", "optics.eyepiece_focal_mm=20")
    m = 0.200 * 0.060 / (0.002 * 0.020)  # eq. 4: g c / (f_o' f_e') = 300
    assert o.magnification == pytest.approx(m, rel=1e-12) and m == pytest.approx(300.0, rel=1e-12)
    assert (o.tube_length_m, o.eyepiece_image_distance_m, o.objective_focal_m, o.eyepiece_focal_m) == \
        pytest.approx((0.2, 0.06, 0.002, 0.02), rel=1e-12)
    assert o.resolution_m == pytest.approx(0.55e-6 / 0.8, rel=1e-15)
    assert o.depth_of_field_m == pytest.approx(0.55e-6 / (2 * 0.16) + 1e-3 / 7 / (300 * 0.4), rel=1e-12)


@pytest.mark.parametrize("name", ["20X", "100X", "200X", "500X"])
def test_catalog_objective_with_the_default_camera_is_the_catalog_entry(name):
    assert _build(f"optics.objective={name}") == optics.objective(name)
    # the wavelength applies to a catalog objective too: R scales with it, m and NA stay
    o = _build(f"optics.objective={name}", "optics.wavelength_um=0.45")
    ref = optics.objective(name)
    assert (o.magnification, o.numerical_aperture) == (ref.magnification, ref.numerical_aperture)
    assert o.resolution_m == pytest.approx(ref.resolution_m * 0.45 / 0.55, rel=1e-12)


def test_camera_mount_and_without_mount():
    o = _build("camera.rotation_deg=90", "camera.flip=vertical")
    assert o.camera_rotation_rad == pytest.approx(math.pi / 2, rel=1e-15) and o.camera_flip == "vertical"
    assert o.mount == {"rotation_rad": o.camera_rotation_rad, "flip": "vertical"}
    assert o.without_mount() == optics.objective("100X")
    plain = optics.objective("100X")
    assert plain.without_mount() is plain
    with pytest.raises(InputError, match="camera_flip = 'sideways'"):
        Optics(name="t", magnification=20.0, numerical_aperture=0.055, camera_flip="sideways")
    with pytest.raises(InputError, match="camera_rotation_rad"):
        Optics(name="t", magnification=20.0, numerical_aperture=0.055, camera_rotation_rad=float("inf"))
