"""The tracker's measurement error on a scenario's frames (analysis/tracker_noise.py): the camera's noise through
the templates, measured with the run's own camera and tracker."""
import math

import pytest

from microservo.analysis.tracker_noise import measured_noise_px
from microservo.cosim import scenario as sc_mod
from microservo.errors import InputError


def _noise(*keys, frames=6):
    return measured_noise_px(sc_mod.load(None, list(keys)), frames=frames)


def test_the_error_grows_with_the_camera_noise_and_is_a_few_hundredths_of_a_pixel():
    quiet = _noise("camera.read_noise_grey=0", "camera.shot_noise=false")
    usual = _noise()
    loud = _noise("camera.read_noise_grey=8")
    # the min_texture bound of the tracker: 2 grey levels through a 16x16 template of the least texture gives
    # 0.04 px; the default scene's templates are richer, and noise-free frames leave the sub-pixel bias alone
    assert math.isfinite(quiet) and 0.0 < quiet < usual < loud
    assert 0.005 < usual < 0.04
    assert loud > 2.0 * usual  # four times the read noise: the error is mostly noise


def test_seeded_and_the_frames_are_checked():
    assert _noise("run.seed=3") == _noise("run.seed=3")
    assert _noise("run.seed=3") != _noise("run.seed=4")
    with pytest.raises(InputError, match="frames = 0"):
        _noise(frames=0)
