"""The hostile inputs found by hand, one by one: each is a clear error that names the key or option (exit 2, no
traceback), or a valid input that now runs; every one of them failed before (a traceback, a hang, a crash)."""
from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
import tifffile

from microservo.analysis.cli import main

SHORT = ["--set", "run.duration_s=0.1"]


def cli(argv) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(argv)
    return rc, err.getvalue()


@pytest.mark.parametrize("setting, named", [
    ("focus.start_defocus_um=10000", "focus.start_defocus_um"),             # asked for 13 GiB
    ("stage.params={z.mass = 1e300}", "stage.params.z.mass"),
    ("stage.params={pid_rate_hz = 0}", "stage.params.pid_rate_hz"),          # ZeroDivisionError
    ("stage.params={x.pitch = 0}", "stage.params.x.pitch"),
    ("stage.params={x.pitch = 1e300}", "stage.params.x.pitch"),              # OverflowError
    ("stage.params={x.Kt = 1e300}", "stage.params.x.Kt"),                    # LinAlgError
    ("stage.params={substeps = nan}", "stage.params.substeps"),
    ("stage.params={substeps = 1e300}", "stage.params.substeps"),
    ("stage.params={gravity = 1e300}", "stage.params.gravity"),              # OverflowError in the camera
    ("scene.pixel_size_um=1e-300", "scene.pixel_size_um"),                  # OpenCV asked for 8 GB
    ("run.frame_rate_hz=1e-6", "run.frame_rate_hz"),                        # a 155 s hang
    ("run.frame_rate_hz=1e6", "run.frame_rate_hz"),                         # named input_delay_ticks
    ("run.seed=" + "9" * 400, "run.seed"),                                   # OverflowError
    ("run.start_jitter_px=1e300", "run.start_jitter_px"),                   # named shape = (0, 0)
    ('controller.q=[["a"]]', "controller.q"),
    ("controller.q=inf", "controller.q"),                                   # named Q = inf
    ("controller.l=nan", "controller.l"),
    ("controller.q=true", "controller.q"),                                  # was taken as 1
    ("controller.l=true", "controller.l"),
    ("camera.read_noise_grey=1e300", "camera.read_noise_grey"),
    ("scene.height_scale_um=1e300", "scene.height_scale_um"),
    ("dfd.step_um=1e300", "dfd.step_um"),                                   # AcquisitionError
    ("step.px=300", "controller.diverge_px"),                               # stopped as diverged at t = 0
    ("features.count=32", "features.count"),                                # the tracker stops at 16
    ("scene.name=file_serration", "features.count"),                        # "no corner ... has texture"
])
def test_a_hostile_setting_is_one_clear_error_naming_its_key(tmp_path, setting, named):
    rc, err = cli(["run", "--out", str(tmp_path / "r"), "--set", setting, *SHORT])
    assert rc == 2 and named in err and "Traceback" not in err, err
    assert not (tmp_path / "r").exists()                                    # nothing written into --out


def test_a_20000_point_feature_list_is_refused(tmp_path):
    pts = "[" + ",".join("[1, 1]" for _ in range(20000)) + "]"
    rc, err = cli(["run", "--out", str(tmp_path / "r"), "--set", f"features.points_px={pts}", *SHORT])
    assert rc == 2 and "features.points_px" in err


@pytest.mark.slow
@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("q", ["1e-3", "1e-6", "1e-9", "0"])  # 0: the step never moves (0/0 in step_info before)
def test_a_slow_design_is_a_valid_design(tmp_path, q):
    rc, err = cli(["analyze", "--out", str(tmp_path / "a"), "--objectives", "100X", "--set", f"controller.q={q}"])
    assert rc == 0 and "Traceback" not in err                               # IndexError in step_figures before
    rc, err = cli(["run", "--out", str(tmp_path / "r"), "--set", f"controller.q={q}", *SHORT])
    assert rc in (0, 1) and "Traceback" not in err


