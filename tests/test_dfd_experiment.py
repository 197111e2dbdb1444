"""Depth from focus in co-simulation: `microservo dfd SCENARIO.toml`, its ground truth, and the
Figure 6 experiment of `microservo paper` (seeded, so every number here is reproducible)."""
import json

import numpy as np
import pytest

from microservo.cosim import scenario as sc_mod
from microservo.cosim.experiments.dfd import stack_z_positions, truth_stage_z
from microservo.cosim.experiments.figure6 import dfd_experiment, repeatability, table
from microservo.cosim.microscope.optics import objective

EXAMPLE = "examples/dfd_serration_100x.toml"
DELTA_UM = 8.60969387755102  # eq. 19 at 100X


def _cli(argv):
    from microservo.analysis.cli import main

    return main(argv)


@pytest.fixture(scope="module")
def serration_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("dfd")
    assert _cli(["dfd", EXAMPLE, "--out", str(out), "--save-stack"]) == 0
    return out


def test_truth_is_the_serration_closed_form():
    from microservo.cosim.microscope.scene import electrostatic_column, file_serration

    o = objective("100X")
    t = truth_stage_z(o, file_serration(), (0.0, 0.0, 0.0, 0.0))
    # the crest (220 µm) runs through the part origin, seen at the image centre; flanks fall
    # 220 µm over 300 µm: at the first column (-279.56 µm from the crest) h = 220 (1 - 2*279.56/600)
    x_um = -(640 - 1) / 2 * 0.875
    assert t[0, 0] == pytest.approx(-220e-6 * (1 - 2 * abs(x_um) / 600), abs=1e-12)
    # the crest falls between columns 319 and 320, half a pixel (0.4375 µm) from each
    assert -t.min() == pytest.approx(220e-6 * (1 - 2 * 0.4375 / 600), abs=1e-12)
    np.testing.assert_array_equal(truth_stage_z(o, electrostatic_column(), (0, 0, 0, 0), 3e-6), 3e-6)


def test_auto_stack_is_centred_on_the_in_focus_range():
    o = objective("100X")
    truth = np.array([[-220e-6, -15e-6]])
    sc = sc_mod.load(None, ["dfd.n_frames=31"])
    z = stack_z_positions(sc, o, truth)
    assert z[15] == pytest.approx(-117.5e-6) and np.diff(z) == pytest.approx(DELTA_UM * 1e-6)
    z = stack_z_positions(sc_mod.load(None, ["dfd.step_um=5", "dfd.z_start_um=-10", "dfd.n_frames=3"]), o, truth, 1e-6)
    np.testing.assert_allclose(z, [-9e-6, -4e-6, 1e-6], atol=1e-15)


def test_repeatability_closed_form():
    # two maps differing by +-a at every pixel: per-pixel SD (ddof 1) = a sqrt(2)
    a = 0.5e-6
    d = np.stack([np.full((4, 5), -a), np.full((4, 5), a)])
    ok = np.ones_like(d, bool)
    ok[1, 0, 0] = False  # one pixel not reliable in every map: left out
    r = repeatability(d, ok)
    assert r["rms_sd_um"] == pytest.approx(a * np.sqrt(2) * 1e6) and r["n_px"] == 19
    assert np.isnan(repeatability(d[:1], ok[:1])["rms_sd_um"])


@pytest.mark.slow
def test_scenario_stack_depth_map_and_ground_truth(serration_run):
    out = serration_run
    s = json.loads((out / "summary.json").read_text())
    assert s["seed"] == 1 and s["scene"] == "file_serration" and s["n_frames"] == 30
    assert s["step_um"] == pytest.approx(DELTA_UM)
    t = s["truth"]
    # the goal: RMS error <= 0.1 Δ over textured (reliable) pixels with gaussian; 0.078 Δ measured
    assert t["rms_error_dof"] <= 0.1 and t["rms_error_um"] == pytest.approx(t["rms_error_dof"] * DELTA_UM)
    assert abs(t["bias_um"]) <= 0.2  # measured -0.05 µm
    assert s["coverage"] >= 0.9  # all but the 7 px border and the end frames: 95 % measured
    depth = np.load(out / "depth_um.npy")
    truth = np.load(out / "truth_um.npy")
    ok = np.isfinite(depth)
    assert ok.mean() == pytest.approx(s["coverage"])
    assert np.sqrt(np.mean((depth[ok] - truth[ok]) ** 2)) == pytest.approx(t["rms_error_um"], rel=1e-9)
    # the stack covers the ridge: first frame below the crest's focus, last above the valley's
    assert s["in_focus_range_um"][0] > 0 and s["in_focus_range_um"][1] < s["z_range_um"]
    assert (out / "depth.png").stat().st_size > 10_000


@pytest.mark.slow
def test_saved_stack_reads_back_through_dfd_stack(serration_run, tmp_path):
    out = serration_run
    back = tmp_path / "back"
    assert _cli(["dfd", "--stack", str(out / "stack.tif"), "--z-list", str(out / "z_um.txt"), "--out", str(back)]) == 0
    np.testing.assert_array_equal(np.load(back / "depth_um.npy"), np.load(out / "depth_um.npy"))


