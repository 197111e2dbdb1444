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


def test_the_kernel_draws_numpys_numbers_in_batches():
    assert frame_draws.KERNEL.usable("draws", frame_draws._native_agrees), frame_draws.status()
    for seed in (0, 3, 2 ** 32 - 1, 2 ** 32, 2 ** 63 - 1, 10 ** 30):
        for frame0, count in ((0, 20), (2 ** 32 - 5, 10), (12345, 3)):
            for margin in (NOISE_BANK_MARGIN, 0, 1, 7, 2 ** 31 + 1, 2 ** 32 - 2):
                got = frame_draws.frame_draws(seed, frame0, count, margin)
                assert got == [frame_draws.frame_draw_reference(seed, j, margin)
                               for j in range(frame0, frame0 + count)], (seed, frame0, margin)
    assert frame_draws.status() == "C kernel in use"


def test_what_the_kernel_does_not_take_is_drawn_in_python():
    huge = 2 ** (32 * 20) + 5  # 21 seed words: more than the kernel holds
    assert frame_draws._native(huge, 0, 2, 256) is None
    assert frame_draws.frame_draws(huge, 0, 2, 256) == [frame_draws.frame_draw_reference(huge, j, 256)
                                                        for j in (0, 1)]
    assert frame_draws._native(5, 0, 1, 2 ** 32 - 1) is None  # numpy draws 64-bit words there
    assert frame_draws.frame_draws(5, 0, 1, 2 ** 32 - 1) == [frame_draws.frame_draw_reference(5, 0, 2 ** 32 - 1)]
