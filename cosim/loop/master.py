"""The co-simulation master: the StageServo FMU, the microscope camera, the SSD
tracker and the eq. 17 controller stepped together, one vision period at a time.

Loop timing (analysis/ models exactly this): at frame k, t = kT,

1. the camera images the stage's TRUE pose (thermal growth included);
2. the tracker measures the features x(k) (px), searching around the position
   predicted from the command that acted during the last period;
3. the controller computes u(k) = -K (x(k) - x_D(k+1)) (eq. 17) from the
   deadbanded error, with the Jacobian at the measured features (eqs. 13-14);
4. the command applied to the FMU's velocity inputs over [kT, (k+1)T] is
   u(k - d), d = ``latency_frames`` (0 is eq. 15's own timing);
5. the FMU advances one period T (its PID ticks at 2.2 kHz inside), in
   ``stage_samples_per_frame`` communication steps so the stage-rate series is
   recorded (the FMU's trajectory does not depend on the communication step).

A lost feature or an error beyond ``diverge_px`` stops the run safely: the
velocity command is set to zero, the stage is stepped to rest for the remaining
frames, the run is marked, and everything recorded so far is kept.

With ``[focus] enabled`` (:class:`FocusLoop`), after step 3 the focus measure of one
feature's window in frame k drives Z by a position move over [kT, (k+1)T]
(section 5.3's extra degree of freedom); without it nothing of the above changes.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from microservo.controllers.deadband import apply_deadband
from microservo.controllers.jacobian import stage_jacobian
from microservo.controllers.law import ControlledActiveVision, control_input, image_space_weight, limit_velocity
from microservo.cosim.scenario import DOFS, Scenario
from microservo.errors import InputError, TrackerError

AXIS_INDEX = {name: i for i, name in enumerate(DOFS)}  # FMU axis order X, Y, Z, THETA


@dataclass(frozen=True)
class VisionSeries:
    """Vision-rate records, one row per frame (px, SI commands)."""
    t_s: np.ndarray                 # (K,)
    features_px: np.ndarray         # (K, M, 2) measured
    true_features_px: np.ndarray    # (K, M, 2) where the features really are (projection of the true pose)
    error_px: np.ndarray            # (K, M, 2) measured x - x_D, before the deadband
    residual: np.ndarray            # (K, M) SSD residual
    lost: np.ndarray                # (K, M) bool
    command: np.ndarray             # (K, n_dofs) u applied over [t_k, t_k + T], m/s or rad/s


@dataclass(frozen=True)
class StageSeries:
    """Stage-rate records (SI): axis order X, Y, Z, THETA."""
    t_s: np.ndarray          # (N,)
    x_true: np.ndarray       # (N, 4)
    x_enc: np.ndarray        # (N, 4)
    current_a: np.ndarray    # (N, 4)
    saturated: np.ndarray    # (N, 4) bool


@dataclass(frozen=True)
class Run:
    scenario: Scenario
    status: str                      # "ok" | "lost" | "diverged"
    message: str
    vision: VisionSeries
    stage: StageSeries
    desired_px: np.ndarray           # (M, 2)
    step_vector_px: np.ndarray       # (2,)
    start_offset_m: np.ndarray       # (2,) seeded placement offset of the part
    part_points_m: np.ndarray        # (M, 2) the features' points on the part (for true positions at any pose)
    timings_s: dict = field(default_factory=dict)   # median seconds per frame for each part
    focus: "FocusSeries | None" = None               # the focus servo's record (scenario [focus] enabled)

    def true_features_at_stage_rate(self) -> np.ndarray:
        """(N, M, 2) true pixel positions of the features at every stage-rate sample."""
        poses = np.array(self.stage.x_true, dtype=float)
        poses[:, :2] += self.start_offset_m
        return project_part_points_at_poses(self.part_points_m, poses, build_optics(self.scenario))


def scenario_stage_params(scenario: Scenario) -> dict:
    """FMU parameters implied by the scenario: thermal settings, then the user's overrides."""
    params: dict = {}
    if scenario.thermal.dT_K:
        params["dT_amp"] = scenario.thermal.dT_K
        params["tau_thermal"] = scenario.thermal.tau_s
    params.update(scenario.stage.params)
    return params


def build_optics(scenario: Scenario):
    from microservo.cosim.microscope.optics import objective

    return objective(scenario.optics.objective)


