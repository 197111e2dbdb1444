"""A Micro-Manager core whose camera, XY stage and focus drive are the co-simulated microscope.

:func:`make_core` loads the devices of :mod:`microservo.cosim.mm.devices` into a
pymmcore-plus ``UniMMCore`` (labels :data:`CAMERA`, :data:`XY_STAGE`, :data:`Z_STAGE`,
and :data:`SHUTTER` when asked), makes them the core's Camera, XYStage and Focus devices,
and defines the pixel-size preset :data:`PIXEL_CONFIG` with the microscope's pixel size
and affine. :func:`sim_core` is the same as a context manager.

Work-arounds for pymmcore-plus 0.18.1 (the pinned version):

* **No shutter, auto-shutter off.** With auto-shutter on and no shutter device every MDA
  frame fails (``setShutterOpen`` on device ""), so without ``shutter=True`` it is off.
* **Bit depth.** ``UniMMCore.getImageBitDepth`` returns 8 × bytes per pixel; :class:`SimCore`
  returns the camera's ``BitDepth`` property (significant bits).
* **Closing.** A core alive at interpreter exit can abort the process (its C++
  notification thread calls into a finalising interpreter). :func:`close_core` cancels an
  MDA, stops a sequence, unloads the devices, unregisters the C++ callback (joining that
  thread) and closes the stage FMU; :func:`make_core` registers it at exit for a core
  left open.
* **Logging.** No log file unless ``log_file`` is given (:mod:`microservo.cosim.mm.extra`
  keeps the import-time one out of the user's home; here every file handler is removed,
  so the C++ core gets no primary log file either). A dummy adapter path skips the search
  for a Micro-Manager installation, which logs an error when there is none.
"""
from __future__ import annotations

import atexit
import logging
import os
import time
import warnings
import weakref
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from logging.handlers import RotatingFileHandler
from pathlib import Path

from microservo.cosim import scenario as scenario_mod
from microservo.cosim.mm.affine import affine_pixel_size_um
from microservo.cosim.mm.devices import SimCamera, SimShutter, SimXYStage, SimZStage
from microservo.cosim.mm.extra import load
from microservo.cosim.mm.scope import SimMicroscope
from microservo.cosim.scenario import Scenario

_pymm, _unicore, _useq = load("the simulated Micro-Manager core")

#: Device labels.
CAMERA, XY_STAGE, Z_STAGE, SHUTTER = "Camera", "XY", "Z", "Shutter"
#: The pixel-size preset :func:`make_core` defines.
PIXEL_CONFIG = "microservo"
#: A C++ adapter search path with no adapters: skips the search for a Micro-Manager installation.
NO_ADAPTERS = str(Path(__file__).resolve().parent / "no-device-adapters")


class SimCore(_unicore.UniMMCore):
    """``UniMMCore`` reporting the camera's significant bits, with the microscope it drives (:attr:`microscope`)."""

    microscope: SimMicroscope | None = None

    def getImageBitDepth(self) -> int:
        label = self.getCameraDevice()
        if self.isPyDevice(label) and self.hasProperty(label, "BitDepth"):
            return int(self.getProperty(label, "BitDepth"))
        return super().getImageBitDepth()


def configure_log_file(log_file: str | os.PathLike | None) -> None:
    """The ``pymmcore-plus`` logger (and so each new C++ core) logs to ``log_file``, or to no file (None)."""
    logger = logging.getLogger("pymmcore-plus")
    for handler in list(logger.handlers):
        if isinstance(handler, logging.FileHandler):
            logger.removeHandler(handler)
            handler.close()
    if log_file is not None:
        path = Path(log_file).expanduser().resolve()
        path.parent.mkdir(parents=True, exist_ok=True)
        handler = RotatingFileHandler(path, maxBytes=40_000_000, backupCount=2)
        handler.setLevel(logging.DEBUG)
        logger.addHandler(handler)


