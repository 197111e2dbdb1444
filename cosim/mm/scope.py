"""The simulated microscope behind the Micro-Manager devices: the stage FMU, the camera and their clock.

What the devices call, in µm and simulated seconds (SI inside):

* **Moves.** :meth:`SimMicroscope.move_xy_um` and :meth:`~SimMicroscope.move_z_um` are
  position moves through the stage's own dynamics
  (:func:`microservo.cosim.loop.moves.move_and_settle`): they return once the encoders
  have settled, the simulated clock advanced by the move. Positions read back are the
  encoders' (what a real stage reports).
* **Frames.** The camera free-runs at ``run.frame_rate_hz``: frame slots at ``k T``.
  :meth:`~SimMicroscope.snap` holds the stage at its targets until the next slot not yet
  read (a move that ends within a period costs one period; a longer one skips slots),
  then renders the scenario's scene with its optics and camera at the stage's TRUE pose
  (thermal growth included; ``start_jitter`` adds the master's seeded placement offset of
  the part). The n-th frame read has noise index n, as the master's frame n. A frame's
  timestamp is its slot time ``k T``.
* **The camera's mount.** The camera model renders the scenario's ``camera.rotation_deg``
  (any angle) and ``camera.flip`` itself (``Optics.mount``), so the frames, the true
  feature pixels (:meth:`~SimMicroscope.true_pixels`) and the part points seen at a pixel
  (:meth:`~SimMicroscope.part_points_m`) are all the projection with the mount.
* **Pixel size and affine** follow from the objective and the camera's mount
  (:mod:`microservo.cosim.mm.affine`): the image map is the true stage Jacobian's
  translation columns (eqs. 5, 6, the mount included).

Every method takes one re-entrant lock: the core calls devices from its MDA, sequence and
``waitForSystem`` threads.
"""
from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np

from microservo.controllers.jacobian import stage_jacobian
from microservo.controllers.projection import image_centre_px, part_from_pixels
from microservo.cosim import components
from microservo.cosim.loop.moves import move_and_settle
from microservo.cosim.loop.record import Recorder, project_part_points_at_poses
from microservo.cosim.mm.affine import affine_from_image_map, affine_pixel_size_um
from microservo.cosim.scenario import Scenario
from microservo.errors import InputError

#: Communication step while the stage holds between frames, s (as :func:`move_and_settle` polls).
HOLD_STEP_S = 1e-3


def start_offset_m(scenario: Scenario, optics) -> np.ndarray:
    """The part's seeded placement offset (m, (2,)): the master's draw from ``run.seed``."""
    rng = np.random.default_rng([scenario.run.seed, 0x5E])
    return rng.uniform(-1.0, 1.0, 2) * scenario.run.start_jitter_px * np.asarray(optics.object_pixel_m)


class _RecordingStage:
    """A stage whose every step is also recorded (:class:`microservo.cosim.loop.record.Recorder`)."""

    def __init__(self, stage, recorder: Recorder | None):
        self._stage, self._rec = stage, recorder

    def __getattr__(self, name):
        return getattr(self._stage, name)

    def step_samples(self, h, n, v_cmd=None, x_target=None, mode=None):
        samples = self._stage.step_samples(h, n, v_cmd=v_cmd, x_target=x_target, mode=mode)
        if self._rec is not None:
            self._rec.stage_samples(samples)
        return samples


@dataclasses.dataclass(frozen=True)
class FrameRecord:
    """One frame read out: its noise index, slot, timestamp (s), the TRUE pose rendered and the encoders (m, rad)."""

    index: int
    slot: int
    t_s: float
    pose: np.ndarray
    x_enc: np.ndarray


