"""The co-simulation master: stage FMU, microscope camera, SSD tracker and the eq. 17 controller, one vision period at a time.

Loop timing (:mod:`microservo.analysis.models` models exactly this): at frame k, t = kT,

1. the camera images the stage's TRUE pose (thermal growth included); with
   ``camera.exposure_s > 0`` it integrates the true motion over [t_k - exposure_s, t_k],
   read from the stage-rate record of the last period (:func:`exposure_motion`);
2. the tracker measures the features x(k) (px), searching around the position
   predicted from the command that acted during the last period, through the
   controller's map corrected by the motion measured so far
   (:mod:`microservo.cosim.loop.predictor`); a feature not
   within its search radius there is searched for again within ``features.reach_px``
   (:meth:`Master._reacquire`), counted as a prediction miss, and reported lost only
   when that search does not find it either;
3. the controller computes u(k) = -K (x(k) - x_D(k+1)) (eq. 17) from the
   deadbanded error, with the Jacobian at the measured features (eqs. 13-14), or with
   ``controller.jacobian = "online"`` the map estimated from the measured motion so far
   (:mod:`microservo.controllers.online_map`);
4. the command applied to the FMU's velocity inputs over [kT, (k+1)T] is
   u(k - d), d = ``controller.latency_frames`` (0 is eq. 15's own timing); with the
   rig's delays of ``[timing]`` the command u(k) takes effect instead at
   ``kT + d T + readout_s + compute_s + j_k`` (``j_k`` the jitter, drawn per frame from
   its own seeded stream, :func:`jitter_draws`), inside a period: the communication step
   holding that instant is split there (:meth:`StageDrive.step_frame_timed`) and the
   stage's PID sees the new command at its next tick (the record's command of frame k is
   then the one in effect at the period's end, and the tracker's prediction moves the
   features by the controller's map of the commanded displacement over the period);
5. the FMU advances one period T (its PID ticks at its own rate inside), in
   ``run.stage_samples_per_frame`` communication steps so the stage-rate series is
   recorded (the FMU's trajectory does not depend on the communication step).

A lost feature or an error beyond ``controller.diverge_px`` stops the run safely: the
velocity command is set to zero, the stage is stepped to rest for the remaining
frames, the run is marked, and everything recorded so far is kept.

With ``[focus] enabled`` (:class:`microservo.cosim.loop.focus_loop.FocusLoop`), after
step 3 the focus measure of one feature's window in frame k drives Z by a position
move over [kT, (k+1)T]; without it nothing of the above changes.
"""
from __future__ import annotations

import time
from collections import deque

import numpy as np

from microservo.controllers.deadband import apply_deadband
from microservo.controllers.jacobian import stage_jacobian
from microservo.controllers.law import control_input, limit_velocity
from microservo.controllers.online_map import OnlineMap
from microservo.controllers.projection import part_from_pixels
from microservo.cosim import components
from microservo.cosim.loop import setup_memo
from microservo.cosim.loop.drive import StageDrive
from microservo.cosim.loop.focus_loop import FocusLoop
from microservo.cosim.loop.predictor import MotionPredictor
from microservo.cosim.loop.record import Recorder, Run, project_part_points_at_poses
from microservo.cosim.loop.setup_memo import SetupMemo
from microservo.cosim.microscope.camera import make_noise_bank
from microservo.cosim.microscope.scene import Scene
from microservo.cosim.output.terminal import progress as progress_bar
from microservo.cosim.scenario import Scenario
from microservo.errors import InputError, TrackerError
from microservo.fmus.axes import AXIS_INDEX
from microservo.fmus.interface import Stage
from microservo.native import backend as native_backend


def exposure_motion(camera, rec: Recorder, samples_per_frame: int, offset) -> np.ndarray | None:
    """The true poses the camera integrates over for the frame at the last stage sample, or None
    (``camera.exposure_s = 0``). The last frame period's stage samples (``samples_per_frame + 1``
    of them, shifted by the start ``offset`` like the rendered pose) are the motion record
    (:meth:`microservo.cosim.microscope.camera.Camera.exposure_motion`)."""
    if camera.exposure_s == 0.0:
        return None
    t, poses = rec.last_stage_samples(samples_per_frame + 1)
    poses[:, :2] += offset
    return camera.exposure_motion(t, poses, t[-1])