def test_bad_dfd_input_names_the_key(tmp_path, capsys):
    def err(argv, match):
        assert _cli(argv) == 2
        msg = capsys.readouterr().err
        assert match in msg and "Traceback" not in msg, msg

    out = str(tmp_path / "x")
    err(["dfd", EXAMPLE, "--out", out, "--set", "dfd.n_frames=1"], "dfd.n_frames = 1 [frames]: must be between 3")
    err(["dfd", EXAMPLE, "--out", out, "--set", "dfd.step_um=0"], "dfd.step_um = 0 [µm]: must be between 0.001 and 1000")
    err(["dfd", EXAMPLE, "--out", out, "--set", "dfd.step_um=fine"], "dfd.step_um = 'fine' [µm]: must be 'delta'")
    err(["dfd", EXAMPLE, "--out", out, "--set", "dfd.window_px=8"], "dfd.window_px = 8 [px]: must be an odd")
    err(["dfd", EXAMPLE, "--out", out, "--set", "dfd.measure=laplace"], "dfd.measure = 'laplace'")
    err(["dfd", EXAMPLE, "--out", out, "--measure", "sml"], "use --set dfd.measure=VALUE")
    err(["dfd", EXAMPLE, "--stack", EXAMPLE, "--out", out], "not both")
    err(["dfd", "--out", out], "give a scenario")
    err(["dfd", "--stack", EXAMPLE, "--z-step-um", "8.6", "--set", "dfd.n_frames=5", "--out", out],
        "apply to a SCENARIO.toml only")


@pytest.mark.slow
def test_figure6_experiment_small(tmp_path):
    # 2 seeded stacks, the headline measure with two interpolations (the paper run does all 15 rows)
    r = dfd_experiment(tmp_path, repeats=2, methods=("fft",), interpolations=("gaussian", "argmax"))
    assert r["measure"] == "fft" and r["interpolation"] == "gaussian" and r["paper_repeatability_um"] == 8.0
    assert r["seeds"] == [1, 2] and len(r["table"]) == 2
    rows = {row["interpolation"]: row for row in r["table"]}
    # the goals with gaussian: repeatability <= 1 µm, RMS <= 0.1 Δ (0.4 µm, 0.077 Δ measured)
    assert rows["gaussian"]["repeatability_um"] <= 1.0 and rows["gaussian"]["rms_error_dof"] <= 0.1
    # the stacks start at seeded offsets within +-Δ/2, so argmax (one-step resolution) scatters
    # about Δ/sqrt(12) = 2.5 µm while the interpolation does not
    assert all(abs(o) <= DELTA_UM / 2 for o in r["z_start_offsets_um"])
    assert rows["argmax"]["repeatability_um"] > 3 * rows["gaussian"]["repeatability_um"]
    assert rows["argmax"]["rms_error_um"] > 2 * rows["gaussian"]["rms_error_um"]
    assert (tmp_path / "figure6_depth_map.png").stat().st_size > 30_000
    assert json.loads((tmp_path / "summary.json").read_text())["truth"]["rms_error_dof"] <= 0.1
    text = table(r)
    assert "fft *" in text and "argmax" in text


@pytest.mark.slow
@pytest.mark.parametrize("rms_um", [0.41, 12.345])
def test_figure6_drawn_early_and_retitled_is_the_figure_drawn_at_the_end(tmp_path, rms_um):
    """Figure 6's figure is laid out when the first stack arrives, with a placeholder title, and given the
    table's title at the end (retitle_figure6): the PNG is plot_figure6's pixel for pixel, with a title of
    the placeholder's length (retitled in place) and a longer one (not retitled: drawn afresh)."""
    from types import SimpleNamespace

    import matplotlib.image as mpimg

    from microservo.cosim.output.files import save_figure
    from microservo.cosim.output.plots import figure6_figure, plot_figure6, retitle_figure6

    rng = np.random.default_rng(6)
    frames = rng.integers(0, 256, (4, 30, 40), dtype=np.uint8)
    peak = rng.integers(0, 4, (30, 40))
    z = np.arange(4) * 1e-6
    depth = z[peak] + rng.normal(0, 1e-7, peak.shape)
    depth[:3, :5] = np.nan
    dm = SimpleNamespace(depth_m=depth, peak_index=peak)  # what the figure reads of a DepthMap
    optics = objective("100X")
    head = {"measure": "fft", "interpolation": "gaussian", "rms_error_um": rms_um, "rms_error_dof": rms_um / 8.61,
            "repeatability_um": 0.2}
    placeholder = {**head, "rms_error_um": 0.0, "rms_error_dof": 0.0, "repeatability_um": 0.0}
    plot_figure6(tmp_path / "end.png", frames, dm, -depth, optics, head)
    fig = figure6_figure(frames, dm, -depth, optics, placeholder)
    kept = retitle_figure6(fig, head)
    assert kept == (rms_um < 10)  # "12.35" is one character longer than the placeholder's "0.00"
    if not kept:  # as Figure6Job does: drawn afresh
        fig = figure6_figure(frames, dm, -depth, optics, head)
    save_figure(fig, tmp_path / "early.png")
    a, b = mpimg.imread(tmp_path / "end.png"), mpimg.imread(tmp_path / "early.png")
    assert a.shape == b.shape and np.array_equal(a, b)
    assert fig.axes[2].get_title().startswith(f"RMS error {rms_um:.2f} µm")
