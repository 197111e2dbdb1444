"""The pieces of a microassembly task: the phase schema, the two-body frame, registration, the turret."""
from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from microservo.cosim import components
from microservo.cosim import scenario as sc_mod
from microservo.cosim.microscope.optics import objective
from microservo.cosim.microscope.scene import electrostatic_column
from microservo.cosim.task.bodies import BodyPoses, Chip, TwoBodyImager, footprint
from microservo.cosim.task.runner import _register
from microservo.cosim.task.spec import KINDS, parse_phases
from microservo.cosim.task.turret import offsets_m
from microservo.errors import ScenarioError

CAMERA = dict(read_noise_grey=2.0, full_well_e=20000.0, bit_depth=8, psf="gaussian")


def test_every_kind_parses_with_its_defaults_and_round_trips_through_toml():
    items = [{"kind": k} for k in KINDS]
    phases, problems = parse_phases(items)
    assert problems == [] and [p.kind for p in phases] == list(KINDS)
    assert phases[1]["positioner"] == "manipulator" and phases[1]["settle_frames"] == 3
    example = Path(__file__).resolve().parents[1] / "examples" / "assembly_place_chip.toml"
    data = sc_mod.load(example).to_dict(resolve_q=False)
    data["task"] = items
    sc = sc_mod.from_dict(data, base_dir=example.parent)
    back = sc_mod.from_dict(tomllib.loads(sc_mod.dumps(sc)))
    assert back.task == sc.task


@pytest.mark.parametrize("items, expected", [
    ([{"kind": "dance"}], "task[0].kind = 'dance': must be one of 'acquire'"),
    ([{"kind": "servo", "what": "sideways"}], "task[0].what = 'sideways': must be one of 'relative', 'part', 'target'"),
    ([{"kind": "servo", "tolerance": 1}], "task[0].tolerance: unknown key for kind = 'servo'; allowed: name, timeout_s"),
    ([{"kind": "objective", "to": "50X"}], "task[0].to = '50X': must be a catalog objective"),
    ([{"kind": "hold", "timeout_s": -1}], "task[0].timeout_s = -1: must be a finite number in 0.001..3600 s"),
    ([{"kind": "servo", "what": "target", "positioner": "manipulator"}], "the target lies on the stage"),
    ([{"kind": "hold", "name": "a"}, {"kind": "hold", "name": "a"}], "the name 'a' is given to more than one phase"),
    ([{"kind": "hold", "name": "2 fast"}], "task[0].name = '2 fast': must be a name of letters, digits and underscores"),
    ([{"kind": "acquire", "bodies": ["part", "part"]}], "task[0].bodies = ['part', 'part']: must be a non-empty list"),
    ({"kind": "hold"}, "task: must be an array of tables"),
    ([{"kind": "hold"}], "manipulator.fmu = '': a task moves the part with the manipulator"),
])
def test_a_bad_phase_is_named_with_its_key_value_and_what_is_allowed(items, expected):
    with pytest.raises(ScenarioError) as exc:
        sc_mod.from_dict({"task": items})
    assert expected in str(exc.value)


def test_turret_offsets_are_checked_per_catalog_objective():
    with pytest.raises(ScenarioError) as exc:
        sc_mod.from_dict({"turret": {"parcentric_um": {"50X": [1.0, 0.0]}}})
    assert "turret.parcentric_um" in str(exc.value) and "catalog objectives" in str(exc.value)
    sc = sc_mod.from_dict({"turret": {"parcentric_um": {"500X": [3.0, -2.0]}, "parfocal_um": {"500X": 2.5}}})
    pc, pf = offsets_m(sc.turret, "500X")
    assert pc.tolist() == pytest.approx([3e-6, -2e-6]) and pf == pytest.approx(2.5e-6)
    assert offsets_m(sc.turret, "100X")[1] == 0.0


def test_the_camera_adds_to_a_grey_frame_the_noise_it_adds_to_its_own():
    o = objective("100X")
    cam = components.Camera(o, electrostatic_column(), seed=3, **CAMERA)
    pose = (12e-6, -5e-6, 0.0, 0.0)
    assert np.array_equal(cam.add_noise(cam.expected_grey(pose), 7), cam.render(pose, 7))
    with pytest.raises(Exception, match="float32"):
        cam.add_noise(np.zeros((480, 640)), 0)


