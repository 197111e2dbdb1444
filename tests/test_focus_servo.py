"""The focus servo: the law on closed-form focus curves, its step metrics, and seeded
end-to-end runs where X/Y are servoed by eq. 17 and Z by focus together."""
import json
import math

import numpy as np
import pytest

from microservo.controllers.focus_servo import HillClimbFocus, focus_step_metrics, gaussian_peak_z
from microservo.cosim import scenario as sc_mod
from microservo.cosim.loop.master import run_scenario
from microservo.cosim.metrics import step_metrics
from microservo.errors import InputError, ScenarioError

DELTA = 8.60969387755102e-6  # eq. 19 at 100X
T = 1 / 30


def gaussian_curve(peak_m, s_m=6e-6, f_peak=1000.0, floor=0.0):
    return lambda z: f_peak * math.exp(-(z - peak_m) ** 2 / (2 * s_m ** 2)) + floor


def climb(law, curve, z0, frames=40):
    """Run the law against a perfect stage (the encoder reaches every target within a frame)."""
    z = z0
    for _ in range(frames):
        z = law.update(curve(z), z)
        if law.phase in ("hold", "failed"):
            break
    return z


# --------------------------------------------------------------------------- the law

def test_gaussian_peak_is_exact_on_gaussians_any_spacing():
    # Nayar & Nakagawa: the vertex of the parabola through (z, ln F) is the Gaussian's mean.
    f = gaussian_curve(10.3e-6)
    z = [1.0e-6, 9.0e-6, 21.5e-6]  # non-uniform spacing, unsorted order below
    got = gaussian_peak_z([z[2], z[0], z[1]], [f(z[2]), f(z[0]), f(z[1])])
    assert got == pytest.approx(10.3e-6, abs=1e-12)  # float round-off of ln only


def test_gaussian_peak_falls_back_to_the_parabola_and_rejects_bad_samples():
    # F = 0 at a sample: ln undefined, the parabola's vertex through (0,0), (1,1), (2,0) is 1.
    assert gaussian_peak_z([0.0, 1e-6, 2e-6], [0.0, 1.0, 0.0]) == pytest.approx(1e-6, abs=1e-15)
    with pytest.raises(InputError, match="exactly 3 samples"):
        gaussian_peak_z([0, 1], [1, 2])
    with pytest.raises(InputError, match="distinct"):
        gaussian_peak_z([0, 1e-6, 1e-6], [1, 2, 3])


@pytest.mark.parametrize("d0_um", [-30.0, -12.0, -3.0, 0.0, 4.0, 12.0, 30.0])
@pytest.mark.parametrize("direction", [1, -1])
def test_climb_then_fit_finds_a_gaussian_peak_exactly_from_either_side(d0_um, direction):
    # Start d0 from focus at z = 0; the curve is exactly Gaussian, so the 3-point fit is exact.
    law = HillClimbFocus(DELTA, first_direction=direction)
    z_end = climb(law, gaussian_curve(0.0), d0_um * 1e-6)
    assert law.phase == "hold"
    assert law.z_peak_m == pytest.approx(0.0, abs=1e-12) and z_end == law.z_peak_m
    # samples: the start, one probe per step towards focus, one past it, plus one wasted
    # probe (and the way back) when the first probe goes away from focus
    n_toward = math.ceil(abs(d0_um) * 1e-6 / DELTA - 1e-9)
    assert len(law.samples) <= n_toward + 4


def test_climb_waits_for_the_stage_and_fails_safely_on_a_flat_curve():
    law = HillClimbFocus(DELTA, settle_tol_m=0.2e-6)
    t1 = law.update(100.0, 0.0)
    assert t1 == pytest.approx(DELTA)
    assert law.update(50.0, 0.5 * DELTA) == t1 and len(law.samples) == 1  # not there yet: no sample
    # no texture: F = 0 everywhere, both neighbours tie with the best -> hold the best, 'failed'
    flat = HillClimbFocus(DELTA)
    z = climb(flat, lambda z: 0.0, 5e-6)
    assert flat.phase == "failed" and z == pytest.approx(5e-6) and len(flat.samples) == 3
    # a curve that keeps rising never brackets: give up after max_probes and hold the best
    ramp = HillClimbFocus(DELTA, max_probes=5)
    z = climb(ramp, lambda z: 1e3 + 1e6 * z, 0.0)
    assert ramp.phase == "failed" and len(ramp.samples) == 5 and z == pytest.approx(4 * DELTA)


