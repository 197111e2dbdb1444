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


class FrameSource:
    """Snaps frames from ``core``'s current camera (module docstring). ``source`` is ``"camera"`` or ``"host"``."""

    def __init__(self, core):
        self.core = core
        self.camera = core.getCameraDevice()
        if not self.camera:
            raise InputError("the core has no camera device (setCameraDevice) to take frames from")
        self.source = "camera" if core.hasProperty(self.camera, SIM_TIME) else "host"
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
        if self.source == "camera":
            t, index = float(core.getProperty(self.camera, SIM_TIME)), int(core.getProperty(self.camera, SIM_FRAME))
        else:
            t, index = time.perf_counter(), self.count
        if self._t0 is None:
            self._t0 = t
        self.count += 1
        return Frame(image, t - self._t0, index)
