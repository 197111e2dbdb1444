"""A software autofocus on any Micro-Manager core: the focus servo's hill climb, callable and usable inside an MDA.

:func:`software_autofocus` runs :class:`microservo.controllers.focus_servo.HillClimbFocus`
one frame at a time through the core: snap, the focus measure
(:func:`microservo.cosim.vision.focus.region_focus_measure`) of a region, the encoder z
read back, the law's next Z target sent through the safety layer, until the law holds
the fitted Gaussian peak (or, with no peak, its best sample: ``success`` False). The
result carries the focus curve it sampled.

Inside an MDA: :func:`use_software_autofocus` installs :class:`AutofocusEngine`, the
pymmcore-plus MDA engine that runs this autofocus for the events of a useq-schema
``autofocus_plan`` (``useq.AxesBasedAF(autofocus_device_name=..., axes=("p",))``: a
``HardwareAutofocus`` action, which the stock engine gives to a C++ autofocus device).
As for a hardware autofocus, the z found is kept as that position's correction, so the
z plan after it is acquired around the focus found (the engine's ``_z_correction``, of
the pinned pymmcore-plus 0.18.1).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from microservo.controllers.focus_servo import HillClimbFocus
from microservo.cosim.mm.extra import load
from microservo.cosim.mm.frames import FrameSource
from microservo.cosim.mm.safety import SafeStage, SafetyLimits
from microservo.cosim.vision.focus import METHODS, region_focus_measure
from microservo.errors import InputError

_pymm, _unicore, _useq = load("the software autofocus")


@dataclass(frozen=True)
class AutofocusResult:
    """What one autofocus did (µm at this edge).

    Attributes
    ----------
    success : a Gaussian peak was bracketed and the stage holds it.
    z_um : the focus position at the end (encoder).
    z_start_um : where it started.
    z_peak_um : the fitted peak, or None.
    phase : the law's last phase ("hold", or "failed").
    curve_z_um, curve_measure : the focus curve sampled, in the order taken.
    frames : frames snapped.
    """

    success: bool
    z_um: float
    z_start_um: float
    z_peak_um: float | None
    phase: str
    curve_z_um: np.ndarray
    curve_measure: np.ndarray
    frames: int
    method: str

    def to_dict(self) -> dict:
        return {"success": self.success, "z_um": self.z_um, "z_start_um": self.z_start_um,
                "z_peak_um": self.z_peak_um, "phase": self.phase, "frames": self.frames, "method": self.method,
                "curve": {"z_um": self.curve_z_um.tolist(), "measure": self.curve_measure.tolist()}}


def _region(image: np.ndarray, roi) -> np.ndarray:
    h, w = image.shape
    if roi is None:  # the central half of the frame in each direction
        x0, y0, rw, rh = w // 4, h // 4, w // 2, h // 2
    else:
        try:
            x0, y0, rw, rh = (int(v) for v in roi)
        except (TypeError, ValueError):
            raise InputError(f"roi = {roi!r}: must be (x0, y0, width, height) in pixels") from None
    if not (0 <= x0 and 0 <= y0 and rw >= 3 and rh >= 3 and x0 + rw <= w and y0 + rh <= h):
        raise InputError(f"roi = {roi!r}: must lie inside the {w}x{h} frame and be at least 3x3 px")
    return image[y0:y0 + rh, x0:x0 + rw]


def software_autofocus(core, *, step_um: float, method: str = "fft", roi=None, first_direction: int = 1,
                       max_probes: int = 30, max_frames: int = 100, optics=None,
                       limits: SafetyLimits | None = None) -> AutofocusResult:
    """Bring the core's image into focus (module docstring).

    Parameters
    ----------
    core : pymmcore_plus.CMMCorePlus
        Any core with a camera and a focus device.
    step_um : float
        Probe step of the climb, µm (half the objective's depth of field is a good one).
    method : str
        Focus measure, one of :data:`microservo.cosim.vision.focus.METHODS`.
    roi : (x0, y0, width, height), optional
        The region measured, px; default the central half of the frame.
    first_direction : {1, -1}
        First probe towards +z or -z.
    max_probes, max_frames : int
        Samples of the curve before the law gives up; frames before the search stops.
    optics : Optics, optional
        Bounds the fft band by the optical cutoff.
    limits : SafetyLimits, optional
        Z travel and step limits (a dry run logs the moves and samples one z only).
    """
    if method not in METHODS:
        raise InputError(f"method = {method!r}: unknown focus measure; known: {', '.join(METHODS)}")
    if not (np.isfinite(step_um) and step_um > 0):
        raise InputError(f"step_um = {step_um!r}: the probe step must be a finite length > 0 µm")
    law = HillClimbFocus(step_um * 1e-6, first_direction=first_direction, max_probes=max_probes)
    safe = SafeStage(core, SafetyLimits() if limits is None else limits)
    source = FrameSource(core)
    z_start = safe.z_um()
    frames = 0
    while frames < max_frames:
        image = source.snap().image
        frames += 1
        z = safe.z_um()
        target_um = law.update(region_focus_measure(_region(image, roi), method, optics=optics), z * 1e-6) * 1e6
        if law.phase in ("hold", "failed") and abs(target_um - z) <= law.settle_tol_m * 1e6:
            break
        safe.move_z_to(target_um)
    samples = np.array(law.samples, dtype=float).reshape(-1, 2)
    return AutofocusResult(success=law.phase == "hold", z_um=safe.z_um(), z_start_um=z_start,
                           z_peak_um=None if law.z_peak_m is None else law.z_peak_m * 1e6, phase=law.phase,
                           curve_z_um=samples[:, 0] * 1e6, curve_measure=samples[:, 1], frames=frames, method=method)


class AutofocusEngine(_pymm.mda.MDAEngine):
    """The MDA engine, with :func:`software_autofocus` for ``HardwareAutofocus`` events (module docstring).

    ``settings`` are :func:`software_autofocus`'s keywords; ``results`` collects
    ``(event index, AutofocusResult)`` of every autofocus run.
    """

    def __init__(self, mmc, *, settings: dict, **engine_kwargs):
        super().__init__(mmc, **engine_kwargs)
        self.settings = dict(settings)
        self.results: list = []

    def exec_event(self, event):
        if not isinstance(getattr(event, "action", None), _useq.HardwareAutofocus):
            yield from super().exec_event(event)
            return
        core = self.mmcore
        z_before = float(core.getPosition())
        result = software_autofocus(core, **self.settings)
        self.results.append(({str(getattr(k, "value", k)): v for k, v in event.index.items()}, result))
        self._af_succeeded = result.success
        if result.success:
            p = event.index.get("p", None)
            self._z_correction[p] = self._z_correction.get(p, 0.0) + (result.z_um - z_before)


def use_software_autofocus(core, **settings) -> AutofocusEngine:
    """Make ``core``'s MDA run :func:`software_autofocus` (``settings``: its keywords) for autofocus events."""
    if "step_um" not in settings:
        raise InputError("use_software_autofocus: give step_um, the probe step in µm")
    engine = AutofocusEngine(core, settings=settings)
    core.mda.set_engine(engine)
    return engine
