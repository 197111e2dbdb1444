"""``microservo track``: CSV rows from a recorded sequence, clear errors with exit status 2."""
import csv
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest
import tifffile

from microservo.analysis.cli import main
from microservo.analysis.cli.track import parse_features
from microservo.errors import InputError

H, W = 120, 160
SHIFTS = [(0.0, 0.0), (0.6, -0.4), (1.9, 0.7), (3.2, 2.5)]  # (d_col, d_row) per frame, px
FEATURES = [(50.0, 40.0), (110.5, 60.0), (80.0, 85.2)]


def sequence(seed=3):
    """Frames of a seeded band-limited periodic texture moved exactly by SHIFTS, sigma = 2 noise."""
    rng = np.random.default_rng(seed)
    spec = np.fft.fft2(rng.normal(size=(H, W)))
    fy, fx = np.fft.fftfreq(H)[:, None], np.fft.fftfreq(W)[None, :]
    spec *= np.exp(-2 * (np.pi * 1.5) ** 2 * (fx ** 2 + fy ** 2))
    spec *= 40.0 / np.real(np.fft.ifft2(spec)).std()
    frames = []
    for dx, dy in SHIFTS:
        img = 128 + np.real(np.fft.ifft2(spec * np.exp(-2j * np.pi * (fx * dx + fy * dy))))
        img += rng.normal(0, 2.0, img.shape)
        frames.append(np.clip(np.round(img), 0, 255).astype(np.uint8))
    return frames


def feature_arg(points=FEATURES):
    return ";".join(f"{x},{y}" for x, y in points)


def read_rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def frames():
    return sequence()


@pytest.fixture
def tiff(tmp_path, frames):
    path = tmp_path / "rec.tif"
    tifffile.imwrite(path, np.stack(frames), photometric="minisblack")
    return path


def test_writes_one_row_per_frame_and_feature(tiff, tmp_path, capsys):
    out = tmp_path / "tracks.csv"
    assert main(["track", str(tiff), "--features", feature_arg(), "--out", str(out)]) == 0
    rows = read_rows(out)
    assert list(rows[0]) == ["frame", "feature", "x_px", "y_px", "residual", "lost"]
    assert [(int(r["frame"]), int(r["feature"])) for r in rows] == [(k, j) for k in range(4) for j in range(3)]
    xy = np.array([[float(r["x_px"]), float(r["y_px"])] for r in rows]).reshape(4, 3, 2)
    truth = np.array(FEATURES)[None] + np.array(SHIFTS)[:, None]
    np.testing.assert_array_equal(xy[0], FEATURES)  # frame 0: the given positions
    # sigma = 2 noise on a 16x16 template of ~13 grey/px gradients: ~0.015 px per coordinate;
    # 0.06 px is 4 sigma for any single one of these 18 coordinates.
    np.testing.assert_allclose(xy, truth, atol=0.06)
    assert all(r["lost"] == "0" for r in rows)
    # Floor 2 sigma^2 / (4 pi 0.8^2) = 1.0 grey^2 (two sigma = 2 noises after the 0.8 px
    # pre-smoothing) plus bilinear interpolation error at these fractional shifts (measured 1.8-6.8).
    resid = [float(r["residual"]) for r in rows[3:]]
    assert 0.8 < min(resid) and max(resid) < 12.0
    out_text = capsys.readouterr().out
    assert "frames_lost" in out_text and "4 frames, 3 features" in out_text
    assert not list(tmp_path.glob(".tracks.csv.*"))  # no temporary file left behind


def test_folder_of_pngs_in_natural_name_order(tmp_path, frames):
    folder = tmp_path / "seq"
    folder.mkdir()
    for k, f in enumerate(frames):
        cv2.imwrite(str(folder / f"f{k}.png"), f)
    out = tmp_path / "t.csv"
    assert main(["track", str(folder), "--features", feature_arg(FEATURES[:1]), "--out", str(out),
                 "--template-size", "12", "--search-radius", "5"]) == 0
    rows = read_rows(out)
    assert len(rows) == 4
    last = rows[-1]
    assert abs(float(last["x_px"]) - (50 + 3.2)) < 0.06 and abs(float(last["y_px"]) - (40 + 2.5)) < 0.06


def test_lost_feature_is_flagged(tmp_path, frames):
    # A feature the 2-px search cannot follow once the sequence jumps by 30 px.
    jumped = [frames[0], np.roll(frames[0], 30, axis=1)]
    path = tmp_path / "jump.tif"
    tifffile.imwrite(path, np.stack(jumped), photometric="minisblack")
    out = tmp_path / "t.csv"
    assert main(["track", str(path), "--features", feature_arg(FEATURES[:1]), "--out", str(out),
                 "--search-radius", "2", "--lost-residual", "200"]) == 0
    assert read_rows(out)[-1]["lost"] == "1"


