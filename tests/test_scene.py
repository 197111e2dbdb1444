"""Scenes (procedural, from images) and image-sequence I/O."""
import numpy as np
import pytest
import tifffile

from microservo.cosim.microscope import scene
from microservo.cosim.output import images as imageio
from microservo.errors import InputError


def test_raster_grid_convention_and_range():
    col = scene.electrostatic_column()
    refl, h = col.raster((1e-6, 1e-6), (-50e-6, 40e-6), (80, 100))
    assert refl.shape == (80, 100) and refl.dtype == np.float32 and h is None
    assert 0.0 < refl.min() and refl.max() < 1.0  # logit-space texture never saturates
    x, y = scene.grid_coordinates((1e-6, 2e-6), (-50e-6, 40e-6), (3, 4))
    np.testing.assert_allclose(x.ravel(), [-50e-6, -49e-6, -48e-6, -47e-6])
    np.testing.assert_allclose(y.ravel(), [40e-6, 38e-6, 36e-6])


def test_central_bore_is_dark_and_lands_are_bright():
    refl, _ = scene.electrostatic_column().raster((0.5e-6, 0.5e-6), (-5e-6, 5e-6), (21, 21))
    land, _ = scene.electrostatic_column().raster((0.5e-6, 0.5e-6), (40e-6, 5e-6), (21, 21))  # r = 40..50 µm
    assert refl.mean() < 0.2 < 0.4 < land.mean()


def test_value_at_a_part_point_does_not_depend_on_the_window():
    col = scene.electrostatic_column(seed=3)
    d = 0.7e-6
    big, _ = col.raster((d, d), (-100e-6, 80e-6), (200, 300))
    # windows offset by multiples of 8 samples (as the camera's are): the same values up to OpenCV's
    # 1/32-cell interpolation grid in the texture, 2e-3 reflectance
    sub, _ = col.raster((d, d), (-100e-6 + 40 * d, 80e-6 - 56 * d), (60, 70))
    assert np.abs(big[56:116, 40:110] - sub).max() < 2e-3
    # any other offset: the smooth octaves' bicubic upsampling error, 2e-2 reflectance
    sub, _ = col.raster((d, d), (-100e-6 + 37 * d, 80e-6 - 51 * d), (60, 70))
    assert np.abs(big[51:111, 37:107] - sub).max() < 2e-2


def test_coarse_octave_evaluation_matches_full_resolution(monkeypatch):
    tex = scene.electrostatic_column().texture
    d = 0.4375e-6
    fast = tex.evaluate((d, d), (-100e-6, 80e-6), (256, 320))
    monkeypatch.setattr(scene, "_COARSE", 1)
    full = tex.evaluate((d, d), (-100e-6, 80e-6), (256, 320))
    # bicubic upsampling of octaves >= 8 coarse samples per cell: within 3 % of the texture's σ
    assert np.abs(fast - full).max() < 0.03 * full.std()


def test_texture_seed_changes_the_part():
    a, _ = scene.electrostatic_column(seed=0).raster((1e-6, 1e-6), (300e-6, 0.0), (64, 64))
    b, _ = scene.electrostatic_column(seed=1).raster((1e-6, 1e-6), (300e-6, 0.0), (64, 64))
    assert np.abs(a - b).mean() > 0.02


def test_file_serration_is_a_triangular_ridge_220_um_tall():
    ser = scene.file_serration()
    d = 2e-6
    refl, h = ser.raster((d, d), (-300e-6, 10e-6), (5, 301))
    assert h.shape == refl.shape
    x = -300e-6 + d * np.arange(301)
    np.testing.assert_allclose(h[2], 220e-6 * (1 - np.abs(x) / 300e-6), atol=1e-10)  # float32 heights
    assert h.max() == pytest.approx(220e-6, rel=1e-6) and h.min() == pytest.approx(0.0, abs=1e-9)
    # fine texture for focus at 100X: neighbouring 0.875 µm samples differ by several % reflectance
    fine, _ = ser.raster((0.875e-6, 0.875e-6), (0.0, 0.0), (64, 64))
    assert np.abs(np.diff(fine, axis=1)).mean() > 0.01