def jitter_draws(timing, n: int, seed: int) -> np.ndarray:
    """The per-frame extra delays (s) of ``timing`` (a :class:`~microservo.cosim.scenario.TimingSection`) for
    ``n`` frames: uniform in [0, jitter_s], or jitter_s with probability late_probability (``'late'``), from
    ``numpy.random.default_rng([seed, 0x7173])`` (a stream of its own: the other draws of a run stay the same)."""
    rng = np.random.default_rng([int(seed), 0x7173])
    if timing.jitter_distribution == "late":
        return np.where(rng.random(n) < timing.late_probability, timing.jitter_s, 0.0)
    return rng.uniform(0.0, 1.0, n) * timing.jitter_s


def timed(timing) -> bool:
    """Whether ``timing`` moves commands inside the period (any of readout, compute, jitter > 0)."""
    return bool(timing.readout_s > 0 or timing.compute_s > 0 or timing.jitter_s > 0)


def step_region(step_vec_px, image_size, overshoot: float = 0.2) -> tuple[float, float, float, float]:
    """Where a feature may start so that the step (plus ``overshoot`` of it) keeps it in the frame.

    Returns ``(x0, y0, x1, y1)`` in pixels; the tracker keeps its search window's reach inside it
    (:meth:`microservo.cosim.vision.tracker.SSDTracker.select`).
    """
    w, h = image_size
    reach = np.asarray(step_vec_px, dtype=float) * (1.0 + overshoot)
    return (max(0.0, -reach[0]), max(0.0, -reach[1]), w - max(0.0, reach[0]), h - max(0.0, reach[1]))