def test_the_chip_footprint_covers_its_area_and_its_edges_are_one_sample_wide():
    pix = (0.25e-6, 0.25e-6)
    cov = footprint(40e-6, pix, (-30e-6, 30e-6), (240, 240))
    assert cov.sum() * pix[0] * pix[1] == pytest.approx(40e-6 ** 2, rel=1e-3)
    assert set(np.unique(cov[cov > 0][cov[cov > 0] < 1]).round(3)) <= {0.5, 0.25}


def test_the_frame_is_the_target_where_the_part_is_not_and_the_part_where_it_is():
    o = objective("100X")
    im = TwoBodyImager(o, electrostatic_column(), Chip(100e-6, seed=2), seed=1, camera_kwargs=CAMERA)
    poses = BodyPoses(np.array([0.0, 0.0, 0.0]), np.array([150e-6, 0.0, 0.0]), 0.0)
    a = im.coverage(poses)
    px = o.object_pixel_m[0]
    centre = (im.to_pixels([[0.0, 0.0]], poses.part, poses)[0]).round().astype(int)
    half = int(50e-6 / px)
    assert a[centre[1], centre[0]] == pytest.approx(1.0) and a[centre[1], centre[0] - half - 6] == 0.0
    assert a.sum() == pytest.approx((100e-6 / px) ** 2, rel=0.01)  # the whole chip is in view
    target, part = im.body_grey("target", poses), im.body_grey("part", poses)
    composed = target + a * (part - target)
    noisy = im.render(poses, 4).astype(float)
    for mask in (a == 0.0, a == 1.0):  # zero-mean noise and rounding: a mean over thousands of pixels, 0.3 grey
        assert abs(np.mean(noisy[mask] - composed[mask])) < 0.3
    assert not np.allclose(target[a == 1.0], part[a == 1.0], atol=5.0)


def test_a_defocused_part_is_blurred_by_its_own_height_not_the_targets():
    o = objective("500X")
    im = TwoBodyImager(o, electrostatic_column(), Chip(100e-6, seed=2), seed=1, camera_kwargs=CAMERA)
    sharp = BodyPoses(np.zeros(3), np.array([20e-6, 0.0, 0.0]), 0.0)
    high = BodyPoses(np.zeros(3), np.array([20e-6, 0.0, 8e-6]), 0.0)
    g0, g1 = im.body_grey("part", sharp), im.body_grey("part", high)
    t0, t1 = im.body_grey("target", sharp), im.body_grey("target", high)
    rows = slice(200, 280)
    cols = slice(420, 500)
    assert np.std(np.diff(g1[rows, cols], axis=1)) < 0.5 * np.std(np.diff(g0[rows, cols], axis=1))
    assert np.array_equal(t0, t1)


def test_the_correlation_finds_a_known_shift_of_the_appearance_model_to_a_quarter_of_a_pixel():
    o = objective("100X")
    im = TwoBodyImager(o, electrostatic_column(), Chip(100e-6, seed=2), seed=1, camera_kwargs=CAMERA)
    px = o.object_pixel_m[0]
    true = BodyPoses(np.array([3.3 * px, -2.6 * px, 0.0]), np.array([400e-6, 0.0, 0.0]), 0.0)
    believed = BodyPoses(np.zeros(3), np.array([400e-6, 0.0, 0.0]), 0.0)
    frame = im.render(true, 0).astype(np.float32)
    model = im.body_grey("target", believed)
    shifts = np.array([_register(frame, model, p, 16, 24) for p in ([200.0, 200.0], [150.0, 300.0], [250.0, 120.0])])
    # the content at x in the frame is the model's at x + shift: the body was moved by (3.3, +2.6) px
    # (y up on the part is rows down in the image)
    assert np.allclose(shifts, [-3.3, -2.6], atol=0.3)


def test_a_prediction_the_analysis_cannot_make_leaves_the_runs_record_whole_and_says_why(tmp_path):
    import shutil

    from microservo.analysis.task_prediction import with_prediction

    examples = Path(__file__).resolve().parents[1] / "examples"
    shutil.copytree(examples / "manipulator_xyz", tmp_path / "manipulator_xyz")
    shutil.copy(examples / "assembly_place_chip.toml", tmp_path)
    sc = sc_mod.load(tmp_path / "assembly_place_chip.toml")
    shutil.rmtree(tmp_path / "manipulator_xyz")  # gone after the run: the analysis cannot identify it
    summary = {"status": "ok", "phases": [{"name": "coarse", "kind": "servo", "info": {"start_error_px": [900.0, 0.0]}}]}
    out = with_prediction(sc, summary)
    assert out["phases"] == summary["phases"] and out["status"] == "ok"
    assert out["prediction"]["total_s"] is None and "manipulator_xyz" in out["prediction"]["error"]
