"""controller.jacobian = "online": the controller's map estimated while it servos (Broyden's update), so a camera
turned or mirrored against the stage settles with no calibration step."""
from __future__ import annotations

import numpy as np
import pytest

from microservo.controllers.online_map import OnlineMap, broyden_update
from microservo.cosim import scenario as sc_mod
from microservo.cosim.loop.master import run_scenario
from microservo.cosim.output.run import summarize
from microservo.errors import ScenarioError

T = 1 / 30


def test_broydens_update_matches_the_last_move_and_keeps_the_map_across_it():
    A = np.diag([1e6, 1e6])
    true = np.array([[0.0, -1.2e6], [1.2e6, 0.0]])  # turned 90 degrees and 20 % larger
    ds = np.array([2e-6, 0.0])
    A1 = broyden_update(A, ds, true @ ds)
    np.testing.assert_allclose(A1 @ ds, true @ ds)
    np.testing.assert_allclose(A1[:, 1], A[:, 1])  # across the move: unchanged
    A2 = broyden_update(A1, np.array([0.0, 3e-6]), true @ [0.0, 3e-6])
    np.testing.assert_allclose(A2, true, rtol=1e-12, atol=1e-6)  # two independent moves: the map (px/m), exactly
    assert broyden_update(A2, np.array([1e-9, 0.0]), np.array([0.1, 0.0])) is A2  # under MIN_MOVE_PX: kept


def test_the_online_map_learns_from_features_and_encoders():
    m = OnlineMap(np.diag([1e6, 1e6]))
    true = np.array([[0.0, 1e6], [1e6, 0.0]])  # mirrored across the diagonal
    pts = np.array([[100.0, 100.0], [200.0, 150.0]])
    enc = np.zeros(4)
    m.observe(pts, enc)
    for step in ([3e-6, 0.0], [0.0, -2e-6]):
        enc = enc + np.r_[step, 0.0, 0.0]
        pts = pts + true @ np.array(step)
        m.observe(pts, enc)
    np.testing.assert_allclose(m.A, true, rtol=1e-9, atol=1e-3)  # px/m of a 1e6 px/m map
    assert m.updates == 2 and m.jacobian(3).shape == (6, 2)


@pytest.mark.slow
@pytest.mark.parametrize("rotation, flip", [(0, "none"), (45, "none"), (90, "none"), (180, "none"), (90, "horizontal")])
def test_a_turned_or_mirrored_camera_settles_with_no_calibration(rotation, flip):
    """At 100X, the 50 px step settles within 10 frames over 5 seeds each, its true final error under a pixel."""
    for seed in range(1, 6):
        s = sc_mod.load(None, ['optics.objective="100X"', 'controller.jacobian="online"',
                               f"camera.rotation_deg={rotation}", f'camera.flip="{flip}"', f"run.seed={seed}"])
        summary = summarize(run_scenario(s))
        assert summary["status"] == "ok", summary["message"]
        assert summary["settling_time_s"] is not None and summary["settling_time_s"] <= 10 * T + 1e-9, summary
        assert summary["steady_state_error_um"] < summary["object_pixel_um"]


def test_a_mirrored_camera_with_the_model_map_is_refused_and_with_the_online_map_runs(tmp_path):
    from microservo.analysis.preflight import run_preflight

    over = ['optics.objective="100X"', "camera.rotation_deg=90.0", 'camera.flip="horizontal"']
    assert run_preflight(sc_mod.load(None, over))  # the model map: predicted unstable, refused
    online = sc_mod.load(None, over + ['controller.jacobian="online"'])
    assert run_preflight(online) == []  # analysed with the map the estimate converges to
    assert run_scenario(online).status == "ok"


def test_online_is_for_the_translation_dofs():
    with pytest.raises(ScenarioError, match="controller.jacobian = 'online': estimates the map of the x and y dofs"):
        sc_mod.load(None, ['controller.jacobian="online"', 'controller.dofs=["x","y","theta"]'])