class Master:
    """Builds the parts of one scenario and runs it (the one object whose state is the loop).

    ``stage`` and ``scene``, when given, are parts of this scenario built beforehand (a batch of
    runs reuses them): the stage at its start (new or ``reset()``), which the master does not
    close; the scene as :func:`microservo.cosim.components.build_scene` would build it.
    ``memo``: a :class:`~microservo.cosim.loop.setup_memo.SetupMemo` the runs of a batch share,
    from which the noise bank, frame 0 with its features, and the law are taken when an earlier
    run made them (the same values: the run's record is the same bit for bit).
    """

    def __init__(self, scenario: Scenario, *, stage: Stage | None = None, scene: Scene | None = None,
                 memo: SetupMemo | None = None):
        self.scenario = scenario
        self.memo = memo
        self.optics = components.build_optics(scenario)
        self.scene = components.build_scene(scenario) if scene is None else scene
        bank = None
        if memo is not None:
            (w, h), seed = self.optics.image_size, scenario.run.seed
            bank, _ = memo.get("noise bank", (seed, w, h), lambda: make_noise_bank(seed, w, h))
        self.camera = components.build_camera(scenario, self.optics, self.scene, noise_bank=bank)
        self.tracker = components.build_tracker(scenario)
        self._owns_stage = stage is None
        self.stage = components.build_stage(scenario) if stage is None else stage
        self.drive = StageDrive(self.stage, scenario.controller.dofs, scenario.stage.command,
                                z_position=scenario.focus.enabled)

    def close(self) -> None:
        if self._owns_stage:
            self.stage.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _first_move_px(self, step_vec, pose0) -> np.ndarray | None:
        """Where the controller's first moves take the image, for a step of ``step_vec`` (px, (2,)).

        The controller commands the stage motion its map says gives the step, ``J_ctrl^-1 s``; the image moves by
        the true map of it, ``J J_ctrl^-1 s`` (at the image centre, the translation dofs): the step itself when the
        map is right, turned and scaled as the map is wrong (a camera turned against the stage, ``controller.map_*``).
        None when the servo does not move both of X and Y."""
        dofs = tuple(self.scenario.controller.dofs)
        if not {"x", "y"} <= set(dofs):
            return None
        centre = np.array([[w / 2.0 for w in self.optics.image_size]])
        enc = np.asarray(pose0, dtype=float)
        cols = [dofs.index("x"), dofs.index("y")]
        J_true = stage_jacobian(centre, self.optics, enc, dofs=dofs)[:, cols]
        J_ctrl = components.ControllerJacobian(self.scenario, self.optics)(centre, enc)[:, cols]
        if not np.all(np.isfinite(J_ctrl)) or abs(np.linalg.det(J_ctrl)) < 1e-12 * np.abs(J_ctrl).max() ** 2:
            return None
        return J_true @ np.linalg.solve(J_ctrl, np.asarray(step_vec, dtype=float))

    def _select(self, frame0, pose0, step_vec, focus):
        """Features of frame 0 inside the region the step keeps in the frame (px, (M, 2)).

        Chosen features (``features.points_px`` empty) also stay clear of where the controller's first moves take
        the image (:meth:`_first_move_px`) when its map is wrong, where the frame leaves room for them."""
        sc = self.scenario
        region = step_region(step_vec, self.optics.image_size)
        first = None if sc.features.points_px else self._first_move_px(step_vec, pose0)
        if first is not None and not np.allclose(first, step_vec, rtol=0.0, atol=0.5):
            both = step_region(first, self.optics.image_size)
            both = (max(region[0], both[0]), max(region[1], both[1]), min(region[2], both[2]), min(region[3], both[3]))
            try:
                return self.tracker.select(frame0, n=sc.features.count, region=both)
            except TrackerError:  # no room, or too few features there: the step's region alone
                pass
        try:
            x0 = self.tracker.select(frame0, points=sc.features.points_px or None, n=sc.features.count, region=region)
        except TrackerError as exc:
            if focus is not None:
                raise focus.explain_selection(exc) from None
            key = "features.points_px" if sc.features.points_px else "features.count"
            raise InputError(f"{key}: {exc}, in frame 0 of scene.name = {sc.scene.name!r} at "
                             f"{self.optics.object_pixel_m[0] * 1e6:.4g} µm per pixel (optics.objective = "
                             f"{sc.optics.objective!r}, camera.pixel_pitch_um = {sc.camera.pixel_pitch_um:g}); "
                             "choose features on texture, or a scene, objective or pixel pitch that resolves "
                             "it") from None
        outside = [i for i, p in enumerate(x0) if not (region[0] <= p[0] <= region[2] and region[1] <= p[1] <= region[3])]
        if outside:
            raise InputError(f"features.points_px: feature(s) {outside} would leave the frame during the step of "
                             f"{sc.step.px} px at {sc.step.direction_deg} deg; allowed: columns "
                             f"{region[0]:.0f}..{region[2]:.0f}, rows {region[1]:.0f}..{region[3]:.0f}")
        return x0

    def _start(self, pose0, step_vec, focus):
        """Frame 0 and the features selected in it; from the memo when an earlier run of the same start made
        them (the camera then prepared for the frames after frame 0, the tracker given their selection)."""
        if self.memo is None or focus is not None:
            frame0 = self.camera.render(pose0, 0)
            return frame0, self._select(frame0, pose0, step_vec, focus)

        def make():
            frame = self.camera.render(pose0, 0)
            return frame, self._select(frame, pose0, step_vec, None), self.tracker.state()

        (frame0, x0, state), made = self.memo.get("start", setup_memo.start_key(self.scenario, pose0), make)
        if not made:
            self.camera.prepare(pose0)
            self.tracker.restore(state)
        return frame0, x0.copy()

    def _law(self, J0, constant_J):
        """The eq. 17 law of the scenario at frame 0's Jacobian ``J0`` and, when J is constant, its gain."""
        def make():
            law = components.build_law(self.scenario, J0)
            return law, (law.gain(J0) if constant_J else None)

        if self.memo is None:
            return make()
        return self.memo.get("law", setup_memo.law_key(self.scenario, J0) + repr(constant_J), make)[0]

    def _reacquire(self, k, state, render_pose, motion, predicted, missed, res_positions, frame, roi_mode, focus):
        """The features ``missed`` (bool, (M,)) were not within the search radius of their prediction (lost, or
        found where the others' motion says they are not: :func:`strays`): search
        ``features.reach_px`` around it (:meth:`SSDTracker.reacquire`) in frame ``k`` (rendered again with the
        wider rectangles where only windows were rendered: the same pixels, the camera's noise is per frame) and
        track the frame from what it found, each feature's find checked against the others' (:func:`consensus`).
        Returns the new result and the frame."""
        reach = self.scenario.features.reach_px
        which = np.flatnonzero(missed)
        if frame is None or roi_mode:
            rois = self.tracker.windows(predicted) + self.tracker.reach_windows(predicted, which, reach)
            if focus is not None:
                rois = focus.rois(rois, predicted, state)
            pose = render_pose(state.x_true)
            frame = (self.camera.render(pose, k, rois=rois) if motion is None
                     else self.camera.render(pose, k, rois=rois, motion=motion))
        radius = self.tracker.search_radius_px
        found = consensus(self.tracker.reacquire(frame, predicted, which, reach), predicted, missed, res_positions,
                          radius)
        res = self.tracker.track(frame, predicted=found)
        stray = strays(res.positions - predicted, res.lost, radius)  # judged again, now that the others are found
        if stray.any():
            missed |= stray
            res = self.tracker.track(frame, predicted=consensus(res.positions, predicted, stray, res.positions, radius))
        return res, frame

    def run(self, progress: bool = False) -> Run:
        """Run the scenario from t = 0 to ``run.duration_s``; returns the frozen record."""
        sc = self.scenario
        native_backend.prepare()  # every kernel built or loaded now, before the clock starts (once per process)
        c = sc.controller
        T = 1.0 / sc.run.frame_rate_hz
        n_frames = int(round(sc.run.duration_s * sc.run.frame_rate_hz)) + 1
        substeps = sc.run.stage_samples_per_frame
        rng = np.random.default_rng([sc.run.seed, 0x5E])
        offset = rng.uniform(-1.0, 1.0, 2) * sc.run.start_jitter_px * self.optics.object_pixel_m
        roi_mode = sc.run.render == "roi"
        # ROI mode without the focus servo: the camera renders the tracker's windows stacked and the
        # tracker reads them as they are (Camera.render_windows, SSDTracker.track_windows: the same
        # pixels and results as a frame holding them)
        stack_mode = roi_mode and not sc.focus.enabled
        width, height = self.optics.image_size
        off_x, off_y = offset.tolist()
        dofs = tuple(c.dofs)

        def render_pose(x_true):
            pose = np.array(x_true, dtype=float)
            pose[:2] += offset
            return pose

        state = self.stage.state()
        pose0 = render_pose(state.x_true)
        focus = FocusLoop(self, state) if sc.focus.enabled else None  # sets the camera focus for the Z step
        ang = np.deg2rad(sc.step.direction_deg)
        step_vec = sc.step.px * np.array([np.cos(ang), np.sin(ang)])
        frame0, x0 = self._start(pose0, step_vec, focus)
        if focus is not None:
            frame0, x0 = focus.start(frame0, x0, pose0)
        o = self.optics
        part_pts = part_from_pixels(x0, pose0, o.magnification, o.pixel_pitch_m, o.image_size, **o.mount)
        x_d = x0 + step_vec
        jacobian = components.ControllerJacobian(sc, o)  # the controller's map, not the true one
        J0 = jacobian(x0, np.array(state.x_enc, dtype=float))
        # Without the rotation dof (or with a calibrated map) the Jacobian does not depend on where
        # the features are (eqs. 13-14: translation columns are m/s): J and the gain are computed once.
        constant_J = jacobian.constant
        law, K0 = self._law(J0, constant_J)
        # controller.jacobian = "online": the map is estimated from the measured motion (Broyden's update);
        # otherwise the tracker's prediction learns the map's error from the motion measured (MotionPredictor)
        online = OnlineMap(J0[:2, :2]) if jacobian.online else None
        predictor = MotionPredictor(self.tracker.search_radius_px)

        queue: deque = deque([np.zeros(len(dofs))] * c.latency_frames)
        fractional = timed(sc.timing)
        if fractional:  # the rig's delays: each command's instant of effect, in stage time
            delays = c.latency_frames * T + sc.timing.readout_s + sc.timing.compute_s + jitter_draws(
                sc.timing, n_frames, sc.run.seed)
            pending: list = []  # (t_effect_s, u) in time order
            u_now = np.zeros(len(dofs))
        rec = Recorder(len(x0))
        rec.stage_state(state)
        cost_render, cost_track, cost_control, cost_fmu = (rec.cost[k].append for k in ("render", "track", "control",
                                                                                        "fmu"))
        status, message = "ok", ""
        predicted = x0.copy()
        stopped = False
        bar = progress_bar(n_frames, f"{sc.optics.objective} run", "frame", enabled=progress)
        loop_start = time.perf_counter()
        for k in range(n_frames):
            t_k = k * T
            u_apply = np.zeros(len(dofs))
            frame = x = None
            if not stopped:
                t0 = time.perf_counter()
                motion = None if k == 0 else exposure_motion(self.camera, rec, substeps, offset)
                if stack_mode and k > 0:
                    wins = self.tracker.window_array(predicted)
                    if _inside(wins, width, height):  # the windows alone, stacked: no frame is built
                        xt = state.x_true.tolist()  # render_pose on floats (the same sums)
                        stack = self.camera.render_windows((xt[0] + off_x, xt[1] + off_y, xt[2], xt[3]), k, wins,
                                                           motion)
                        t1 = time.perf_counter()
                        res = self.tracker.track_windows(stack, predicted=predicted)
                    else:  # a window leaves the frame: that feature is lost (the frame path says so)
                        frame = self.camera.render(render_pose(state.x_true), k, rois=self.tracker.windows(predicted),
                                                   motion=motion)
                        t1 = time.perf_counter()
                        res = self.tracker.track(frame, predicted=predicted)
                else:
                    rois = self.tracker.windows(predicted) if roi_mode else None
                    if focus is not None:
                        rois = focus.rois(rois, predicted, state)
                    if k == 0:
                        frame = frame0
                    else:  # the exposure's motion is passed only when the camera has an exposure time
                        pose_k = render_pose(state.x_true)
                        frame = (self.camera.render(pose_k, k, rois=rois) if motion is None
                                 else self.camera.render(pose_k, k, rois=rois, motion=motion))
                    t1 = time.perf_counter()
                    res = self.tracker.track(frame, predicted=predicted)
                missed = None
                suspect = res.lost | strays(res.positions - predicted, res.lost, self.tracker.search_radius_px)
                if suspect.any() and sc.features.reach_px > 0:  # not where predicted: search again, wider
                    missed = suspect
                    res, frame = self._reacquire(k, state, render_pose, motion, predicted, missed, res.positions,
                                                 frame, roi_mode, focus)
                t2 = time.perf_counter()
                x = res.positions
                if online is None:
                    predictor.observe(x, res.lost)
                err = x - x_d
                worst = np.hypot(err[:, 0], err[:, 1]).max()
                if res.lost.any():
                    status, stopped = "lost", True
                    message = f"feature(s) {np.flatnonzero(res.lost).tolist()} lost at t = {t_k:.3f} s; stage stopped"
                elif worst > c.diverge_px:
                    status, stopped = "diverged", True
                    message = (f"feature error {worst:.1f} px exceeds controller.diverge_px = {c.diverge_px} "
                               f"at t = {t_k:.3f} s; stage stopped")
                if not stopped:
                    e_db = apply_deadband(err, c.deadband_px, c.deadband_mode)
                    if constant_J:
                        J = J0
                        u = limit_velocity(-(K0 @ e_db.ravel()), law.v_max)
                    elif online is not None:
                        online.observe(x, state.x_enc)
                        J = online.jacobian(len(x))
                        u = control_input(law, J, (x_d + e_db).ravel(), x_d.ravel())
                    else:
                        J = jacobian(x, np.array(state.x_enc, dtype=float))
                        u = control_input(law, J, (x_d + e_db).ravel(), x_d.ravel())
                    if fractional:
                        pending.append((t_k + delays[k], u))
                        changes, u_apply, moved = _period_changes(pending, u_now, t_k, T)
                        predicted = predictor.predict(x, (J @ moved).reshape(-1, 2))
                    else:
                        queue.append(u)
                        u_apply = queue.popleft()
                        predicted = predictor.predict(x, T * (J @ u_apply).reshape(-1, 2))
                t3 = time.perf_counter()
                cost_render(t1 - t0)
                cost_track(t2 - t1)
                cost_control(t3 - t2)
                rec.frame(t_k, x, err, res.residuals, res.lost, u_apply, missed)
            else:
                rec.stopped_frame(t_k, u_apply)
            if focus is not None:
                focus.frame(t_k, None if stopped else frame, None if stopped else x, state)
            t0 = time.perf_counter()
            z_target = None if focus is None else focus.x_target[AXIS_INDEX["z"]]
            if not fractional:
                samples = self.drive.step_frame(T, substeps, u_apply, z_target)
            elif stopped:  # stop at once: nothing pending reaches the stage
                pending.clear()
                u_now = np.zeros(len(dofs))
                samples = self.drive.step_frame_timed(T, substeps, u_now, (), z_target)
            else:
                samples = self.drive.step_frame_timed(T, substeps, u_now, changes, z_target)
                u_now = u_apply
            state = samples.last
            rec.stage_samples(samples)
            cost_fmu(time.perf_counter() - t0)
            bar.update(1)
        bar.close()
        loop_s = time.perf_counter() - loop_start
        frame_poses = rec.stage_at_frames(substeps)
        frame_poses[:, :2] += offset
        true_px = project_part_points_at_poses(part_pts, frame_poses, o)
        timings = rec.median_costs()
        timings["loop_s"] = loop_s  # wall time of the per-frame loop (setup and post-processing excluded)
        if focus is not None:
            timings["focus"] = focus.median_cost_s()
        if status != "ok" and sc.controller.jacobian == "model" and (o.camera_rotation_rad or o.camera_flip != "none"):
            message += f"; {components.mount_sentence(o)}"
        return Run(sc, status, message, rec.vision_series(true_px), rec.stage_series(), x_d, step_vec, offset,
                   part_pts, o, timings, focus=None if focus is None else focus.series(),
                   notes=tuple(getattr(self.stage, "notes", ())))


