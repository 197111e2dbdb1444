"""A task's master loop: two positioners, one fixed microscope with a turret, the phases in order.

One vision period T at a time, as the step master (:mod:`microservo.cosim.loop.master`) runs: the
frame of both bodies at their TRUE poses (:class:`~microservo.cosim.task.bodies.TwoBodyImager`), each
body's features tracked by an SSD tracker of its own, the phase's law computing a command, both
positioners stepped one period (their FMUs' own dynamics inside). What the controller knows is kept
apart from the truth: its **belief** of each body's pose is its positioner's encoder reading (the
part's grip offset as nominal), the optical axis and the focal plane as the turret's known offsets
say. Visual feedback corrects the rest.

**Registration** (``acquire``). Features are chosen on a body where the belief says that body is
seen, and each is located on the body's appearance model: the body alone rendered noise-free at its
believed pose (its texture is known, as from an image of the part taken once), searched by
``cv2.matchTemplate`` (normalized correlation) within ``features.reach_px`` and refined by the
tracker's own Lucas-Kanade. That gives each feature its coordinates on the body, ``l_i``. A body's image position is then, from its tracked features,

    p_b = mean_i (x_i - J l_i),        J the model's image map (px/m, eqs. 5-6),

and the relative error of a servo phase ``e = p_part - p_target - J (place + offset)`` (px): the
part's centre against its place on the target. The eq. 17 law moves the positioner by
``u = -K e`` with ``K`` from :func:`microservo.controllers.law.gain_matrix` for the positioner's map
(``+J`` for the manipulator, ``-J`` for the stage in a relative servo), ``Q`` Table 1's gain of the
objective in use (or ``controller.q``) and ``L = l J^T J``.
"""
from __future__ import annotations

import math
from collections import deque

import cv2
import numpy as np

from microservo.controllers.deadband import apply_deadband
from microservo.controllers.law import gain_matrix, limit_velocity
from microservo.cosim import components
from microservo.cosim.loop.drive import StageDrive
from microservo.cosim.loop.master import consensus, strays
from microservo.cosim.paper_table import TABLE1_Q
from microservo.cosim.task import mechanics
from microservo.cosim.task.bodies import BodyPoses, Chip, TwoBodyImager, Uncached, image_map
from microservo.cosim.task.record import PhaseResult, TaskFailed, TaskRecord
from microservo.cosim.task.spec import KINDS, Phase
from microservo.cosim.task.turret import ZOOM_PREFIX, offsets_m, zoom_optics, zoom_setting, zoom_step
from microservo.cosim.vision.depth import depth_from_focus
from microservo.cosim.vision.focus import region_focus_measure
from microservo.errors import InputError, TrackerError
from microservo.native import backend as native_backend

#: Half side of the window whose focus measure a feature contributes (px).
FOCUS_HALF_PX = 15
#: Frames a ``move_z`` phase waits after its last set-point, for the manipulator to come to rest.
Z_SETTLE_FRAMES = 3


def servo_tolerance_m(phase, deadband_px: float, px_per_m: float) -> float:
    """A servo phase's end tolerance (m): its ``tolerance_um``, or with 0 one and a half times the controller's
    deadband at the objective (half a pixel at least)."""
    if phase["tolerance_um"] > 0:
        return phase["tolerance_um"] * 1e-6
    return 1.5 * max(deadband_px, 0.5) / px_per_m


