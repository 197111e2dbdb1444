"""The camera's per-frame noise draws (cosim/microscope/frame_draws.py): numpy's own numbers from the compiled
draws for every seed size, frame index and margin, what the kernel does not take drawn by numpy, and the
camera's frames unchanged."""
import numpy as np
import pytest

from microservo.cosim.microscope import frame_draws
from microservo.cosim.microscope.camera import NOISE_BANK_MARGIN, Camera
from microservo.cosim.microscope.optics import objective
from microservo.cosim.microscope.scene import electrostatic_column
from microservo.native import frame_draws as compiled


def test_the_camera_draws_as_numpys_generator_does():
    cam = Camera(objective("100X"), electrostatic_column(2), seed=11, read_noise_grey=2.0)
    for k in (0, 1, 17, 250):
        rng = np.random.default_rng([11, k])
        oy, ox = (int(v) for v in rng.integers(0, NOISE_BANK_MARGIN + 1, size=2))
        assert cam._noise_draw(k) == (oy, ox, bool(rng.random() < 0.5))


@pytest.mark.parametrize("seed", [0, 3, 2 ** 32 - 1, 2 ** 32, 2 ** 63 - 1, 10 ** 30])
def test_the_compiled_draws_are_numpys_numbers_in_batches(seed):
    assert compiled.available()
    for frame0, count in ((0, 20), (2 ** 32 - 5, 10), (12345, 3), (2 ** 40 + 3, 2)):
        for margin in (NOISE_BANK_MARGIN, 0, 1, 7, 1000, 2 ** 31 + 1, 2 ** 32 - 2):
            got = frame_draws.frame_draws(seed, frame0, count, margin)
            assert got == [frame_draws.frame_draw(seed, j, margin) for j in range(frame0, frame0 + count)], \
                (seed, frame0, margin)


def test_what_the_kernel_does_not_take_is_drawn_by_numpy():
    huge = 2 ** (32 * 20) + 5  # 21 seed words: more than the kernel holds
    assert compiled.draws(huge, 0, 2, 256) is None
    assert frame_draws.frame_draws(huge, 0, 2, 256) == [frame_draws.frame_draw(huge, j, 256) for j in (0, 1)]
    assert compiled.draws(5, 0, 1, 2 ** 32 - 1) is None  # numpy draws 64-bit words there
    assert frame_draws.frame_draws(5, 0, 1, 2 ** 32 - 1) == [frame_draws.frame_draw(5, 0, 2 ** 32 - 1)]
    assert compiled.draws(-1, 0, 1, 256) is None and compiled.draws(5, -1, 1, 256) is None
    assert compiled.draws(5.0, 0, 1, 256) is None and compiled.draws(True, 0, 1, 256) is None