def test_law_rejects_bad_parameters_and_inputs_by_name():
    for kwargs, match in [({"step_m": 0.0}, "step_m = 0.0"), ({"step_m": DELTA, "first_direction": 0}, "first_direction"),
                          ({"step_m": DELTA, "max_probes": 2}, "max_probes = 2"),
                          ({"step_m": DELTA, "settle_tol_m": -1.0}, "settle_tol_m")]:
        with pytest.raises(InputError, match=match):
            HillClimbFocus(**kwargs)
    with pytest.raises(InputError, match="measure = nan"):
        HillClimbFocus(DELTA).update(float("nan"), 0.0)


def test_step_metrics_closed_form():
    t = np.arange(6) * 0.1
    dz = np.array([12.0, 3.5, -5.2, 0.3, 0.3, 0.25]) * 1e-6
    m = focus_step_metrics(t, dz, 2.0e-6)
    assert m.settling_time_s == pytest.approx(0.3)  # last sample outside the band is t = 0.2
    assert m.overshoot_m == pytest.approx(5.2e-6) and m.overshoot_pct == pytest.approx(100 * 5.2 / 12)
    assert m.final_abs_dz_m == pytest.approx(0.25e-6) and m.max_abs_dz_m == pytest.approx(12e-6)
    # from below: overshoot is the excursion above focus
    assert focus_step_metrics(t, -dz, 2e-6).overshoot_m == pytest.approx(5.2e-6)
    assert focus_step_metrics(t, np.r_[dz[:-1], 3e-6], 2e-6).settling_time_s is None  # ends outside
    assert focus_step_metrics(t, np.zeros(6), 2e-6).settling_time_s == 0.0
    with pytest.raises(InputError, match="band_m = 0"):
        focus_step_metrics(t, dz, 0)


# --------------------------------------------------------------------------- end to end

def _run(*overrides):
    return run_scenario(sc_mod.load(None, ["run.duration_s=0.6", *overrides]))


def _dz(run):
    return run.stage.x_true[:, 2] - run.focus.z_focus_m


@pytest.fixture(scope="module")
def focus_runs():
    return {d0: _run("focus.enabled=true", f"focus.start_defocus_um={d0}") for d0 in (12.0, -12.0)}


@pytest.mark.parametrize("d0", [12.0, -12.0])
def test_focus_converges_into_the_band_from_above_and_below(focus_runs, d0):
    run = focus_runs[d0]
    assert run.status == "ok", run.message
    band = 0.25 * DELTA  # the default band, Δ/4 = 2.15 µm
    assert run.focus.band_m == pytest.approx(band)
    dz = _dz(run)
    assert dz[0] == pytest.approx(d0 * 1e-6, abs=1e-12)  # the Z step is the scenario's
    m = focus_step_metrics(run.stage.t_s, dz, band)
    # hill climb from 1.4 Δ in steps of Δ/2: at most 3 probes towards focus, one past it, one
    # wasted the wrong way, then the move: 6 frames (+1 for the move to arrive)
    assert m.settling_time_s is not None and m.settling_time_s <= 7 * T
    assert m.final_abs_dz_m <= band
    assert run.focus.phase[-1] == "hold"


@pytest.mark.parametrize("d0_dof", [1.4, -1.4])
def test_focus_at_500x_where_one_delta_blurs_three_pixels(d0_dof):
    # Δ = 2.2 µm at 500X but 1.3 px of blur per µm: the default Δ/2 probes keep the features
    run = _run("optics.objective=500X", "focus.enabled=true", f"focus.start_defocus_um={d0_dof * 2.2:.3f}")
    assert run.status == "ok", run.message
    assert abs(_dz(run)[-1]) <= run.focus.band_m


def test_xy_settle_as_without_focus(focus_runs):
    base = _run()
    mb = step_metrics(base.vision.t_s, base.vision.error_px, base.step_vector_px, 1.0)
    for run in focus_runs.values():
        m = step_metrics(run.vision.t_s, run.vision.error_px, run.step_vector_px, 1.0)
        # same 50 px step, same paper claim: 0.1 s +/- one frame, no overshoot beyond 5 %
        assert abs(m.settling_time_s - mb.settling_time_s) <= T + 1e-9
        assert m.overshoot_pct <= 5.0
        # Measured minus true positions once in focus: a template re-cut keeps the position the
        # old (blurred) template measured, so its mismatch stays: measured <= 0.25 px over
        # seeds 1-6 at +-12 µm (0.02 px without focus); 0.3 px allowed.
        meas_bias = np.abs((run.vision.features_px[-5:] - run.vision.true_features_px[-5:]).mean(axis=(0, 1)))
        assert meas_bias.max() <= 0.3
        # final true feature error: the 1 px deadband plus that bias
        final = np.hypot(*(run.vision.true_features_px[-1] - run.desired_px).mean(axis=0))
        assert final <= 1.0 + 0.3