class SimMicroscope:
    """The scenario's microscope for the devices (module docstring).

    Parameters
    ----------
    scenario : Scenario
        Optics, scene, camera, stage (``[stage]``, ``[thermal]``) and ``run.frame_rate_hz``.
    start_jitter : bool
        Add the master's seeded placement offset of the part (a servo run); off for
        focal stacks and calibration, which the native experiments render without it.
    record_stage : bool
        Keep every stage sample (:attr:`recorder`), for a run's stage-rate record.
    """

    def __init__(self, scenario: Scenario, *, start_jitter: bool = True, record_stage: bool = False):
        self.scenario = scenario
        self.optics = components.build_optics(scenario)
        self.scene = components.build_scene(scenario)
        self.camera = components.build_camera(scenario, self.optics, self.scene)
        w, h = self.optics.image_size
        self.image_size = (int(w), int(h))
        self.frame_period_s = 1.0 / scenario.run.frame_rate_hz
        self.offset_m = start_offset_m(scenario, self.optics) if start_jitter else np.zeros(2)
        self.recorder = Recorder(0) if record_stage else None
        self._stage = components.build_stage(scenario)
        if self.recorder is not None:
            self.recorder.stage_state(self._stage.state())
        self.stage = _RecordingStage(self._stage, self.recorder)
        self.exposure_ms = float(getattr(scenario.camera, "exposure_s", 0.0)) * 1e3
        self.frames: list[FrameRecord] = []
        self.moves = 0
        self._next_slot = 0
        self._lock = threading.RLock()
        self._closed = False
        J = self.image_map_px_per_m
        self.pixel_affine = affine_from_image_map(J)
        self.pixel_size_um = affine_pixel_size_um(self.pixel_affine)

    # ----------------------------------------------------------------- the camera's view

    @property
    def image_map_px_per_m(self) -> np.ndarray:
        """The true image map ``J`` (px/m, 2 × 2, columns x, y): eqs. 5, 6 with the camera's mount."""
        centre = np.array([image_centre_px(self.optics.image_size)])
        return stage_jacobian(centre, self.optics, np.zeros(4), dofs=("x", "y"))

    @property
    def bit_depth(self) -> int:
        """Significant bits per pixel of the camera's frames."""
        return int(getattr(self.camera, "bit_depth", 8))

    @property
    def dtype(self):
        """uint8 for 8-bit frames, uint16 above."""
        return np.dtype(getattr(self.camera, "dtype", np.uint8))

    def part_points_m(self, pixels, pose) -> np.ndarray:
        """The part points (m, (M, 2)) seen at ``pixels`` (this camera's frames) with the stage at ``pose``."""
        o = self.optics
        return part_from_pixels(np.asarray(pixels, dtype=float), pose, o.magnification, o.pixel_pitch_m,
                                o.image_size, **o.mount)

    def true_pixels(self, part_points_m, poses) -> np.ndarray:
        """(N, M, 2) where the part points appear in this camera's frames at each of N poses."""
        return project_part_points_at_poses(part_points_m, poses, self.optics)

    # ----------------------------------------------------------------- what the devices call

    def time_s(self) -> float:
        """The simulated clock, s."""
        with self._lock:
            return float(self._stage.time)

    def xy_um(self) -> tuple[float, float]:
        """The XY encoders, µm."""
        with self._lock:
            x = self._stage.state().x_enc
            return float(x[0]) * 1e6, float(x[1]) * 1e6

    def z_um(self) -> float:
        """The Z encoder, µm."""
        with self._lock:
            return float(self._stage.state().x_enc[2]) * 1e6

    def move_xy_um(self, x_um: float, y_um: float) -> float:
        """Move X and Y to ``(x_um, y_um)`` and settle (Z held); returns the simulated time taken, s."""
        return self._move({"x": float(x_um) * 1e-6, "y": float(y_um) * 1e-6})

    def move_z_um(self, z_um: float) -> float:
        """Move Z to ``z_um`` and settle (X, Y held); returns the simulated time taken, s."""
        return self._move({"z": float(z_um) * 1e-6})

    def _move(self, targets_m: dict) -> float:
        with self._lock:
            self._check_open()
            _, elapsed = move_and_settle(self.stage, targets_m)
            self.moves += 1
            return elapsed

    def snap(self) -> np.ndarray:
        """The next frame (module docstring): (H, W), :attr:`dtype`; its record is ``frames[-1]``."""
        with self._lock:
            self._check_open()
            T = self.frame_period_s
            t = float(self._stage.time)
            slot = max(self._next_slot, math.ceil(t / T - 1e-9))
            dt = slot * T - t
            if dt > 1e-12:
                n = max(1, round(dt / HOLD_STEP_S))
                self.stage.step_samples(dt / n, n)
            self._next_slot = slot + 1
            state = self._stage.state()
            pose = np.array(state.x_true, dtype=float)
            pose[:2] += self.offset_m
            index = len(self.frames)
            frame = self.camera.render(pose, index)
            self.frames.append(FrameRecord(index, slot, slot * T, pose, np.array(state.x_enc, dtype=float)))
            return frame

    def _check_open(self) -> None:
        if self._closed:
            raise InputError("this simulated microscope is closed (its core was closed): make a new core")

    def close(self) -> None:
        """Release the stage FMU (idempotent)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._stage.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
