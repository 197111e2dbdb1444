"""Frames from any Micro-Manager core: snapImage + getImage, grey, with a timestamp and an index.

The timestamp is the camera's when it gives one (the simulated camera's ``SimTime-s``
property: its simulated clock), else the host's: ``time.perf_counter()`` when
``getImage`` returned, relative to the first frame (what a real rig knows; a snapped
image carries no metadata through the core). Seconds, the first frame at 0.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from microservo.cosim.output.images import to_grey
from microservo.errors import InputError

#: Camera properties of the simulated camera: the frame's simulated time (s) and its index.
SIM_TIME, SIM_FRAME = "SimTime-s", "SimFrame"


@dataclass(frozen=True)
class Frame:
    """One frame: grey ``image`` (H, W), ``t_s`` since the first frame, the camera's ``index`` (or the count)."""

    image: np.ndarray
    t_s: float
    index: int


#: The camera property that states its significant bits (Micro-Manager's cameras and microservo's have it).
BIT_DEPTH = "BitDepth"
#: ``camera.bit_depth``'s default: a scenario with another depth states one.
DEFAULT_BIT_DEPTH = 8


def core_bit_depth(core) -> int:
    """The significant bits of the core's camera: its ``BitDepth`` property where it has one (the sensor's bits,
    e.g. 12 in 16-bit words), else ``getImageBitDepth()``."""
    camera = core.getCameraDevice()
    if camera and core.hasProperty(camera, BIT_DEPTH):
        try:
            return int(float(core.getProperty(camera, BIT_DEPTH)))
        except ValueError:
            pass
    return int(core.getImageBitDepth())


def frame_bit_depth(core, scenario) -> int:
    """The bit depth to track the core's frames at: the core's (:func:`core_bit_depth`), unless the scenario
    states another (``camera.bit_depth`` other than the default 8), which must then be the core's."""
    depth = core_bit_depth(core)
    stated = int(scenario.camera.bit_depth)
    if stated != DEFAULT_BIT_DEPTH and stated != depth:
        raise InputError(f"camera.bit_depth = {stated}, but the core's camera {core.getCameraDevice()!r} gives "
                         f"{depth}-bit frames ({BIT_DEPTH} / getImageBitDepth); remove camera.bit_depth to take the "
                         "core's, or set the camera to the stated depth")
    return depth


class FrameSource:
    """Snaps frames from ``core``'s current camera (module docstring). ``source`` is ``"camera"`` or ``"host"``.
    With ``bit_depth``, a frame holding a grey level above ``2**bit_depth - 1`` is refused (one clear error:
    the depth the tracker's thresholds are scaled to is not the frames')."""

    def __init__(self, core, bit_depth: int | None = None):
        self.core = core
        self.camera = core.getCameraDevice()
        if not self.camera:
            raise InputError("the core has no camera device (setCameraDevice) to take frames from")
        self.source = "camera" if core.hasProperty(self.camera, SIM_TIME) else "host"
        self.bit_depth = bit_depth
        self.count = 0
        self._t0 = None

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` of the camera's frames, px."""
        return int(self.core.getImageWidth()), int(self.core.getImageHeight())

    def snap(self) -> Frame:
        """Snap one frame and read it out."""
        core = self.core
        core.snapImage()
        image = to_grey(np.array(core.getImage(), copy=True), self.count)
        if self.bit_depth is not None and image.size:
            top = float(image.max())
            if top > 2 ** self.bit_depth - 1:
                raise InputError(f"frame {self.count} of camera {self.camera!r} holds grey level {top:g}, above the "
                                 f"{self.bit_depth}-bit full scale {2 ** self.bit_depth - 1}; state the camera's "
                                 "depth (camera.bit_depth) or set its BitDepth property")
        if self.source == "camera":
            t, index = float(core.getProperty(self.camera, SIM_TIME)), int(core.getProperty(self.camera, SIM_FRAME))
        else:
            t, index = time.perf_counter(), self.count
        if self._t0 is None:
            self._t0 = t
        self.count += 1
        return Frame(image, t - self._t0, index)