def test_focus_off_is_the_unchanged_xy_run():
    a = _run()
    b = _run("focus.enabled=false", "focus.start_defocus_um=30")
    assert a.focus is None and b.focus is None
    np.testing.assert_array_equal(a.stage.x_true, b.stage.x_true)


def test_the_measure_comes_from_rendered_frames(monkeypatch):
    # A camera whose images are rendered 5 µm higher than the stage really is: a servo that
    # looked at the true z would still end at dz = 0; one that reads the frames ends at -5 µm.
    from microservo.cosim.microscope.camera import Camera

    real = Camera.render

    def shifted(self, pose, frame_index, rois=None):
        p = list(pose)
        p[2] += 5e-6
        return real(self, p, frame_index, rois=rois)

    monkeypatch.setattr(Camera, "render", shifted)
    run = _run("focus.enabled=true", "focus.start_defocus_um=-12")
    assert run.status == "ok", run.message
    assert abs(_dz(run)[-1] + 5e-6) <= 0.25 * DELTA
    # the frames really sharpened: 7 µm from focus the 15 px window's measure is 0.4 of its
    # peak (measured 741 -> 1850); a servo blind to the images would not have raised it
    assert np.all(np.isfinite(run.focus.measure)) and run.focus.measure[-1] > 2 * run.focus.measure[0]


def test_roi_mode_renders_the_focus_window_exactly():
    # ROI frames equal the full frame's pixels, so the focus measures and the run are identical.
    roi = _run("focus.enabled=true", "focus.start_defocus_um=8", "run.duration_s=0.2")
    full = _run("focus.enabled=true", "focus.start_defocus_um=8", "run.duration_s=0.2", "run.render=full")
    np.testing.assert_array_equal(roi.focus.measure, full.focus.measure)
    np.testing.assert_array_equal(roi.stage.x_true, full.stage.x_true)


def test_feature_on_a_sloped_scene_is_focused_at_its_height():
    # The serration (220 µm ridge): the feature's in-focus z depends on its height.
    run = _run("focus.enabled=true", "focus.start_defocus_um=-10", "scene.name=file_serration", "run.duration_s=0.4")
    assert run.status == "ok", run.message
    assert run.focus.feature_height_m > 10e-6
    assert abs(_dz(run)[-1]) <= 0.25 * DELTA


def test_bad_focus_settings_name_their_key(tmp_path, capsys):
    with pytest.raises(ScenarioError, match=r"focus.feature = 5: out of range; 5 feature"):
        sc_mod.load(None, ["focus.enabled=true", "focus.feature=5"])
    with pytest.raises(ScenarioError, match="controller.dofs must not contain 'z'"):
        sc_mod.load(None, ["focus.enabled=true", 'controller.dofs=["x", "y", "z"]'])
    with pytest.raises(ScenarioError, match="focus.window_px = 8"):
        sc_mod.load(None, ["focus.window_px=8"])
    with pytest.raises(ValueError, match=r"focus.start_defocus_um = 60.0: frame 0 is 6.97 Δ out of focus"):
        _run("focus.enabled=true", "focus.start_defocus_um=60")
    from microservo.analysis.cli import main

    assert main(["run", "--out", str(tmp_path / "r"), "--set", "focus.enabled=true",
                 "--set", "focus.start_defocus_um=60"]) == 2
    err = capsys.readouterr().err
    assert "focus.start_defocus_um" in err and "Traceback" not in err


def test_run_files_carry_the_focus_block(tmp_path):
    from microservo.cosim.output.run import run_and_write

    summary = run_and_write(sc_mod.load("examples/xy_and_focus_100x.toml"), tmp_path).summary
    f = summary["focus"]
    on_disk = json.loads((tmp_path / "summary.json").read_text())["focus"]
    assert on_disk["final_abs_dz_um"] == pytest.approx(f["final_abs_dz_um"])
    assert f["start_defocus_um"] == pytest.approx(12.0) and f["final_abs_dz_um"] <= f["band_um"]
    assert f["band_um"] == pytest.approx(DELTA / 4 * 1e6) and f["final_phase"] == "hold"
    assert (tmp_path / "focus.png").stat().st_size > 10_000
    rows = (tmp_path / "focus.csv").read_text().splitlines()
    assert rows[0].startswith("frame,t_s,focus_measure,z_enc_um") and len(rows) == 1 + 31