def build_scene(scenario: Scenario):
    from microservo.cosim.microscope import scene as scenes

    s = scenario.scene
    if s.name == "image":
        base = Path(scenario.base_dir)
        image = base / s.image
        if not image.is_file():
            raise InputError(f"scene.image = {s.image!r}: no such file ({image})")
        if s.height_map and not (base / s.height_map).is_file():
            raise InputError(f"scene.height_map = {s.height_map!r}: no such file ({base / s.height_map})")
        if s.height_map and not s.height_scale_um > 0:
            raise InputError(f"scene.height_scale_um = {s.height_scale_um!r}: with a height map it must be > 0 µm")
        hm = str(base / s.height_map) if s.height_map else None
        return scenes.from_image(str(image), s.pixel_size_um * 1e-6, height_map_path=hm,
                                 height_scale_m=s.height_scale_um * 1e-6 if hm else 1.0)
    return getattr(scenes, s.name)()


def build_law(scenario: Scenario, J0: np.ndarray) -> ControlledActiveVision:
    """The eq. 17 law of the scenario; ``controller.l`` is in image units, L = l J0^T J0
    (:func:`microservo.controllers.law.image_space_weight`) with J0 the stage Jacobian at frame 0."""
    c = scenario.controller
    n_rows = J0.shape[0]
    q = np.asarray(scenario.q_value, dtype=float)
    if q.ndim == 1:
        q = np.diag(q)
    if q.ndim == 2 and q.shape != (n_rows, n_rows):

        raise InputError(f"controller.q: a {q.shape[0]}x{q.shape[1]} matrix was given but {n_rows // 2} features "
                          f"need {n_rows}x{n_rows}")
    L = image_space_weight(J0, c.l)
    T = 1.0 / scenario.run.frame_rate_hz
    v_max = np.array([c.v_max_mm_s * 1e-3 if d != "theta" else np.inf for d in c.dofs])
    return ControlledActiveVision(Q=q, L=L, T=T, v_max=v_max)


def step_region(step_vec_px, image_size, overshoot: float = 0.2) -> tuple[float, float, float, float]:
    """Where a feature may start so that the step (plus ``overshoot`` of it) keeps it in the frame.

    Returns ``(x0, y0, x1, y1)`` in pixels; the tracker adds its own border margin.
    """
    w, h = image_size
    reach = np.asarray(step_vec_px, dtype=float) * (1.0 + overshoot)
    return (max(0.0, -reach[0]), max(0.0, -reach[1]), w - max(0.0, reach[0]), h - max(0.0, reach[1]))


def project_part_points_at_poses(part_points_m, poses, optics) -> np.ndarray:
    """(N, M, 2) pixel positions of part points seen at each of N stage poses (X, Y, Z, theta)."""
    from microservo.controllers.projection import project_part_points

    out = np.empty((len(poses), len(part_points_m), 2))
    for i, pose in enumerate(poses):
        out[i], _ = project_part_points(part_points_m, pose, optics.magnification, optics.pixel_pitch_m,
                                        optics.image_size)
    return out


