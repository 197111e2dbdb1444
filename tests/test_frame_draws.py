"""The camera's per-frame noise draw computed from the generator's definitions (cosim/microscope/frame_draws.py):
numpy's own numbers, for every seed size, frame index and margin, and the camera's frames unchanged."""
import numpy as np
import pytest

from microservo.cosim.microscope import frame_draws
from microservo.cosim.microscope.camera import NOISE_BANK_MARGIN, Camera
from microservo.cosim.microscope.optics import objective
from microservo.cosim.microscope.scene import electrostatic_column


@pytest.mark.parametrize("seed", [0, 1, 5, 2 ** 32 - 1, 2 ** 32, 2 ** 64 + 17, 10 ** 30])
def test_the_draw_is_numpys(seed):
    for j in [*range(400), 2 ** 31, 2 ** 40 + 3]:
        for margin in (NOISE_BANK_MARGIN, 0, 1, 2, 1000, 2 ** 31 + 1):
            assert frame_draws.frame_draw(seed, j, margin) == frame_draws.frame_draw_reference(seed, j, margin), \
                (seed, j, margin)


def test_it_is_checked_before_the_camera_uses_it():
    assert frame_draws.usable()


def test_the_camera_draws_as_numpys_generator_did():
    cam = Camera(objective("100X"), electrostatic_column(2), seed=11, read_noise_grey=2.0)
    for k in (0, 1, 17, 250):
        rng = np.random.default_rng([11, k])
        oy, ox = (int(v) for v in rng.integers(0, NOISE_BANK_MARGIN + 1, size=2))
        assert cam._noise_draw(k) == (oy, ox, bool(rng.random() < 0.5))