@pytest.mark.parametrize("argv, named", [
    (["analyze", "--q-range", "1:2:3000000000000"], "--q-range"),           # 21.8 TiB
    (["analyze", "--q-range", "1e-300:1e300:5"], "--q-range"),             # OverflowError in matplotlib
    (["analyze", "--set", "controller.l=1e300"], "controller.l"),
])
def test_analyze_options_are_bounded(tmp_path, argv, named):
    rc, err = cli([*argv, "--out", str(tmp_path / "a")])
    assert rc == 2 and named in err


@pytest.mark.parametrize("command", [["run"], ["analyze", "--objectives", "100X"], ["paper", "--repeats", "1"],
                                     ["calibrate"]])
def test_an_empty_out_is_refused(command):
    rc, err = cli([*command, "--out", ""])
    assert rc == 2 and "--out ''" in err                                    # wrote into the current folder


@pytest.mark.parametrize("name, body", [("s.toml", b"\xff\xfe[run]"), ("deep.toml", b"a = " + b"[" * 3000 + b"]" * 3000),
                                        ("params.toml", b"[stage.params]\n" + b"a." * 1500 + b"b = 1")])
def test_broken_scenario_files_are_named(tmp_path, name, body):
    (tmp_path / name).write_bytes(body)
    rc, err = cli(["run", str(tmp_path / name), "--out", str(tmp_path / "r")])
    assert rc == 2 and name in err and "Traceback" not in err


def test_a_5000_digit_value_on_the_command_line_is_named(tmp_path):
    rc, err = cli(["run", "--out", str(tmp_path / "r"), "--set", "run.seed=" + "9" * 5000])
    assert rc == 2 and "run.seed" in err


def test_a_non_utf8_baseline_and_z_list_are_named(tmp_path):
    (tmp_path / "b.toml").write_bytes(b"\xff\xfe\x00")
    rc, err = cli(["check", "--baseline", str(tmp_path / "b.toml")])
    assert rc == 2 and "b.toml" in err
    rng = np.random.default_rng(0)
    tifffile.imwrite(tmp_path / "stack.tif", rng.integers(0, 255, (4, 32, 32), dtype=np.uint8), photometric="minisblack")
    (tmp_path / "z.txt").write_bytes(b"\xff\xfe1\n2\n")
    rc, err = cli(["dfd", "--stack", str(tmp_path / "stack.tif"), "--z-list", str(tmp_path / "z.txt"),
                   "--out", str(tmp_path / "d")])
    assert rc == 2 and "--z-list" in err


def test_dfd_refuses_an_empty_objective(tmp_path):
    rng = np.random.default_rng(0)
    tifffile.imwrite(tmp_path / "stack.tif", rng.integers(0, 255, (4, 32, 32), dtype=np.uint8), photometric="minisblack")
    rc, err = cli(["dfd", "--stack", str(tmp_path / "stack.tif"), "--z-step-um", "1", "--objective", "",
                   "--out", str(tmp_path / "d")])
    assert rc == 2 and "--objective ''" in err                              # silently became 100X


def test_a_float_tiff_in_0_1_tracks_and_a_nan_frame_is_named(tmp_path):
    rng = np.random.default_rng(2)
    base = rng.random((90, 90)).astype(np.float32)
    import cv2

    base = cv2.GaussianBlur(base, (0, 0), 1.5)
    frames = np.stack([np.roll(base, k, axis=1) for k in range(3)])[:, 10:80, 10:80]
    frames = (frames - frames.min()) / (frames.max() - frames.min())
    tifffile.imwrite(tmp_path / "f.tif", frames.astype(np.float32), photometric="minisblack")
    rc, err = cli(["track", str(tmp_path / "f.tif"), "--features", "35,35", "--out", str(tmp_path / "t.csv")])
    assert rc == 0, err                                                     # "too little texture" before
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert float(rows[-1].split(",")[2]) == pytest.approx(37.0, abs=0.1)    # 2 px in 2 frames
    frames[1, 5, 5] = np.nan
    tifffile.imwrite(tmp_path / "n.tif", frames.astype(np.float32), photometric="minisblack")
    rc, err = cli(["track", str(tmp_path / "n.tif"), "--features", "35,35", "--out", str(tmp_path / "t.csv")])
    assert rc == 2 and "frame 1" in err and "NaN" in err