def strays(offsets: np.ndarray, lost: np.ndarray, radius_px: float) -> np.ndarray:
    """(M,) bool: the features found where the others' motion says they are not, a look-alike inside the search
    window while the feature itself lies outside it. The features move together, so with three or more found,
    a feature whose offset from its prediction (``offsets``, (M, 2) px) differs from the found features' median
    offset by more than ``radius_px`` on an axis strays."""
    if not lost.any():  # the usual frame: every feature found, all offsets within the radius of each other
        xs, ys = offsets.T.tolist()
        if max(xs) - min(xs) <= radius_px and max(ys) - min(ys) <= radius_px:
            return np.zeros(len(lost), bool)
    found = ~lost
    if found.sum() < 3:
        return np.zeros(len(lost), bool)
    median = np.median(offsets[found], axis=0)
    return found & (np.abs(offsets - median) > radius_px).any(axis=1)


def consensus(found: np.ndarray, predicted: np.ndarray, missed: np.ndarray, tracked: np.ndarray,
              radius_px: float) -> np.ndarray:
    """The wider search's finds, each checked against the others: the features move together (a translation of
    the part, plus a small turn), so a find whose offset from its prediction differs by more than ``radius_px``
    (per axis) from the median offset of all features (the missed ones' finds and the tracked ones' positions)
    is a look-alike elsewhere in the texture; its prediction becomes its own plus the median offset, which the
    tracker's normal search then refines. ``found``, ``predicted``, ``tracked`` (M, 2) px; ``missed`` (M,) bool."""
    offsets = np.where(missed[:, None], found - predicted, tracked - predicted)
    median = np.median(offsets, axis=0)
    out = found.copy()
    wrong = missed & (np.abs(offsets - median) > radius_px).any(axis=1)
    out[wrong] = predicted[wrong] + median
    return out