@pytest.mark.parametrize("features, expected", [
    ("50,40;oops", "item 1 'oops' is not a pair"),
    ("", "no feature given"),
    ("50,40;500,40", r"feature 1 at \(500, 40\) px is outside the 160x120 frame"),
    ("3,40", r"feature 0 at \(3.00, 40.00\) px is too close to the border"),
])
def test_bad_features_are_user_errors(tiff, tmp_path, capsys, features, expected):
    assert main(["track", str(tiff), "--features", features, "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("microservo: error:") and "Traceback" not in err
    assert re.search(expected, err), err
    assert not (tmp_path / "x.csv").exists()


def test_flat_template_and_missing_path(tmp_path, capsys):
    flat = np.full((3, H, W), 77, np.uint8)
    path = tmp_path / "flat.tif"
    tifffile.imwrite(path, flat, photometric="minisblack")
    assert main(["track", str(path), "--features", "80,60", "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert "feature 0 at (80.00, 60.00) px has too little texture" in err and "min_texture" in err
    assert main(["track", str(tmp_path / "nope"), "--features", "80,60", "--out", str(tmp_path / "x.csv")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_console_exit_status_is_2_without_traceback(tmp_path):
    out = subprocess.run([sys.executable, "-m", "microservo", "track", str(tmp_path / "missing.tif"),
                          "--features", "1,2", "--out", str(tmp_path / "o.csv")], capture_output=True, text=True)
    assert out.returncode == 2
    assert "does not exist" in out.stderr and "Traceback" not in out.stderr


def test_parse_features():
    np.testing.assert_array_equal(parse_features(" 1.5, 2 ;3e1,-4;"), [[1.5, 2.0], [30.0, -4.0]])
    with pytest.raises(InputError, match="item 0"):
        parse_features("1;2")


def test_zncc_tracks_a_sequence_under_a_changing_lamp(tmp_path, capsys):
    lit = [f if k == 0 else np.clip(np.round(f.astype(float) * g + o), 0, 255).astype(np.uint8)
           for k, (f, g, o) in enumerate(zip(sequence(), (1.0, 1.2, 0.85, 1.1), (0.0, -12.0, 9.0, 4.0)))]
    path = tmp_path / "lamp.tif"
    tifffile.imwrite(path, np.stack(lit), photometric="minisblack")
    truth = np.array(FEATURES)[None] + np.array(SHIFTS)[:, None]
    out = {}
    for match in ("ssd", "zncc"):
        out[match] = tmp_path / f"{match}.csv"
        assert main(["track", str(path), "--features", feature_arg(), "--out", str(out[match]), "--match", match]) == 0
    z = read_rows(out["zncc"])
    xy = np.array([[float(r["x_px"]), float(r["y_px"])] for r in z]).reshape(4, 3, 2)
    assert all(r["lost"] == "0" for r in z)
    np.testing.assert_allclose(xy, truth, atol=0.06)  # the steady lamp's bound
    s = read_rows(out["ssd"])
    xs = np.array([[float(r["x_px"]), float(r["y_px"])] for r in s]).reshape(4, 3, 2)
    assert any(r["lost"] == "1" for r in s) or np.abs(xs - truth).max() > 0.06
    capsys.readouterr()
    assert main(["track", str(path), "--features", feature_arg(), "--out", str(tmp_path / "x.csv"),
                 "--match", "ncc"]) == 2
    assert "--match 'ncc'" in capsys.readouterr().err


def test_auto_match_takes_zncc_where_the_lamp_changes_and_says_so(tmp_path, capsys):
    """The default --match auto: the lamp sequence above is tracked as --match zncc tracks it, with a note naming the
    frame and the lamp's gain; a steady lamp is tracked as --match ssd, with no note."""
    lit = [f if k == 0 else np.clip(np.round(f.astype(float) * g + o), 0, 255).astype(np.uint8)
           for k, (f, g, o) in enumerate(zip(sequence(), (1.0, 1.2, 0.85, 1.1), (0.0, -12.0, 9.0, 4.0)))]
    for name, frames, explicit, noted in (("lamp", lit, "zncc", True), ("steady", sequence(), "ssd", False)):
        path = tmp_path / f"{name}.tif"
        tifffile.imwrite(path, np.stack(frames), photometric="minisblack")
        auto, ref = tmp_path / f"{name}-auto.csv", tmp_path / f"{name}-{explicit}.csv"
        capsys.readouterr()
        assert main(["track", str(path), "--features", feature_arg(), "--out", str(auto)]) == 0
        err = capsys.readouterr().err
        assert ("the lamp changes through the recording (frame 1: gain 1.19" in err) is noted, err  # clipped at 255
        assert main(["track", str(path), "--features", feature_arg(), "--out", str(ref), "--match", explicit]) == 0
        assert auto.read_text() == ref.read_text()