def test_track_out_must_be_a_file_and_the_message_names_it(tmp_path):
    rng = np.random.default_rng(1)
    tifffile.imwrite(tmp_path / "f.tif", rng.integers(0, 255, (3, 64, 64), dtype=np.uint8), photometric="minisblack")
    rc, err = cli(["track", str(tmp_path / "f.tif"), "--features", "32,32", "--out", str(tmp_path)])
    assert rc == 2 and "--out" in err and ".tmp" not in err                  # named a temporary file before


@pytest.mark.parametrize("argv, named", [(["--z-step-um", "1e300"], "--z-step-um 1e+300: allowed"),
                                         (["--z-step-um", "1e-9"], "--z-step-um 1e-09: allowed"),
                                         (["--z-list", "z.txt"], "--z-list: z = 1e+09 µm")])
def test_dfd_stage_positions_are_bounded(tmp_path, argv, named):
    # found by the long fuzz profile: a 1e300 µm step overflowed inside the depth uncertainty
    rng = np.random.default_rng(0)
    tifffile.imwrite(tmp_path / "stack.tif", rng.integers(0, 255, (4, 32, 32), dtype=np.uint8), photometric="minisblack")
    (tmp_path / "z.txt").write_text("0\n1\n2\n1e9\n")
    argv = [a if a != "z.txt" else str(tmp_path / a) for a in argv]
    rc, err = cli(["dfd", "--stack", str(tmp_path / "stack.tif"), *argv, "--out", str(tmp_path / "d")])
    assert rc == 2 and named in err and not (tmp_path / "d").exists()


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_a_run_whose_features_are_all_lost_summarizes_without_a_warning(tmp_path):
    """controller.map_scale = 2 with no wider search (features.reach_px = 0) loses every feature in the first
    frames: a lost frame is NaN in the mean error, not numpy's 'Mean of empty slice' (found by the long fuzz
    profile)."""
    rc, err = cli(["run", "--out", str(tmp_path / "r"), "--set", "controller.map_scale=2", "--set",
                   "features.reach_px=0", *SHORT])
    assert rc == 1 and "Traceback" not in err
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["status"] == "lost" and summary["settling_time_s"] is None


@pytest.mark.parametrize("setting, named", [
    ("controller.map_scale=-1", "controller.map_scale = -1"),
    ('controller.map_flip="vertical"', "controller.map_flip = 'vertical'"),
    ("controller.map_rotation_deg=150", "controller.map_rotation_deg = 150.0"),
    ("controller.map_error=[[0.0,1.0],[1.0,0.0]]", "controller.map_error = [[0.0, 1.0], [1.0, 0.0]]"),
])
def test_a_refused_map_error_names_the_key_the_user_set(tmp_path, setting, named):
    rc, err = cli(["run", "--out", str(tmp_path / "r"), "--set", setting, *SHORT])
    assert rc == 2 and named in err, err


def test_dfd_a_window_too_small_for_the_fft_band_names_the_option(tmp_path):
    window = "3"
    # found by the long fuzz profile: the message named the internal window_px
    rng = np.random.default_rng(0)
    tifffile.imwrite(tmp_path / "stack.tif", rng.integers(0, 255, (4, 32, 32), dtype=np.uint8), photometric="minisblack")
    rc, err = cli(["dfd", "--stack", str(tmp_path / "stack.tif"), "--z-step-um", "1", "--window", window,
                   "--out", str(tmp_path / "d")])
    assert rc == 2 and f"--window {window}" in err and "fft band" in err and not (tmp_path / "d").exists()
    rc, err = cli(["dfd", "--stack", str(tmp_path / "stack.tif"), "--z-step-um", "1", "--window", window,
                   "--measure", "sml", "--out", str(tmp_path / "d")])
    assert rc == 0, err                                                     # the other measures take it