def make_core(scenario: Scenario | None = None, *, microscope: SimMicroscope | None = None, start_jitter: bool = True,
              record_stage: bool = False, shutter: bool = False,
              log_file: str | os.PathLike | None = None) -> SimCore:
    """A core driving the co-simulated microscope of ``scenario`` (None: the defaults, the paper's 100X).

    Parameters
    ----------
    scenario : Scenario, optional
    microscope : SimMicroscope, optional
        One already built (then ``scenario``, ``start_jitter`` and ``record_stage`` are its own).
    start_jitter, record_stage
        As for :class:`~microservo.cosim.mm.scope.SimMicroscope`.
    shutter : bool
        Load :class:`~microservo.cosim.mm.devices.SimShutter` as the core's shutter and keep
        auto-shutter on; default: no shutter, auto-shutter off (module docstring).
    log_file : path, optional
        Where pymmcore-plus and the C++ core log; default: nowhere.

    Close it with :func:`close_core` (or use :func:`sim_core`); that also closes the microscope.
    """
    if microscope is None:
        sc = scenario_mod.load(None) if scenario is None else scenario
        microscope = SimMicroscope(sc, start_jitter=start_jitter, record_stage=record_stage)
    affine = [float(v) for v in microscope.pixel_affine]
    if abs(affine_pixel_size_um(affine) - microscope.pixel_size_um) > 1e-6 * microscope.pixel_size_um:
        warnings.warn(f"pixel affine {affine} does not imply the pixel size {microscope.pixel_size_um} µm: "
                      "Micro-Manager's tools then ignore the affine", stacklevel=2)
    configure_log_file(log_file)
    core = SimCore(mm_path=NO_ADAPTERS)
    core.microscope = microscope
    try:
        core.loadPyDevice(CAMERA, SimCamera(microscope))
        core.loadPyDevice(XY_STAGE, SimXYStage(microscope))
        core.loadPyDevice(Z_STAGE, SimZStage(microscope))
        if shutter:
            core.loadPyDevice(SHUTTER, SimShutter())
        core.initializeAllDevices()
        core.setCameraDevice(CAMERA)
        core.setXYStageDevice(XY_STAGE)
        core.setFocusDevice(Z_STAGE)
        if shutter:
            core.setShutterDevice(SHUTTER)
        else:
            core.setAutoShutter(False)
        # a preset without device settings always matches, so it is current once defined; its
        # affine starts as the identity whatever the pixel size, so it is set explicitly
        core.definePixelSizeConfig(PIXEL_CONFIG)
        core.setPixelSizeUm(PIXEL_CONFIG, float(microscope.pixel_size_um))
        core.setPixelSizeAffine(PIXEL_CONFIG, affine)
        core.setPixelSizeConfig(PIXEL_CONFIG)
    except BaseException:
        close_core(core)
        raise
    atexit.register(_close_if_alive, weakref.ref(core))
    return core


def close_core(core, timeout_s: float = 5.0) -> None:
    """Release ``core`` (module docstring); idempotent. The core is unusable afterwards."""
    if getattr(core, "_microservo_closed", False):
        return
    core._microservo_closed = True
    try:
        if core.mda.is_running():
            core.mda.cancel()
            deadline = time.monotonic() + timeout_s
            while core.mda.is_running() and time.monotonic() < deadline:
                time.sleep(0.01)
        with suppress(Exception):
            if core.isSequenceRunning():
                core.stopSequenceAcquisition()
        core.reset()
        # CMMCorePlus.registerCallback refuses; the binding's own call unregisters and joins the thread
        _pymm._pymmcore.CMMCore.registerCallback(core, None)
    finally:
        scope = getattr(core, "microscope", None)
        if scope is not None:
            scope.close()


def _close_if_alive(ref: weakref.ref) -> None:
    core = ref()
    if core is not None:
        with suppress(Exception):
            close_core(core)


@contextmanager
def sim_core(scenario: Scenario | None = None, **kwargs) -> Iterator[SimCore]:
    """:func:`make_core` on entry (same arguments), :func:`close_core` on exit."""
    core = make_core(scenario, **kwargs)
    try:
        yield core
    finally:
        close_core(core)