class Master:
    """Builds the parts of one scenario and runs it (the one object whose state is the loop)."""

    def __init__(self, scenario: Scenario):
        from microservo.cosim.microscope.camera import Camera
        from microservo.cosim.vision.tracker import SSDTracker
        from microservo.fmus.stage import StageFMU

        self.scenario = scenario
        self.optics = build_optics(scenario)
        self.scene = build_scene(scenario)
        sc = scenario
        self.camera = Camera(self.optics, self.scene, seed=sc.run.seed, read_noise_grey=sc.camera.read_noise_grey,
                             full_well_e=20000.0 if sc.camera.shot_noise else None)
        self.tracker = SSDTracker(template_size=sc.features.template_px, search_radius_px=sc.features.search_radius_px)
        self.stage = StageFMU(scenario_stage_params(sc))
        self.dof_index = [AXIS_INDEX[d] for d in sc.controller.dofs]

    def close(self) -> None:
        self.stage.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def run(self, progress: bool = False) -> Run:
        sc = self.scenario
        T = 1.0 / sc.run.frame_rate_hz
        n_frames = int(round(sc.run.duration_s * sc.run.frame_rate_hz)) + 1
        substeps = sc.run.stage_samples_per_frame
        rng = np.random.default_rng([sc.run.seed, 0x5E])
        offset = rng.uniform(-1.0, 1.0, 2) * sc.run.start_jitter_px * self.optics.object_pixel_m
        roi_mode = sc.run.render == "roi"
        dofs = sc.controller.dofs

        def render_pose(state_x_true):
            pose = np.array(state_x_true, dtype=float)
            pose[:2] += offset
            return pose

        state = self.stage.state()
        pose0 = render_pose(state.x_true)
        focus = FocusLoop(self, state) if sc.focus.enabled else None  # sets the camera focus for the Z step
        frame0 = self.camera.render(pose0, 0)
        pts = sc.features.points_px or None
        ang = np.deg2rad(sc.step.direction_deg)
        step_vec = sc.step.px * np.array([np.cos(ang), np.sin(ang)])
        region = step_region(step_vec, self.optics.image_size)
        try:
            x0 = self.tracker.select(frame0, points=pts, n=sc.features.count, region=region)
        except TrackerError as exc:
            if focus is None:
                raise
            raise focus.explain_selection(exc) from None
        outside = [i for i, p in enumerate(x0) if not (region[0] <= p[0] <= region[2] and region[1] <= p[1] <= region[3])]
        if outside:
            raise InputError(f"features.points_px: feature(s) {outside} would leave the frame during the step of "
                             f"{sc.step.px} px at {sc.step.direction_deg} deg; allowed: columns {region[0]:.0f}..{region[2]:.0f}, "
                             f"rows {region[1]:.0f}..{region[3]:.0f}")
        if focus is not None:
            frame0, x0 = focus.start(frame0, x0, pose0)
        m_feat = len(x0)
        from microservo.controllers.projection import part_from_pixels
        part_pts = part_from_pixels(x0, pose0, self.optics.magnification, self.optics.pixel_pitch_m,
                                    self.optics.image_size)
        x_d = x0 + step_vec
        J0 = stage_jacobian(x0, self.optics, np.array(state.x_enc, dtype=float), dofs=tuple(dofs))
        law = build_law(sc, J0)
        # Without the rotation dof the Jacobian does not depend on where the features are
        # (eqs. 13-14: translation columns are m/s), so J and the eq. 17 gain are computed once.
        constant_J = "theta" not in dofs
        K0 = law.gain(J0) if constant_J else None

        queue: deque = deque([np.zeros(len(dofs))] * sc.controller.latency_frames)
        v_cmd = np.zeros(4)
        rec_t, rec_x, rec_err, rec_res, rec_lost, rec_u = [], [], [], [], [], []
        st_t, st_true, st_enc, st_cur, st_sat = [], [], [], [], []
        tim = {"fmu": [], "render": [], "track": [], "control": []}
        status, message = "ok", ""
        predicted = x0.copy()
        stopped = False

        def record_stage(st):
            st_t.append(st.time)
            st_true.append(np.array(st.x_true))
            st_enc.append(np.array(st.x_enc))
            st_cur.append(np.array(st.current))
            st_sat.append(np.array(st.saturated, dtype=bool))

        record_stage(state)
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=n_frames, unit="frame", desc=f"{sc.optics.objective} run", leave=False)
        loop_start = time.perf_counter()
        for k in range(n_frames):
            t_k = k * T
            pose_true = render_pose(state.x_true)
            u_apply = np.zeros(len(dofs))
            if not stopped:
                t0 = time.perf_counter()
                rois = self.tracker.windows(predicted) if roi_mode else None
                if focus is not None:
                    rois = focus.rois(rois, predicted, state)
                frame = frame0 if k == 0 else self.camera.render(pose_true, k, rois=rois)
                t1 = time.perf_counter()
                res = self.tracker.track(frame, predicted=predicted)
                t2 = time.perf_counter()
                x = res.positions
                err = x - x_d
                if np.any(res.lost):
                    status, stopped = "lost", True
                    message = f"feature(s) {np.flatnonzero(res.lost).tolist()} lost at t = {t_k:.3f} s; stage stopped"
                elif np.max(np.hypot(err[:, 0], err[:, 1])) > sc.controller.diverge_px:
                    status, stopped = "diverged", True
                    message = (f"feature error {np.max(np.hypot(err[:, 0], err[:, 1])):.1f} px exceeds "
                               f"controller.diverge_px = {sc.controller.diverge_px} at t = {t_k:.3f} s; stage stopped")
                if not stopped:
                    e_db = apply_deadband(err, sc.controller.deadband_px, sc.controller.deadband_mode)
                    if constant_J:
                        J = J0
                        u = limit_velocity(-(K0 @ e_db.ravel()), law.v_max)
                    else:
                        pose_enc = np.array(state.x_enc, dtype=float)
                        J = stage_jacobian(x, self.optics, pose_enc, dofs=tuple(dofs))
                        u = control_input(law, J, (x_d + e_db).ravel(), x_d.ravel())
                    queue.append(u)
                    u_apply = queue.popleft()
                    predicted = x + T * (J @ u_apply).reshape(-1, 2)
                t3 = time.perf_counter()
                tim["render"].append(t1 - t0)
                tim["track"].append(t2 - t1)
                tim["control"].append(t3 - t2)
                rec_x.append(x)
                rec_err.append(err)
                rec_res.append(res.residuals)
                rec_lost.append(res.lost)
            else:
                rec_x.append(np.full((m_feat, 2), np.nan))
                rec_err.append(np.full((m_feat, 2), np.nan))
                rec_res.append(np.full(m_feat, np.nan))
                rec_lost.append(np.zeros(m_feat, bool))
            rec_t.append(t_k)
            rec_u.append(u_apply)
            if focus is not None:
                focus.frame(t_k, None if stopped else frame, None if stopped else x, state)
            v_cmd[:] = 0.0
            v_cmd[self.dof_index] = u_apply
            t0 = time.perf_counter()
            # The frame's `substeps` communication steps in one call (StageFMU.step_samples: the
            # same FMU trajectory and stage-rate records as `substeps` step() calls, inputs set once).
            if focus is None:
                smp = self.stage.step_samples(T / substeps, substeps, v_cmd=v_cmd)
            else:
                smp = self.stage.step_samples(T / substeps, substeps, v_cmd=v_cmd, x_target=focus.x_target,
                                              mode=FocusLoop.MODES)
            state = smp.last
            st_t.extend(smp.t_s.tolist())
            st_true.extend(smp.x_true)
            st_enc.extend(smp.x_enc)
            st_cur.extend(smp.current)
            st_sat.extend(smp.saturated)
            tim["fmu"].append(time.perf_counter() - t0)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        # where the features really were at each frame: the stage sample at t_k is index k * substeps
        frame_poses = np.array(st_true)[::substeps][:n_frames].copy()
        frame_poses[:, :2] += offset
        true_px = project_part_points_at_poses(part_pts, frame_poses, self.optics)
        vision = VisionSeries(np.array(rec_t), np.array(rec_x), true_px, np.array(rec_err),
                              np.array(rec_res), np.array(rec_lost, dtype=bool), np.array(rec_u))
        stage = StageSeries(np.array(st_t), np.array(st_true), np.array(st_enc), np.array(st_cur),
                            np.array(st_sat, dtype=bool))
        loop_s = time.perf_counter() - loop_start
        timings = {k: float(np.median(v)) if v else 0.0 for k, v in tim.items()}
        timings["loop_s"] = loop_s  # wall time of the per-frame loop (setup and post-processing excluded)
        if focus is not None:
            timings["focus"] = focus.median_cost_s()
        return Run(sc, status, message, vision, stage, x_d, step_vec, offset, part_pts, timings,
                   focus=None if focus is None else focus.series())