def test_bad_scene_parameters_name_the_field():
    with pytest.raises(InputError, match="pixel_m"):
        scene.electrostatic_column().raster((0.0, 1e-6), (0, 0), (4, 4))
    with pytest.raises(InputError, match="shape"):
        scene.uniform().raster((1e-6, 1e-6), (0, 0), (0, 4))
    with pytest.raises(InputError, match="height_m"):
        scene.file_serration(height_m=-1.0)
    with pytest.raises(InputError, match="reflectance"):
        scene.uniform(1.5)


def test_from_image_maps_pixels_to_part_coordinates(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (40, 60), dtype=np.uint8)
    hm = np.tile(np.arange(60, dtype=np.uint16) * 1000, (40, 1))
    imageio.write_image(tmp_path / "tex.png", img)
    imageio.write_image(tmp_path / "h.tif", hm)
    sc = scene.from_image(tmp_path / "tex.png", 2e-6, height_map_path=tmp_path / "h.tif", height_scale_m=50e-6)
    # image pixel (c, r) is the part point ((c - 29.5) s, -(r - 19.5) s): sample the image's own grid
    refl, h = sc.raster((2e-6, 2e-6), (-29.5 * 2e-6, 19.5 * 2e-6), (40, 60))
    np.testing.assert_allclose(refl, img / 255.0, atol=1e-5)  # bilinear at integer positions: exact
    np.testing.assert_allclose(h, hm / 65535.0 * 50e-6, atol=1e-11)
    with pytest.raises(InputError, match="shape"):
        imageio.write_image(tmp_path / "small.png", img[:10])
        scene.from_image(tmp_path / "tex.png", 2e-6, height_map_path=tmp_path / "small.png")


def test_read_frames_folder_in_natural_name_order(tmp_path):
    frames = [np.full((5, 7), v, np.uint8) for v in (10, 20, 30)]
    for name, f in zip(("f2.png", "f10.png", "f1.png"), frames):
        imageio.write_image(tmp_path / name, f)
    (tmp_path / "notes.txt").write_text("ignored")
    got = imageio.read_frames(tmp_path)
    assert [int(f[0, 0]) for f in got] == [30, 10, 20]  # f1, f2, f10


def test_read_frames_multipage_tiff_and_write_roundtrip(tmp_path):
    frames = [np.random.default_rng(i).integers(0, 65535, (6, 9), dtype=np.uint16) for i in range(4)]
    imageio.write_frames(tmp_path / "seq.tif", frames)
    got = imageio.read_frames(tmp_path / "seq.tif")
    assert len(got) == 4 and all(np.array_equal(a, b) for a, b in zip(frames, got))
    imageio.write_frames(tmp_path / "pngs", [f.astype(np.uint8) for f in frames])
    got = imageio.read_frames(tmp_path / "pngs")
    assert all(np.array_equal(a.astype(np.uint8), b) for a, b in zip(frames, got))
    assert not [p for p in tmp_path.rglob(".*")]  # atomic writes leave no temporary files


def test_read_frames_colour_is_converted_to_grey(tmp_path):
    rgb = np.zeros((4, 4, 3), np.uint8)
    rgb[..., 1] = 200  # pure green
    tifffile.imwrite(tmp_path / "c.tif", rgb, photometric="rgb")
    (grey,) = imageio.read_frames(tmp_path / "c.tif")
    assert grey.shape == (4, 4) and int(grey[0, 0]) == round(0.587 * 200)  # BT.601 luma


def test_read_frames_errors(tmp_path):
    with pytest.raises(InputError, match="no such"):
        imageio.read_frames(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no image files"):
        imageio.read_frames(empty)
    bad = tmp_path / "bad"
    bad.mkdir()
    imageio.write_image(bad / "a.png", np.zeros((4, 4), np.uint8))
    (bad / "b.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="b.png"):
        imageio.read_frames(bad)
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    imageio.write_image(mixed / "a.png", np.zeros((4, 4), np.uint8))
    imageio.write_image(mixed / "b.png", np.zeros((4, 5), np.uint8))
    with pytest.raises(InputError, match=r"b.png.*5×4"):
        imageio.read_frames(mixed)
    with pytest.raises(InputError, match="suffix"):
        imageio.write_image(tmp_path / "x.jpg", np.zeros((4, 4), np.uint8))
