"""Any Micro-Manager core: a core of Python devices that microservo did not write (pymmcore-plus unicore) -- an
asynchronous stepper XY stage that is busy while it moves, a 12-bit camera in 16-bit words, a camera turned 90
degrees and mirrored against the stage, a texture with strong corners up to the frame's border. Calibration and the
visual servo both work on it with default features; the camera's bit depth is taken from the core."""
from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest

pytest.importorskip("pymmcore_plus")
from pymmcore_plus.experimental import unicore  # noqa: E402

from microservo.cosim import scenario as sc_mod  # noqa: E402
from microservo.cosim.mm.calibration import calibrate_core  # noqa: E402
from microservo.cosim.mm.frames import FrameSource, core_bit_depth, frame_bit_depth  # noqa: E402
from microservo.cosim.mm.servo import servo_core  # noqa: E402
from microservo.errors import InputError  # noqa: E402

UM_PER_PX = 0.5
W, H = 640, 480


def texture(seed: int = 3, size: int = 1400) -> np.ndarray:
    """Smooth 12-bit noise with 400 bright or dark rectangles (strong corners everywhere, the border included)."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.normal(0, 1, (size, size)).astype(np.float32), (0, 0), 3.0)
    img = 1500 + img / img.std() * 500
    for _ in range(400):
        x, y = rng.integers(0, size - 40, 2)
        w, h = rng.integers(8, 40, 2)
        img[y:y + h, x:x + w] = rng.choice([300.0, 3600.0])
    return np.clip(img, 0, 4095).astype(np.float32)


class Scope:
    """The scene under a camera turned ``rotation_deg`` and mirrored, over a stage moving at ``speed_um_s``."""

    def __init__(self, rotation_deg: float = 90.0, mirror: bool = True, speed_um_s: float = 2000.0, seed: int = 3):
        self.tex = texture(seed)
        c, s = math.cos(math.radians(rotation_deg)), math.sin(math.radians(rotation_deg))
        f = -1.0 if mirror else 1.0
        self.R = np.array([[c * f, -s], [s * f, c]])  # image px -> texture px
        self.speed = speed_um_s
        self.start = self.target = (0.0, 0.0)
        self.t_move = self.move_s = 0.0
        self.rng = np.random.default_rng(seed + 1)

    def xy(self):
        frac = 1.0 if self.move_s <= 0 else min(1.0, (time.perf_counter() - self.t_move) / self.move_s)
        x, y = (a + frac * (b - a) for a, b in zip(self.start, self.target))
        return round(x / 0.1) * 0.1, round(y / 0.1) * 0.1  # a stepper: 0.1 µm steps

    def image_map_px_per_um(self) -> np.ndarray:
        """The true map: a stage move d (µm) shifts the texture point seen at image pixel p by -d / pixel, so a
        point of the texture moves in the image by R^-1 d / pixel."""
        return np.linalg.inv(self.R) / UM_PER_PX

    def frame(self) -> np.ndarray:
        M = np.zeros((2, 3))
        M[:, :2] = self.R
        M[:, 2] = 700.0 - self.R @ np.array([(W - 1) / 2, (H - 1) / 2]) - np.array(self.xy()) / UM_PER_PX
        img = cv2.warpAffine(self.tex, M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        return np.clip(np.round(img + self.rng.normal(0, 6.0, img.shape)), 0, 4095).astype(np.uint16)


class Camera(unicore.SimpleCameraDevice):
    def __init__(self, scope: Scope, bits: int = 12):
        super().__init__()
        self.scope, self.bits, self._exposure = scope, bits, 10.0

    def sensor_shape(self):
        return H, W

    def dtype(self):
        return np.uint16

    def get_exposure(self):
        return self._exposure

    def set_exposure(self, exposure):
        self._exposure = float(exposure)

    def snap(self, buffer):
        buffer[:] = self.scope.frame()
        return {}

    @unicore.pymm_property(name="BitDepth")
    def bit_depth(self) -> int:
        return self.bits


class Stage(unicore.XYStageDevice):
    """Asynchronous: a move starts and the stage is busy until it arrives."""

    def __init__(self, scope: Scope):
        super().__init__()
        self.scope = scope

    def get_position_um(self):
        return self.scope.xy()

    def set_position_um(self, x, y):
        s = self.scope
        s.start, s.target, s.t_move = s.xy(), (float(x), float(y)), time.perf_counter()
        s.move_s = math.hypot(x - s.start[0], y - s.start[1]) / s.speed

    def busy(self):
        return time.perf_counter() - self.scope.t_move < self.scope.move_s

    def home(self):
        self.set_position_um(0.0, 0.0)

    def stop(self):
        s = self.scope
        s.start = s.target = s.xy()
        s.move_s = 0.0

    def set_origin_x(self):
        raise NotImplementedError

    def set_origin_y(self):
        raise NotImplementedError


@pytest.fixture
def foreign():
    scope = Scope()
    core = unicore.UniMMCore()
    core.loadPyDevice("Cam", Camera(scope))
    core.loadPyDevice("XY", Stage(scope))
    core.initializeAllDevices()
    core.setCameraDevice("Cam")
    core.setXYStageDevice("XY")
    core.setAutoShutter(False)
    core.definePixelSizeConfig("px")
    core.setPixelSizeUm("px", UM_PER_PX)
    core.setPixelSizeConfig("px")
    yield core, scope
    core.unloadAllDevices()


def test_calibration_then_the_servo_on_a_foreign_core_with_default_features(foreign):
    core, scope = foreign
    assert core.getImageBitDepth() == 16 and core_bit_depth(core) == 12  # the camera's BitDepth: its 12 bits
    rec = calibrate_core(core, apply=True)
    A = np.array(rec["matrix_px_per_um"])
    truth = scope.image_map_px_per_um()
    assert np.abs(A - truth).max() <= 1e-3 * np.abs(truth).max()  # the map to 0.1 %
    assert rec["flipped"] and abs(abs(rec["rotation_deg"]) - 90.0) < 0.1
    run = servo_core(core)  # the default scenario's 50 px step, on the affine the calibration set
    assert run.status == "ok", run.message
    err = np.hypot(*np.nanmean(run.error_px, axis=1).T)
    settled = int(np.argmax(err <= 1.0))
    assert err[settled:].max() <= 1.0 and settled <= 5, err


def test_a_stated_bit_depth_that_is_not_the_cores_is_one_clear_error(foreign):
    core, _ = foreign
    with pytest.raises(InputError, match=r"camera.bit_depth = 10, but the core's camera 'Cam' gives 12-bit frames"):
        frame_bit_depth(core, sc_mod.load(None, ["camera.bit_depth=10"]))
    assert frame_bit_depth(core, sc_mod.load(None, ["camera.bit_depth=12"])) == 12
    assert frame_bit_depth(core, sc_mod.load(None)) == 12
    with pytest.raises(InputError, match=r"holds grey level [0-9]+, above the 8-bit full scale 255"):
        FrameSource(core, 8).snap()
