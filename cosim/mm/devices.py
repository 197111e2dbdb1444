"""The simulated microscope as Micro-Manager devices: pymmcore-plus "unicore" Python device adapters.

:class:`SimCamera`, :class:`SimXYStage` and :class:`SimZStage` drive one
:class:`microservo.cosim.mm.scope.SimMicroscope`; :class:`SimShutter` is a state-only
shutter. No Micro-Manager installation or C++ adapter is involved.

Behaviour the core relies on (pymmcore-plus 0.18.1):

* **Moves are synchronous.** ``set_position_um`` returns when the stage FMU has settled
  (the simulated clock advanced by the move), so ``busy()`` is False and ``waitForDevice``
  returns at once.
* **Events.** The core emits no position or property events for Python devices, so the
  devices do, after each change: ``XYStagePositionChanged(label, x, y)``,
  ``stagePositionChanged(label, z)`` with the encoder positions read back,
  ``exposureChanged(label, ms)`` and ``propertyChanged(label, "Exposure", value)``.
* **Re-entrant device lock.** The core wraps each device call in the device's lock and the
  events are emitted inside it; a slot calling back into the core for the same device
  would deadlock on the default ``threading.Lock``, so the devices use an ``RLock``.
* **Frame metadata.** ``UniMMCore.snapImage`` drops what the camera returns, so the last
  frame's simulated timestamp and index are also the read-only properties ``SimTime-s``
  and ``SimFrame`` (a sequence acquisition gets them in each image's metadata).
"""
from __future__ import annotations

import threading
from collections.abc import Mapping

import numpy as np

from microservo.cosim.mm.extra import load
from microservo.cosim.mm.scope import SimMicroscope

_pymm, _unicore, _useq = load("the simulated Micro-Manager devices")


class _SimDevice:
    """Mixin: the microscope, and a re-entrant device lock (module docstring)."""

    def __init__(self, microscope: SimMicroscope) -> None:
        super().__init__()
        self._lock = threading.RLock()
        self.microscope = microscope


class SimCamera(_SimDevice, _unicore.SimpleCameraDevice):
    """The camera: each snap is :meth:`SimMicroscope.snap`, the next free-running frame."""

    def __init__(self, microscope: SimMicroscope) -> None:
        super().__init__(microscope)
        self.last_metadata: dict[str, str] = {}

    def sensor_shape(self) -> tuple[int, int]:
        """Full frame ``(height, width)``."""
        w, h = self.microscope.image_size
        return int(h), int(w)

    def dtype(self):
        """uint8 for 8-bit frames, uint16 above."""
        return self.microscope.dtype

    def get_exposure(self) -> float:
        """Exposure, ms (recorded; the frame period is the camera's, ``run.frame_rate_hz``)."""
        return float(self.microscope.exposure_ms)

    def set_exposure(self, exposure: float) -> None:
        self.microscope.exposure_ms = float(exposure)
        label = self.get_label()
        self.core.events.exposureChanged.emit(label, float(exposure))
        self.core.events.propertyChanged.emit(label, "Exposure", str(float(exposure)))

    def snap(self, buffer: np.ndarray) -> Mapping[str, str]:
        """Fill ``buffer`` with the next frame; its metadata (simulated time, index, true and encoder pose)."""
        scope = self.microscope
        frame = scope.snap()
        buffer[:] = frame
        rec = scope.frames[-1]
        self.last_metadata = {"SimTime-s": repr(rec.t_s), "SimFrame": str(rec.index), "SimSlot": str(rec.slot),
                              "SimX-um": repr(float(rec.x_enc[0]) * 1e6), "SimY-um": repr(float(rec.x_enc[1]) * 1e6),
                              "SimZ-um": repr(float(rec.x_enc[2]) * 1e6)}
        return self.last_metadata

    @_unicore.pymm_property(name="BitDepth")
    def bit_depth(self) -> int:
        """Significant bits per pixel."""
        return int(self.microscope.bit_depth)

    @_unicore.pymm_property(name="SimTime-s")
    def sim_time_s(self) -> float:
        """Simulated timestamp of the last frame, s (NaN before any)."""
        return float(self.last_metadata.get("SimTime-s", "nan"))

    @_unicore.pymm_property(name="SimFrame")
    def sim_frame(self) -> int:
        """Index of the last frame read out (-1 before any)."""
        return int(self.last_metadata.get("SimFrame", -1))


class SimXYStage(_SimDevice, _unicore.XYStageDevice):
    """The XY stage: position moves of the stage FMU's X and Y axes (encoder positions, µm)."""

    def get_position_um(self) -> tuple[float, float]:
        return self.microscope.xy_um()

    def set_position_um(self, x: float, y: float) -> None:
        self.microscope.move_xy_um(float(x), float(y))
        self.core.events.XYStagePositionChanged.emit(self.get_label(), *self.get_position_um())

    def home(self) -> None:
        """Move to the origin."""
        self.set_position_um(0.0, 0.0)

    def stop(self) -> None:
        """Nothing to stop: a move has settled before ``set_position_um`` returns."""

    def set_origin_x(self) -> None:
        raise NotImplementedError("the simulated stage keeps its origin (the stage FMU's zero)")

    def set_origin_y(self) -> None:
        raise NotImplementedError("the simulated stage keeps its origin (the stage FMU's zero)")


class SimZStage(_SimDevice, _unicore.StageDevice):
    """The focus drive: position moves of the stage FMU's Z axis (encoder position, µm; +z towards the objective).

    Its focus direction is Unknown (the pymmcore-plus default), so the MDA engine leaves
    the stages where the last event put them.
    """

    def get_position_um(self) -> float:
        return self.microscope.z_um()

    def set_position_um(self, val: float) -> None:
        self.microscope.move_z_um(float(val))
        self.core.events.stagePositionChanged.emit(self.get_label(), self.get_position_um())

    def home(self) -> None:
        """Move to z = 0."""
        self.set_position_um(0.0)

    def stop(self) -> None:
        """Nothing to stop: a move has settled before ``set_position_um`` returns."""

    def set_origin(self) -> None:
        raise NotImplementedError("the simulated focus drive keeps its origin (the stage FMU's zero)")


class SimShutter(_unicore.ShutterDevice):
    """A state-only shutter; ``open_count`` counts openings (the core emits its ``State`` events)."""

    def __init__(self) -> None:
        super().__init__()
        self._open = False
        self.open_count = 0

    def get_open(self) -> bool:
        return self._open

    def set_open(self, open: bool) -> None:
        self.open_count += bool(open) and not self._open
        self._open = bool(open)