# --------------------------------------------------------------------------- the focus servo (section 5.3)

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
      matches a sharper one poorly (its SSD minimum moves by up to ~1.5 px at 100X over
      13 µm of focus change), so whenever the feature's focus measure exceeds
      ``retemplate_gain`` times its value in the frame the templates were cut from,
      they are re-cut at the tracked positions of the current frame (only ever from
      a sharper frame). A re-cut that finds too little texture keeps the old ones.
    * In ROI mode, squares around every predicted feature large enough for a re-cut
      (template, its context and the search radius) and the focus window are rendered
      beside the tracker's windows; the measure is always computed on rendered pixels.
    """

    MODES = (0, 0, 1, 0)  # FMU command modes X, Y, Z, THETA: velocity, velocity, position, velocity

    def __init__(self, master: "Master", state):
        from microservo.controllers.focus_servo import HillClimbFocus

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
        from microservo.controllers.projection import part_from_pixels

        o = self.master.optics
        p = part_from_pixels(np.asarray(x_px, float)[None], pose, o.magnification, o.pixel_pitch_m, o.image_size)[0]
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
        from microservo.cosim.vision.focus import region_focus_measure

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


def run_scenario(scenario: Scenario, progress: bool = False) -> Run:
    """Build the parts of ``scenario``, run it, release the FMU."""
    with Master(scenario) as m:
        return m.run(progress=progress)