class TaskRunner:
    """Runs ``scenario``'s phases (``[[task]]``) on its stage and manipulator (module docstring).

    ``stage`` and ``manipulator``: the positioners (:class:`microservo.fmus.interface.Stage`), at their start;
    the runner does not close what it is given."""

    def __init__(self, scenario, *, stage=None, manipulator=None):
        if not scenario.task:
            raise InputError("task: the scenario has no [[task]] phases; a task scenario lists them in order")
        self.sc = sc = scenario
        self.T = 1.0 / sc.run.frame_rate_hz
        self._owned = []
        if stage is None:
            stage = components.build_stage(sc)
            self._owned.append(stage)
        if manipulator is None:
            manipulator = components.build_manipulator(sc)
            self._owned.append(manipulator)
        self.stage, self.manip = stage, manipulator
        self.stage_drive = StageDrive(stage, ("x", "y"), sc.stage.command, z_position=True)
        self.manip_drive = StageDrive(manipulator, ("x", "y"), sc.manipulator.command,
                                      z_position=True)
        p = sc.part
        self.size_m, self.thickness_m = p.size_um * 1e-6, p.thickness_um * 1e-6
        self.place_m = np.array(p.place_um, float) * 1e-6
        self.target_scene = components.build_scene(sc)
        self.chip = Chip(self.size_m, seed=p.seed, texture_contrast=p.texture_contrast)
        c = sc.camera
        self._camera_kwargs = dict(read_noise_grey=c.read_noise_grey, full_well_e=components.FULL_WELL_E if c.shot_noise else None,
                                   bit_depth=c.bit_depth, psf=c.psf)
        self._imagers: dict = {}
        self.rng = np.random.default_rng([sc.run.seed, 0x7A5C])
        self.record = TaskRecord(sc)

    def close(self) -> None:
        for s in self._owned:
            s.close()
        self._owned = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ geometry

    def _imager(self, name: str) -> TwoBodyImager:
        if name not in self._imagers:
            if name.startswith(ZOOM_PREFIX):  # one zoom setting at a time is kept
                for old in [k for k in self._imagers if k.startswith(ZOOM_PREFIX)]:
                    del self._imagers[old]
                optics = zoom_optics(self._imager(self.zoom_base).optics, float(name[len(ZOOM_PREFIX):]))
                self._imagers[name] = TwoBodyImager(optics, Uncached(self.target_scene), Uncached(self.chip),
                                                    seed=self.sc.run.seed, camera_kwargs=self._camera_kwargs)
                return self._imagers[name]
            else:
                optics = components.catalog_optics(self.sc, name) if name != self.sc.optics.objective else \
                    components.build_optics(self.sc)
            self._imagers[name] = TwoBodyImager(optics, self.target_scene, self.chip, seed=self.sc.run.seed,
                                                camera_kwargs=self._camera_kwargs)
        return self._imagers[name]

    def _target_xyz(self, stage_xyz) -> np.ndarray:
        """The target body's origin and surface (world, m) for the stage at ``stage_xyz``: the place's corner
        (where the chip's lower-left corner belongs) under the optical axis when the stage is at its start."""
        half = self.size_m / 2.0
        return np.array([stage_xyz[0] - self._stage0[0] + half - self.place_m[0],
                         stage_xyz[1] - self._stage0[1] + half - self.place_m[1], stage_xyz[2]])

    def _part_xyz(self, manip_xyz, grip) -> np.ndarray:
        """The part's centre (x, y) and imaged top face (z), world m, held at ``grip`` from the gripper."""
        return np.array([manip_xyz[0] + grip[0], manip_xyz[1] + grip[1], manip_xyz[2] + grip[2] + self.thickness_m])

    def _poses(self, believed: bool) -> BodyPoses:
        st, mn = (self.stage.state(), self.manip.state())
        s_xyz = (st.x_enc if believed else st.x_true)[:3]
        m_xyz = (mn.x_enc if believed else mn.x_true)[:3]
        target = self._target_xyz(s_xyz)
        if self.held:
            part = self._part_xyz(m_xyz, self.grip_belief if believed else self.grip)
        else:  # resting on the target: it moves with the stage
            part = target + (self.rest_belief if believed else self.rest)
        axis = self.axis_belief if believed else self.axis
        focal = self.focal_belief if believed else self.focal
        return BodyPoses(target, part, focal, tuple(axis))

    def _map(self) -> np.ndarray:
        """The model's image map J (2x2, px/m) of a body's displacement, at the objective in use."""
        return image_map(self._imager(self.objective).optics)

    # ------------------------------------------------------------------ time

    def _step(self, n_frames: int = 1, u=None, positioner: str = "manipulator", phase: Phase | None = None,
              measured=None) -> None:
        """``n_frames`` periods of both positioners: ``u`` (m/s, x, y) to ``positioner``, the other holding."""
        zero = np.zeros(2)
        for _ in range(n_frames):
            us, um = (u, zero) if positioner == "stage" and u is not None else (zero, zero if u is None else u)
            self.stage_drive.step_frame(self.T, self.sc.run.stage_samples_per_frame, us, self.stage_z)
            self.manip_drive.step_frame(self.T, self.sc.run.stage_samples_per_frame, um, self.manip_z)
            self.k += 1
            self._contact()
            self.record.frame(self, phase, measured)

    def _contact(self) -> None:
        """A held part cannot pass below the target's surface: it slips up in the gripper (and stays)."""
        if not self.held:
            return
        st, mn = self.stage.state(), self.manip.state()
        lower = mn.x_true[2] + self.grip[2]
        if lower < st.x_true[2]:
            self.grip[2] += st.x_true[2] - lower

    @property
    def t(self) -> float:
        return self.k * self.T

    def frame(self) -> np.ndarray:
        """The frame at the current time (both bodies at their true poses)."""
        return self._imager(self.objective).render(self._poses(False), self.k)

    # ------------------------------------------------------------------ features

    def _visible_mask(self, body: str, margin_px: int, border_px: int) -> np.ndarray:
        """Where the belief says ``body`` is seen, shrunk by ``margin_px`` and ``border_px`` from the frame's
        edge (uint8, (H, W))."""
        im = self._imager(self.objective)
        poses = self._poses(True)
        cover = im.coverage(poses) > 0.02
        if body == "target":  # nor where the part will lie when placed
            placed = BodyPoses(poses.target, np.array([*(poses.target[:2] + self.place_m), poses.part[2]]),
                               poses.focal_z_m, poses.axis_m)
            cover |= im.coverage(placed) > 0.02
        mask = (cover if body == "part" else ~cover).astype(np.uint8)
        h, w = mask.shape
        border = np.zeros_like(mask)
        border[border_px:h - border_px, border_px:w - border_px] = 1
        k = 2 * margin_px + 1
        return cv2.erode(mask, np.ones((k, k), np.uint8), borderValue=0) & border

    def acquire(self, body: str, count: int, frame: np.ndarray) -> dict:
        """Choose ``count`` features on ``body`` and register them on its appearance model (module docstring).

        Twice: the first registration says how far the body is from where the controller believes it (an
        unknown turret offset, a slipped grip), and the features are chosen again where it really is seen."""
        fe = self.sc.features
        reach = max(fe.reach_px, fe.search_radius_px)
        believed = self._visible_mask(body, 0, fe.template_px // 2 + fe.search_radius_px + 2)
        if believed.sum() == 0:
            raise TaskFailed(f"acquire: no part of the {body} is in view at {self.objective} (where the controller "
                             "believes it is); move it into view first")
        grey = frame.astype(np.float32)
        poses = self._poses(True)
        model = self._imager(self.objective).body_grey(body, poses)
        if body == "part" and self.held:  # where the move to its place keeps the features in view, if room
            move = self._map() @ (poses.target[:2] + self.place_m - poses.part[:2])
            after = cv2.warpAffine(believed, np.float32([[1, 0, -move[0]], [0, 1, -move[1]]]),
                                   believed.shape[::-1], flags=cv2.INTER_NEAREST)
            if (after & believed).sum() > 0.1 * believed.sum():
                believed = after & believed
        mask = believed
        for round_ in range(2):
            tracker = components.build_tracker(self.sc)
            x = self._choose(tracker, frame, grey, mask, count, body)
            shift = self._registered(frame, grey, model, x, reach)
            ok = np.all(np.isfinite(shift), axis=1)
            if ok.any():  # the body moves as one: a shift far from the others' median is a false match
                med = np.median(shift[ok], axis=0)
                ok &= np.all(np.abs(np.nan_to_num(shift - med, nan=np.inf)) <= 2.0, axis=1)
            if not ok.any():
                raise TaskFailed(f"acquire: none of the {body}'s {len(x)} features were found on its appearance "
                                 f"model within features.reach_px = {reach} px of where the controller believes it is")
            offset = -np.median(shift[ok], axis=0)  # where the body is seen against the belief, px
            moved = cv2.warpAffine(believed, np.float32([[1, 0, offset[0]], [0, 1, offset[1]]]),
                                   believed.shape[::-1], flags=cv2.INTER_NEAREST)
            if round_ == 1 or not moved.any():
                break
            mask = moved
        x, shift = x[ok], shift[ok]
        if not ok.all():
            x = tracker.select(frame, points=x)
        xyz = poses.part if body == "part" else poses.target
        local = self._imager(self.objective).to_body(x + shift, xyz, poses)
        self.features[body] = {"tracker": tracker, "x": x, "local": local}
        self.set_aside.pop(body, None)
        return {"body": body, "features": int(len(x)), "registration_px": (-offset).tolist()}

    def _registered(self, frame, grey, model, x, reach: int) -> np.ndarray:
        """Per feature at ``x`` (N, 2), where the frame's content there lies on the appearance ``model``: the
        correlation's peak within ``reach`` px (:func:`_register`), refined by the SSD tracker's own
        Lucas-Kanade from it (templates of the frame tracked into the model). (N, 2) px; NaN rows where not found."""
        fe = self.sc.features
        coarse = np.array([_register(grey, model, p, fe.template_px, reach) for p in x])
        out = np.full_like(coarse, np.nan)
        ok = np.all(np.isfinite(coarse), axis=1)
        if not ok.any():
            return out
        full = 2 ** self.sc.camera.bit_depth - 1
        model_frame = np.clip(np.rint(model), 0, full).astype(frame.dtype)
        tracker = components.build_tracker(self.sc)
        try:
            start = tracker.select(frame, points=x[ok])
        except TrackerError:
            return out
        res = tracker.track(model_frame, predicted=start + np.rint(coarse[ok]))
        fine = np.where(res.lost[:, None], np.nan, res.positions - start)
        out[np.flatnonzero(ok)] = fine
        return out

    def _choose(self, tracker, frame, grey, mask, count: int, body: str) -> np.ndarray:
        """Up to ``count`` Shi-Tomasi corners inside ``mask`` (where the body is seen) made the tracker's
        templates (px, (N, 2))."""
        fe = self.sc.features
        pts = None
        # where the search window stays on the body; else where the template does; else its deepest point
        for margin in (fe.template_px // 2 + fe.search_radius_px, fe.template_px // 2 + 1):
            k = 2 * margin + 1
            inner = cv2.erode(mask, np.ones((k, k), np.uint8), borderValue=0)
            if inner.any():
                pts = cv2.goodFeaturesToTrack(grey, maxCorners=4 * count, qualityLevel=0.01,
                                              minDistance=fe.template_px, mask=inner, blockSize=5)
                if pts is not None:
                    break
        if pts is None:  # a body a template barely fits on
            depth = cv2.distanceTransform(mask, cv2.DIST_L2, 3)
            row, col = np.unravel_index(int(np.argmax(depth)), depth.shape)
            pts = np.array([[col, row]], np.float32)
        pts = pts.reshape(-1, 2).astype(float)
        pts = pts[self._textured(frame, pts)][:count]
        if not len(pts):
            raise TaskFailed(f"acquire: no point of the {body} has texture enough to track at {self.objective} "
                             "(out of focus? a focus phase on it comes first)")
        return tracker.select(frame, points=pts)

    def _predict(self, body: str) -> np.ndarray:
        """Where ``body``'s features are expected now: their coordinates on it seen at its believed pose, moved
        by what the last frames measured (the body's image position against the belief)."""
        f = self.features[body]
        poses = self._poses(True)
        xyz = poses.part if body == "part" else poses.target
        return self._imager(self.objective).to_pixels(f["local"], xyz, poses) + f.get("bias", 0.0)

    def track(self, frame: np.ndarray) -> dict:
        """Track every acquired body in ``frame``; returns per body its positions and image position ``p_b``."""
        out = {}
        J = self._map()
        for body, f in self.features.items():
            pred = self._predict(body)
            hidden = self._hidden(body, pred)
            if hidden.all():
                raise TaskFailed(f"every feature of the {body} is out of view or hidden under the part at "
                                 f"t = {self.t:.3f} s ({self.objective})")
            tr = f["tracker"]
            res = tr.track(frame, predicted=pred)
            radius = tr.search_radius_px
            # not where predicted, or found where the others' motion says it is not: searched for again, wider
            # (the body moves as one), as the step master does
            lost = (res.lost | strays(res.positions - pred, res.lost | hidden, radius)) & ~hidden
            misses = int(lost.sum())
            if lost.any() and self.sc.features.reach_px > 0:
                found = tr.reacquire(frame, pred, np.flatnonzero(lost), self.sc.features.reach_px)
                found = consensus(found, pred, lost, res.positions, radius)
                res = tr.track(frame, predicted=found)
                lost = (res.lost | strays(res.positions - pred, res.lost | hidden, radius + self.sc.features.reach_px)) \
                    & ~hidden
            if lost.any():
                off = np.nanmedian(res.positions - pred, axis=0) if (~res.lost).any() else None
                raise TaskFailed(f"the {body}'s feature(s) {np.flatnonzero(res.lost).tolist()} lost at t = {self.t:.3f} s "
                                 f"({self.objective}), not found within features.reach_px = {self.sc.features.reach_px} px "
                                 f"of their prediction" + ("" if off is None else
                                                           f"; the others were {np.hypot(*off):.1f} px from theirs"))
            seen = ~hidden
            f["x"] = np.where(seen[:, None], res.positions, pred)
            f["bias"] = f.get("bias", 0.0) + np.median(res.positions[seen] - pred[seen], axis=0)
            p = np.mean(res.positions[seen] - f["local"][seen] @ J.T, axis=0)
            offset = np.median(res.positions[seen] - pred[seen], axis=0)
            out[body] = {"p": p, "misses": misses, "offset_px": offset}
        return out

    def _in_view(self, points, name: str | None = None) -> np.ndarray:
        """(N,) bool: the points whose search window (and the refinement's margin) lies inside the frame."""
        fe = self.sc.features
        w, h = self._imager(name or self.objective).optics.image_size
        edge = fe.template_px // 2 + fe.search_radius_px + 4
        pts = np.asarray(points, float)
        return (pts[:, 0] >= edge) & (pts[:, 0] <= w - 1 - edge) & (pts[:, 1] >= edge) & (pts[:, 1] <= h - 1 - edge)

    def _hidden(self, body: str, points) -> np.ndarray:
        """(N,) bool: the features at ``points`` not to be tracked in this frame: whose search window leaves the
        frame, and the target's that the part (where the controller believes it is) covers, within a template."""
        fe = self.sc.features
        pts = np.asarray(points, float)
        out = ~self._in_view(pts)
        w, h = self._imager(self.objective).optics.image_size
        if body != "target":
            return out
        cover = self._imager(self.objective).coverage(self._poses(True))
        r = fe.template_px // 2 + 2
        for i, (x, y) in enumerate(pts):
            c0, r0 = max(0, int(x) - r), max(0, int(y) - r)
            win = cover[r0:min(h, int(y) + r + 1), c0:min(w, int(x) + r + 1)]
            out[i] |= win.size == 0 or float(win.max()) > 0.02
        return out

    def recut(self, frame: np.ndarray) -> None:
        """Cut every body's templates again at its tracked positions (after a focus or height change); a
        feature whose template has too little texture there is given up."""
        for body, f in self.features.items():
            keep = self._textured(frame, f["x"])
            if not keep.any():
                raise TaskFailed(f"no feature of the {body} has texture enough to track at t = {self.t:.3f} s "
                                 f"({self.objective}): out of focus? a focus phase on it comes first")
            f["x"], f["local"] = f["x"][keep], f["local"][keep]
            f["tracker"] = components.build_tracker(self.sc)
            f["tracker"].select(frame, points=f["x"])

    def _textured(self, frame, points) -> np.ndarray:
        """(N,) bool: the points whose templates in ``frame`` the tracker accepts (texture, borders)."""
        out = np.zeros(len(points), bool)
        for i, p in enumerate(np.asarray(points, float)):
            try:
                components.build_tracker(self.sc).select(frame, points=p[None, :])
                out[i] = True
            except TrackerError:
                pass
        return out

    # ------------------------------------------------------------------ run

    def run(self) -> TaskRecord:
        """Every phase in order; a phase that fails stops the task (the record says where and why)."""
        native_backend.prepare()
        sc = self.sc
        self.k = 0
        self.objective = self.zoom_base = sc.optics.objective
        st, mn = self.stage.state(), self.manip.state()
        self._stage0 = np.array(st.x_true[:3], float)
        self.stage_z, self.manip_z = float(st.x_enc[2]), float(mn.x_enc[2])
        start = np.array(sc.part.start_um, float) * 1e-6
        target0 = self._target_xyz(self._stage0)
        # the gripper holds the part's centre at the start offset from its place, its lower face start_z above
        centre = target0[:2] + self.place_m + start[:2]
        self.grip = np.array([centre[0] - mn.x_true[0], centre[1] - mn.x_true[1],
                              target0[2] + start[2] - mn.x_true[2]])
        self.grip_belief = self.grip.copy() + np.array([mn.x_true[0] - mn.x_enc[0], mn.x_true[1] - mn.x_enc[1],
                                                        mn.x_true[2] - mn.x_enc[2]])
        self.held, self.snapped, self.last_retract_m = True, False, 0.0
        self.rest = self.rest_belief = np.zeros(3)
        pc, pf = offsets_m(sc.turret, self.objective)
        self.axis = pc
        self.axis_belief = pc if sc.turret.offsets_known else np.zeros(2)
        # the focus drive starts with the target's surface in focus
        self._set_drive(float(st.x_true[2]) - pf)
        self.features: dict = {}
        self.set_aside: dict = {}  # body -> when and why its features were given up (a carry that failed)
        self.measured_gap_m = None
        self.desired_gap_m = 0.0
        self.record.frame(self, None, None)
        status, message = "ok", ""
        for phase in sc.task:
            result = PhaseResult(phase, self.t, self.objective)
            try:
                getattr(self, f"_phase_{phase.kind}")(phase, result)
            except TaskFailed as exc:
                result.finish(self, settled=False, message=str(exc))
                self.record.phases.append(result)
                status, message = "failed", f"phase {phase.name!r} ({phase.kind}): {exc}"
                break
            if not result.done:
                result.finish(self, settled=True)
            self.record.phases.append(result)
        self.record.finish(self, status, message)
        return self.record

    # ------------------------------------------------------------------ phases

    def _phase_acquire(self, phase: Phase, result: PhaseResult) -> None:
        frame = self.frame()
        info = [self.acquire(b, phase["count"], frame) for b in phase["bodies"]]
        result.info["acquired"] = info
        self._step(1, phase=phase)

    def _error_px(self, phase: Phase, meas: dict, J) -> np.ndarray:
        what = phase["what"]
        off = np.array(phase["offset_um"], float) * 1e-6
        if what == "relative":
            return meas["part"]["p"] - meas["target"]["p"] - J @ (self.place_m + off)
        im = self._imager(self.objective)
        centre = np.array([(w - 1) / 2.0 for w in im.optics.image_size])
        # a body alone: its place's corner (the part: its own lower-left corner) to the image centre
        half = self.size_m / 2.0
        corner = np.array([-half, -half]) if what == "part" else self.place_m - half
        return meas[what]["p"] + J @ corner - centre - J @ off

    def _phase_zoom(self, phase: Phase, result: PhaseResult) -> None:
        """The servo of a ``servo`` phase while the zoom drives the magnification to ``to_x``."""
        m0 = self._imager(self.objective).optics.magnification
        if not self.objective.startswith(ZOOM_PREFIX):
            self.zoom_base = self.objective
        result.info["magnification"] = [m0, phase["to_x"]]
        self._phase_servo(phase, result, zoom=(m0, phase["to_x"], phase["tau_s"]))

    def _phase_servo(self, phase: Phase, result: PhaseResult, zoom=None) -> None:
        sc = self.sc
        need = ("part", "target") if phase["what"] == "relative" else (phase["what"],)
        for b in need:
            if b not in self.features:
                why = self.set_aside.get(b)
                raise TaskFailed(f"no features on the {b}: " + (f"they were set aside at {why} (an acquire phase after "
                                                                "that takes it again)" if why else
                                                                "an acquire phase must come first"))
        c = sc.controller
        q = float(c.q) if isinstance(c.q, (int, float)) else TABLE1_Q.get(self.objective, 75.0)
        l = float(c.l) if isinstance(c.l, (int, float)) else float(np.mean(c.l))
        J = self._map()
        sign = -1.0 if (phase["positioner"] == "stage" and phase["what"] == "relative") else 1.0
        Jp = sign * J
        K = gain_matrix(Jp, q, l * (Jp.T @ Jp), self.T)
        v_max = c.v_max_mm_s * 1e-3
        tol_m = servo_tolerance_m(phase, c.deadband_px, float(np.sqrt(abs(np.linalg.det(J)))))
        inside, t_end = 0, self.t + phase.timeout_s
        queue = deque([np.zeros(2)] * c.latency_frames)  # eq. 15's timing, or controller.latency_frames later
        e_um = None
        m = None if zoom is None else zoom[0]
        while True:
            frame = self.frame()
            meas = self.track(frame)
            if zoom is not None:  # the map and the gain follow the magnification
                J = self._map()
                Jp = sign * J
                K = gain_matrix(Jp, q, l * (Jp.T @ Jp), self.T)
            e = self._error_px(phase, meas, J)
            e_um = np.linalg.solve(J, e) * 1e6
            zoomed = zoom is None or abs(math.log(m / zoom[1])) <= math.log(1.01)
            if np.hypot(*e_um) <= tol_m * 1e6 and zoomed:
                inside += 1
            else:
                inside = 0
            result.trace(self.t, e, e_um, sum(m["misses"] for m in meas.values()))
            if inside >= phase["settle_frames"]:
                result.settle(self.t, e, e_um)
                break
            if self.t >= t_end:
                raise TaskFailed(f"not within {tol_m * 1e6:.3g} µm after {phase.timeout_s:g} s (error "
                                 f"{np.hypot(*e_um):.3g} µm)")
            e_db = apply_deadband(e[None, :], c.deadband_px, c.deadband_mode)[0]
            queue.append(limit_velocity(-(K @ e_db), v_max))
            self._step(1, queue.popleft(), phase["positioner"], phase, e_um)
            if zoom is not None:
                m = zoom_step(m, zoom[1], zoom[2], self.T)
                setting = f"{ZOOM_PREFIX}{zoom_setting(m, zoom[0]):.6g}"
                if setting != self.objective:  # the image's scale changed: the templates follow it
                    dropped = self._switch(setting, carry=True)
                    need = ("part", "target") if phase["what"] == "relative" else (phase["what"],)
                    lost = [b for b in need if b in dropped]
                    if lost:
                        raise TaskFailed(f"the {lost[0]}'s features at {setting}: {dropped[lost[0]]}")

    def _offsets(self, name: str):
        """The turret's offsets of the objective ``name`` (a zoom's: those of the objective it started from)."""
        return offsets_m(self.sc.turret, self.zoom_base if name.startswith(ZOOM_PREFIX) else name)

    def _switch(self, name: str, axis_belief=None, carry: bool = False) -> dict:
        """The optics ``name`` in use from now (an objective, or a zoom's setting). What the tracking measured
        of the belief's error is carried in metres to the new scale; with ``carry`` each body's features are
        carried too: templates of its appearance model at the new magnification, cut where the controller
        predicts them (:meth:`_predict`), to be found in the next frame. A body none of whose features stays in
        view or keeps texture enough is dropped (an acquire phase takes it again); returns why, by body."""
        J_old = self._map()
        self.objective = name
        if axis_belief is not None:
            self.axis_belief = axis_belief
        J_new = self._map()
        for f in self.features.values():
            f["bias"] = J_new @ np.linalg.solve(J_old, np.asarray(f.get("bias", np.zeros(2)), float))
        dropped = {}
        if not carry:
            return dropped
        sc = self.sc
        poses = self._poses(True)
        im = self._imager(name)
        for body, f in list(self.features.items()):
            pred = self._predict(body)
            model_frame = np.clip(np.rint(im.body_grey(body, poses)), 0, 2 ** sc.camera.bit_depth - 1).astype(
                np.uint8 if sc.camera.bit_depth == 8 else np.uint16)
            keep = self._in_view(pred, name)
            # the model shows each feature where the belief puts it, without what the tracking measured of the
            # belief's error: its template is cut there, and searched for in the frame at the prediction
            at_belief = pred - np.asarray(f.get("bias", 0.0))
            keep &= self._in_view(at_belief, name)
            tracker = components.build_tracker(sc)
            try:
                if not keep.any():
                    raise TrackerError(f"none of them stays in view at {name}")
                tracker.select(model_frame, points=at_belief[keep])
                f["x"] = pred[keep]
            except TrackerError as exc:
                dropped[body] = str(exc)
                self.set_aside[body] = f"t = {self.t:.3f} s, going to {name}: {exc}"
                del self.features[body]
                continue
            f["tracker"], f["local"] = tracker, f["local"][keep]
        return dropped

    def _phase_objective(self, phase: Phase, result: PhaseResult) -> None:
        sc = self.sc
        old, new = self.objective, phase["to"]
        if new == old:
            return
        n = int(round(sc.turret.change_s / self.T))
        self._step(n, phase=phase)
        pc_old, pf_old = self._offsets(old)
        pc_new, pf_new = self._offsets(new)
        self.axis = pc_new
        self.focal += pf_new - pf_old
        result.info["parcentric_um"] = (pc_new * 1e6).tolist()
        result.info["parfocal_um"] = (pf_new - pf_old) * 1e6
        if phase["reacquire"] or not self.features:
            bodies = list(self.features) or ["target", "part"]
            self.features = {}
            self._switch(new, axis_belief=pc_new if sc.turret.offsets_known else None)
            frame = self.frame()
            result.info["acquired"] = [self.acquire(b, sc.features.count, frame) for b in bodies]
            return
        dropped = self._switch(new, axis_belief=pc_new if sc.turret.offsets_known else None, carry=True)
        if dropped:
            result.info["dropped"] = dropped
        if not self.features:
            return
        try:
            meas = self.track(self.frame())
        except TaskFailed as exc:
            known = "known to the controller" if sc.turret.offsets_known else \
                "not known to the controller (turret.offsets_known = false)"
            raise TaskFailed(f"{exc}; after the change to {new}, whose parcentric offset "
                             f"{(pc_new * 1e6).round(2).tolist()} µm is {known}") from None
        miss = {b: float(np.hypot(*m["offset_px"])) for b, m in meas.items()}
        result.info["prediction_miss_px"] = miss
        if max(miss.values()) > sc.features.search_radius_px:
            result.message = (f"the features were found up to {max(miss.values()):.1f} px from where the controller "
                              f"predicted them after the change (beyond features.search_radius_px = "
                              f"{sc.features.search_radius_px}); the turret's offsets are "
                              f"{'known' if sc.turret.offsets_known else 'not known (turret.offsets_known = false)'}")
        self.recut(self.frame())

    def _focus_sweep(self, phase: Phase, bodies, centre_m: float, span_m: float) -> dict:
        """Sweep the focus drive over ``centre_m +/- span_m / 2`` in steps of half a depth of field; each body's
        focal position (m, the drive's coordinate) by depth from focus on its features' windows."""
        dof = self._imager(self.objective).optics.depth_of_field_m
        step = dof / 2.0
        n = max(5, int(math.ceil(span_m / step)) + 1)
        z = centre_m + step * (np.arange(n) - (n - 1) / 2.0)
        measures = {b: [] for b in bodies}
        windows = {b: self._focus_points(b) for b in bodies}
        for zi in z:
            self._move_focus(zi, phase)
            frame = self.frame()
            for b in bodies:
                measures[b].append(_feature_focus(frame, windows[b], self._imager(self.objective).optics))
            self._step(1, phase=phase)
        out = {}
        for b in bodies:
            f = np.array(measures[b], float)[:, None, None]
            d = depth_from_focus(f, z, "gaussian", min_contrast=1.0)
            zb = float(d.depth_m[0, 0])
            if not math.isfinite(zb):
                raise TaskFailed(f"no focus peak of the {b} within the sweep of {span_m * 1e6:.3g} µm about the "
                                 f"believed plane (the curve's peak is at an end); widen range_dof")
            out[b] = zb
        return out

    def _focus_points(self, body: str, n_max: int = 9) -> np.ndarray:
        """Centres of the focus windows on ``body``: a grid over where the controller believes it is seen (not
        its features: a body far out of focus has none yet)."""
        mask = self._visible_mask(body, FOCUS_HALF_PX + 1, FOCUS_HALF_PX + 1)
        rows, cols = np.nonzero(mask)
        if rows.size == 0:
            raise TaskFailed(f"no part of the {body} is in view at {self.objective} to focus on")
        step = 2 * FOCUS_HALF_PX + 1
        pts = np.unique(np.column_stack([cols // step, rows // step]), axis=0) * step + FOCUS_HALF_PX
        pts = np.array([p for p in pts if mask[min(p[1], mask.shape[0] - 1), min(p[0], mask.shape[1] - 1)]]) \
            if len(pts) else pts
        if len(pts) == 0:
            pts = np.array([[cols[len(cols) // 2], rows[len(rows) // 2]]])
        centre = pts.mean(axis=0)
        order = np.argsort(np.hypot(*(pts - centre).T))
        return pts[order[:n_max]].astype(float)

    def _move_focus(self, z_m: float, phase: Phase) -> None:
        """The focus drive to ``z_m`` at the turret's focus speed (frames pass while it moves)."""
        dist = abs(z_m - self.focal_drive)
        n = int(math.ceil(dist / (self.sc.turret.focus_speed_um_s * 1e-6 * self.T))) if dist > 0 else 0
        for i in range(n):
            self._set_drive(self.focal_drive + (z_m - self.focal_drive) / (n - i))
            self._step(1, phase=phase)
        self._set_drive(z_m)

    @property
    def focal_drive(self) -> float:
        """The focus drive's position: the plane in focus less the objective's parfocal offset."""
        return self.focal - self._offsets(self.objective)[1]

    def _set_drive(self, z_m: float) -> None:
        pf = self._offsets(self.objective)[1]
        self.focal = z_m + pf
        self.focal_belief = z_m + (pf if self.sc.turret.offsets_known else 0.0)

    def _phase_focus(self, phase: Phase, result: PhaseResult) -> None:
        bodies = ["target", "part"] if phase["body"] == "both" else [phase["body"]]
        dof = self._imager(self.objective).optics.depth_of_field_m
        span = phase["range_dof"] * dof
        if len(bodies) == 2:  # both bodies' peaks, about the plane where the controller believes they are
            poses = self._poses(True)
            top = poses.part[2] - poses.target[2]
            centre = self.focal_drive + (poses.target[2] + 0.5 * top - self.focal_belief)
            peaks = self._focus_sweep(phase, bodies, centre, span + abs(top))
        else:
            peaks = self._focus_sweep(phase, bodies, self.focal_drive, span)
        best = float(np.mean(list(peaks.values())))
        self._move_focus(best, phase)
        if self.features:
            frame = self.frame()
            self.track(frame)
            self.recut(frame)
        result.info["focus_um"] = {b: v * 1e6 for b, v in peaks.items()}

    def _phase_measure_height(self, phase: Phase, result: PhaseResult) -> None:
        poses = self._poses(True)
        gap = poses.part[2] - poses.target[2]
        dof = self._imager(self.objective).optics.depth_of_field_m
        centre = self.focal_drive + 0.5 * gap
        peaks = self._focus_sweep(phase, ("target", "part"), centre, abs(gap) + phase["range_dof"] * dof)
        top = peaks["part"] - peaks["target"]
        self.measured_gap_m = top - self.thickness_m
        true = self._poses(False)
        result.info["measured_gap_um"] = self.measured_gap_m * 1e6
        result.info["true_gap_um"] = (true.part[2] - true.target[2] - self.thickness_m) * 1e6
        self._move_focus(peaks["target"], phase)  # back on the target, whose features are tracked
        if self.features:
            frame = self.frame()
            self.track(frame)
            self.recut(frame)

    def _phase_move_z(self, phase: Phase, result: PhaseResult) -> None:
        if self.measured_gap_m is None:
            raise TaskFailed("no measured height: a measure_height phase must come first")
        self.desired_gap_m = phase["gap_um"] * 1e-6
        dz = self.desired_gap_m - self.measured_gap_m
        v = self.sc.controller.v_max_mm_s * 1e-3
        n = max(1, int(math.ceil(abs(dz) / (v * self.T))))
        z0 = self.manip_z
        for i in range(1, n + 1):
            self.manip_z = z0 + dz * i / n
            self._step(1, phase=phase)
            mechanics.snap(self)
        self._step(Z_SETTLE_FRAMES, phase=phase)
        self.measured_gap_m = self.desired_gap_m
        if self.features:
            frame = self.frame()
            self.track(frame)
            self.recut(frame)
        result.info["moved_um"] = dz * 1e6

    def _phase_release(self, phase: Phase, result: PhaseResult) -> None:
        self.record.placement_gap_error_um = self.record.true_error_um(self)[2]
        result.info.update(mechanics.release(self, phase))

    def _phase_verify(self, phase: Phase, result: PhaseResult) -> None:
        tries = []
        for attempt in range(phase["regrasp"] + 1):
            meas = self.track(self.frame())
            J = self._map()
            e = meas["part"]["p"] - meas["target"]["p"] - J @ self.place_m
            e_um = np.linalg.solve(J, e) * 1e6
            tries.append({"t_s": self.t, "measured_um": e_um.tolist(), "true_um": self.record.true_error_um(self)[:2]})
            result.trace(self.t, e, e_um, 0)
            self._step(1, phase=phase)
            if np.hypot(*e_um) <= phase["tolerance_um"]:
                result.info["attempts"] = tries
                result.settle(self.t, e, e_um)
                return
            if attempt < phase["regrasp"]:
                mechanics.regrasp(self, phase)
                servo = Phase("servo", f"{phase.name}.servo{attempt + 1}", phase.timeout_s,
                              {**KINDS["servo"], "offset_um": [0.0, 0.0]})
                self._phase_servo(servo, result)
                mechanics.release(self, Phase("release", f"{phase.name}.release{attempt + 1}", phase.timeout_s,
                                              {"retract_um": self.last_retract_m * 1e6}))
        result.info["attempts"] = tries
        raise TaskFailed(f"the part is {np.hypot(*e_um):.3g} µm from its place after {phase['regrasp']} re-grasp(s); "
                         f"tolerance {phase['tolerance_um']:g} µm")

    def _phase_hold(self, phase: Phase, result: PhaseResult) -> None:
        self._step(int(round(phase["duration_s"] / self.T)), phase=phase)


def _register(frame: np.ndarray, model: np.ndarray, point, template_px: int, reach_px: int) -> np.ndarray:
    """Where the frame's patch at ``point`` lies on ``model`` (px offset, sub-pixel), by normalized correlation
    within ``reach_px``; NaN when the window leaves the frame or the best match is poor (< 0.7)."""
    h, w = frame.shape
    half = template_px // 2
    cx, cy = int(round(point[0])), int(round(point[1]))
    r = int(reach_px)
    if not (cx - half - r >= 0 and cy - half - r >= 0 and cx + half + r < w and cy + half + r < h):
        r = max(0, min(cx - half, cy - half, w - 1 - cx - half, h - 1 - cy - half))
    if r < 2:
        return np.array([np.nan, np.nan])
    tpl = frame[cy - half:cy + half, cx - half:cx + half]
    win = model[cy - half - r:cy + half + r, cx - half - r:cx + half + r]
    score = cv2.matchTemplate(win, tpl, cv2.TM_CCOEFF_NORMED)
    _, best, _, (bx, by) = cv2.minMaxLoc(score)
    if best < 0.7:
        return np.array([np.nan, np.nan])
    dx = _vertex(score[by, bx - 1:bx + 2]) if 0 < bx < score.shape[1] - 1 else 0.0
    dy = _vertex(score[by - 1:by + 2, bx]) if 0 < by < score.shape[0] - 1 else 0.0
    return np.array([bx + dx - r, by + dy - r])


def _vertex(v) -> float:
    """Sub-sample offset of the vertex of the parabola through three samples (centre at 0)."""
    den = v[0] - 2.0 * v[1] + v[2]
    return 0.0 if den == 0 else float(np.clip(0.5 * (v[0] - v[2]) / den, -0.5, 0.5))


def _feature_focus(frame: np.ndarray, points, optics) -> float:
    """The summed focus measure (fft band energy) of the windows around ``points`` (those inside the frame)."""
    h, w = frame.shape
    total = 0.0
    for x, y in np.asarray(points, float):
        cx, cy = int(round(x)), int(round(y))
        if FOCUS_HALF_PX <= cx < w - FOCUS_HALF_PX and FOCUS_HALF_PX <= cy < h - FOCUS_HALF_PX:
            patch = frame[cy - FOCUS_HALF_PX:cy + FOCUS_HALF_PX + 1, cx - FOCUS_HALF_PX:cx + FOCUS_HALF_PX + 1]
            total += region_focus_measure(patch.astype(np.float32), "fft", optics=optics)
    return total
