"""The focus servo (section 5.3) inside the co-simulation loop: Z servoed on the focus measure of one tracked feature."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from microservo.controllers.focus_servo import HillClimbFocus
from microservo.controllers.projection import part_from_pixels
from microservo.cosim.vision.focus import region_focus_measure
from microservo.errors import InputError, TrackerError
from microservo.fmus.axes import AXIS_INDEX


@dataclass(frozen=True)
class FocusSeries:
    """Vision-rate records of the focus servo, one row per frame (SI)."""
    t_s: np.ndarray          # (K,)
    measure: np.ndarray      # (K,) focus measure of the feature's window in frame k (NaN after a stop)
    z_enc_m: np.ndarray      # (K,) encoder z when frame k was taken (what the law sees)
    z_true_m: np.ndarray     # (K,) true z when frame k was taken
    z_target_m: np.ndarray   # (K,) Z position target applied over [t_k, t_k + T]
    phase: np.ndarray        # (K,) the law's phase after frame k ('climb', 'move', 'hold', 'failed', 'stopped')
    retemplated: np.ndarray  # (K,) bool: the SSD templates were re-cut from frame k
    z_focus_m: float         # stage z at which the feature is in focus (ground truth, for the metrics only)
    feature: int
    feature_height_m: float  # scene height at the feature's part point
    z_peak_m: float | None   # the law's fitted peak (None if it never bracketed one)
    band_m: float            # settling band of the metrics
    depth_of_field_m: float  # Δ of the objective (eq. 19)
    n_samples: int = 0       # samples of the focus curve the law took


class FocusLoop:
    """Z servoed on the focus measure of one tracked feature, beside the eq. 17 X/Y servo.

    Hooked into :meth:`Master.run` (nothing of it runs when ``[focus] enabled`` is false):

    * **The step.** The stage starts at z_s; the camera's focus plane is placed so that
      the feature is in focus at ``z_focus = z_s - start_defocus`` (a point at height h
      is in focus at ``Z = focus_z - h``). Features are selected in a frame 0 whose
      image centre is ``start_defocus`` out of focus, as a real system must select in
      the frame it sees; then the feature's height is read from the scene at its part
      point and, if it differs from the centre's, the focus is placed for it, frame 0
      re-rendered and the templates re-cut there (flat scenes: one frame 0).
    * **Timing.** At frame k, after tracking, the focus measure
      (:func:`microservo.cosim.vision.focus.region_focus_measure`, ``focus.method``) of the rendered
      frame is computed in the ``focus.window_px`` window centred on the feature's
      tracked position; :class:`microservo.controllers.focus_servo.HillClimbFocus` turns it and the
      frame's encoder z into a Z target, applied over [kT, (k+1)T] as the FMU's Z
      position move (mode 1; X, Y, THETA stay in velocity mode).
      ``controller.latency_frames`` delays the X/Y command only.
    * **Templates follow the sharpening image.** A template cut in a blurred frame
      matches a sharper one poorly (its SSD minimum moves by a good part of a pixel over a
      few Δ of focus change), so whenever the feature's focus measure exceeds
      ``retemplate_gain`` times its value in the frame the templates were cut from,
      they are re-cut at the tracked positions of the current frame (only ever from
      a sharper frame). A re-cut that finds too little texture keeps the old ones.
    * In ROI mode, squares around every predicted feature large enough for a re-cut
      (template, its context and the search radius) and the focus window are rendered
      beside the tracker's windows; the measure is always computed on rendered pixels.
    """

    def __init__(self, master, state):
        self.master = master
        self.fc = master.scenario.focus
        self.delta_m = float(master.optics.depth_of_field_m)
        self.law = HillClimbFocus(self.fc.step_dof * self.delta_m, first_direction=self.fc.first_direction,
                                  max_probes=self.fc.max_probes)
        self.z_start_m = float(state.x_true[AXIS_INDEX["z"]])
        self.d0_m = self.fc.start_defocus_um * 1e-6
        # frame 0 for the selection: the part point at the image centre is d0 out of focus
        # (a point at height h is in focus at Z = focus_z - h); start() then places the focus
        # for the selected feature's own height
        w, h = master.optics.image_size
        pose0 = np.array(state.x_true, dtype=float)
        self.height_m = self._feature_height(((w - 1) / 2.0, (h - 1) / 2.0), pose0)
        master.camera.focus_z_m = self.z_start_m - self.d0_m + self.height_m
        self.z_focus_m = self.z_start_m - self.d0_m
        self.x_target = np.zeros(4)
        self.x_target[AXIS_INDEX["z"]] = float(state.x_enc[AXIS_INDEX["z"]])
        self.f_templates: float | None = None  # focus measure of the frame the templates were cut from
        self.stopped = False
        self.rec: dict[str, list] = {k: [] for k in ("t", "F", "z_enc", "z_true", "z_target", "phase", "recut")}
        self._cost: list[float] = []

    def explain_selection(self, exc: Exception) -> InputError:
        return InputError(f"focus.start_defocus_um = {self.fc.start_defocus_um}: frame 0 is "
                          f"{abs(self.d0_m) / self.delta_m:.2f} Δ out of focus and the tracker cannot select "
                          f"features in it ({exc}); allowed: a start defocus with texture left, about 2 Δ "
                          f"({2 * self.delta_m * 1e6:.1f} µm) at most")

    def _feature_height(self, x_px, pose) -> float:
        o = self.master.optics
        p = part_from_pixels(np.asarray(x_px, float)[None], pose, o.magnification, o.pixel_pitch_m, o.image_size,
                             **o.mount)[0]
        # sample (0, 0) of a tiny raster sits at the origin (2x2: Scene.raster fails on 1x1 today)
        _, h = self.master.scene.raster((1e-9, 1e-9), (float(p[0]), float(p[1])), (2, 2))
        return 0.0 if h is None else float(h[0, 0])

    def start(self, frame0, x0, pose0):
        """After selection in frame 0: check the feature index, place the focus for the feature's height."""
        n = len(x0)
        if not 0 <= self.fc.feature < n:
            raise InputError(f"focus.feature = {self.fc.feature}: out of range; {n} feature(s) were selected, "
                             f"allowed 0..{n - 1}")
        h = self._feature_height(x0[self.fc.feature], pose0)
        if h != self.height_m:
            cam = self.master.camera
            cam.focus_z_m = self.z_start_m - self.d0_m + h
            frame0 = cam.render(pose0, 0)
            try:
                x0 = self.master.tracker.select(frame0, points=x0)
            except TrackerError as exc:
                raise self.explain_selection(exc) from None
        self.height_m = h
        self.z_focus_m = self.master.camera.focus_z_m - h
        return frame0, x0

    def rois(self, rois, predicted, state):
        """The frame's render rectangles (ROI mode): squares around every predicted feature large
        enough to re-cut its template wherever the search finds it, and the focus window."""
        if rois is None:
            return None
        f = self.master.scenario.features
        half_t = f.template_px // 2 + 4 + f.search_radius_px + 2  # template + gradient + smoothing + search
        half_f = self.fc.window_px // 2 + f.search_radius_px + 2
        out = list(rois)
        for i, p in enumerate(predicted):
            c, r = (int(round(v)) for v in p)
            half = max(half_t, half_f) if i == self.fc.feature else half_t
            out.append((c - half, r - half, 2 * half + 1, 2 * half + 1))
        return out

    def measure(self, frame, pos) -> float:
        """Focus measure of the ``window_px`` window centred on ``pos`` (kept inside the frame)."""
        h = self.fc.window_px // 2
        rows, cols = frame.shape
        c = min(max(int(round(pos[0])), h), cols - 1 - h)
        r = min(max(int(round(pos[1])), h), rows - 1 - h)
        return region_focus_measure(frame[r - h:r + h + 1, c - h:c + h + 1], self.fc.method,
                                    optics=self.master.optics)

    def frame(self, t_k, frame, x, state) -> None:
        """One frame: measure, law, maybe re-cut templates; ``frame`` None once the run has stopped."""
        iz = AXIS_INDEX["z"]
        z_enc, z_true = float(state.x_enc[iz]), float(state.x_true[iz])
        recut = False
        if frame is None:
            if not self.stopped:  # safe stop: hold Z where it is
                self.stopped = True
                self.x_target[iz] = z_enc
            f, phase = float("nan"), "stopped"
        else:
            t0 = time.perf_counter()
            f = self.measure(frame, x[self.fc.feature])
            self.x_target[iz] = self.law.update(f, z_enc)
            phase = self.law.phase
            gain = self.fc.retemplate_gain
            if self.f_templates is None:
                self.f_templates = f  # frame 0: the templates were cut from it
            elif gain > 0 and f >= gain * self.f_templates:
                try:
                    self.master.tracker.select(frame, points=x)
                    self.f_templates, recut = f, True
                except TrackerError:
                    pass  # too little texture in this frame: keep the old templates
            self._cost.append(time.perf_counter() - t0)
        for key, v in zip(("t", "F", "z_enc", "z_true", "z_target", "phase", "recut"),
                          (t_k, f, z_enc, z_true, float(self.x_target[iz]), phase, recut)):
            self.rec[key].append(v)

    def median_cost_s(self) -> float:
        return float(np.median(self._cost)) if self._cost else 0.0

    def series(self) -> FocusSeries:
        r = self.rec
        return FocusSeries(np.array(r["t"]), np.array(r["F"]), np.array(r["z_enc"]), np.array(r["z_true"]),
                           np.array(r["z_target"]), np.array(r["phase"]), np.array(r["recut"], dtype=bool),
                           self.z_focus_m, self.fc.feature, self.height_m, self.law.z_peak_m,
                           self.fc.band_dof * self.delta_m, self.delta_m, len(self.law.samples))