def _inside(wins: np.ndarray, width: int, height: int) -> bool:
    """Every window ``(x0, y0, w, h)`` of ``wins`` (N, 4) lies inside the ``width x height`` frame."""
    for x0, y0, w, h in wins.tolist():
        if x0 < 0 or y0 < 0 or x0 + w > width or y0 + h > height:
            return False
    return True


def _period_changes(pending: list, u_now, t_k: float, T: float):
    """The commands of ``pending`` (``(t_effect_s, u)``, popped) taking effect in ``[t_k, t_k + T)``.

    Returns ``(changes, u_end, moved)``: the ``(offset_s, u)`` of :meth:`StageDrive.step_frame_timed`, the
    command in effect at the period's end and the commanded displacement over the period (``int u dt``, m).
    """
    changes = []
    while pending and pending[0][0] < t_k + T * (1.0 - 1e-12):
        t_eff, u = pending.pop(0)
        changes.append((max(0.0, t_eff - t_k), u))
    moved, t, u_cur = np.zeros(len(u_now)), 0.0, u_now
    for off, u in changes:
        moved += u_cur * (off - t)
        t, u_cur = off, u
    moved += u_cur * (T - t)
    return changes, u_cur, moved


def run_scenario(scenario: Scenario, progress: bool = False, *, stage: Stage | None = None,
                 scene: Scene | None = None, memo: SetupMemo | None = None) -> Run:
    """Build the parts of ``scenario`` (those not given: :class:`Master`), run it, release the FMU it built."""
    with Master(scenario, stage=stage, scene=scene, memo=memo) as m:
        return m.run(progress=progress)
