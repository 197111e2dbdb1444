"""The record of one run: frozen time series at the vision and the stage rates, and the recorder that fills them."""
from __future__ import annotations

import statistics
from dataclasses import dataclass, field

import numpy as np

from microservo.controllers.projection import image_centre_px, is_mounted, project_part_points
from microservo.cosim.microscope.optics import Optics
from microservo.cosim.scenario import Scenario


@dataclass(frozen=True)
class VisionSeries:
    """Vision-rate records, one row per frame k at t_k = k T (px; commands in SI).

    Attributes
    ----------
    t_s : (K,) frame times, s.
    features_px : (K, M, 2) measured feature positions (NaN after a safe stop).
    true_features_px : (K, M, 2) where the features really are (projection of the true pose).
    error_px : (K, M, 2) measured x - x_D, before the deadband.
    residual : (K, M) the tracker's SSD residual.
    lost : (K, M) bool, the tracker's lost flags.
    command : (K, n_dofs) the command u applied over [t_k, t_k + T], m/s (rad/s for THETA).
    missed : (K, M) bool, the feature was not where the prediction put its window (the tracker's normal
        search lost it) and was found again by the wider search (``features.reach_px``), or lost.
    """

    t_s: np.ndarray
    features_px: np.ndarray
    true_features_px: np.ndarray
    error_px: np.ndarray
    residual: np.ndarray
    lost: np.ndarray
    command: np.ndarray
    missed: np.ndarray | None = None

    @property
    def prediction_misses(self) -> np.ndarray:
        """(K,) the number of features per frame whose prediction missed (:attr:`missed`)."""
        return np.zeros(len(self.t_s), int) if self.missed is None else self.missed.sum(axis=1)


@dataclass(frozen=True)
class StageSeries:
    """Stage-rate records, axis order X, Y, Z, THETA (m, rad, A).

    Attributes
    ----------
    t_s : (N,) sample times, s.
    x_true, x_enc : (N, 4) true (thermal growth included) and encoder positions.
    current_a : (N, 4) motor currents, A.
    saturated : (N, 4) bool, amplifier limit active.
    """

    t_s: np.ndarray
    x_true: np.ndarray
    x_enc: np.ndarray
    current_a: np.ndarray
    saturated: np.ndarray


@dataclass(frozen=True)
class Run:
    """One finished run: its scenario, status and records.

    Attributes
    ----------
    status : ``"ok"``, ``"lost"`` or ``"diverged"``; ``message`` says why a run stopped.
    desired_px : (M, 2) the desired feature positions x_D.
    step_vector_px : (2,) the commanded step.
    start_offset_m : (2,) the seeded placement offset of the part.
    part_points_m : (M, 2) the features' points on the part (their true pixels at any pose).
    optics : the microscope configuration the pixels refer to.
    timings_s : median seconds per frame of each part, and ``loop_s`` for the whole frame loop.
    focus : the focus servo's record (:class:`microservo.cosim.loop.focus_loop.FocusSeries`), or None.
    notes : what the stage's mapping found worth saying once (a unit taken as SI, ...).
    """

    scenario: Scenario
    status: str
    message: str
    vision: VisionSeries
    stage: StageSeries
    desired_px: np.ndarray
    step_vector_px: np.ndarray
    start_offset_m: np.ndarray
    part_points_m: np.ndarray
    optics: Optics
    timings_s: dict = field(default_factory=dict)
    focus: object = None
    notes: tuple = ()

    def true_features_at_stage_rate(self) -> np.ndarray:
        """(N, M, 2) true pixel positions of the features at every stage-rate sample."""
        poses = np.array(self.stage.x_true, dtype=float)
        poses[:, :2] += self.start_offset_m
        return project_part_points_at_poses(self.part_points_m, poses, self.optics)


def project_part_points_at_poses(part_points_m, poses, optics: Optics) -> np.ndarray:
    """(N, M, 2) pixel positions of the part points seen at each of N stage poses (X, Y, Z, theta).

    A camera square on its mount: :func:`~microservo.controllers.projection.project_part_points`'s
    operations for all poses at once (each pose's cos and sin as it takes them, the rest elementwise in
    the same order: the same bits); a mounted one: pose by pose."""
    poses = np.asarray(poses, dtype=float)
    p = np.atleast_2d(np.asarray(part_points_m, dtype=float))
    if is_mounted(optics.camera_rotation_rad, optics.camera_flip) or p.shape[1] != 2 or poses.ndim != 2:
        out = np.empty((len(poses), len(part_points_m), 2))
        for i, pose in enumerate(poses):
            out[i], _ = project_part_points(part_points_m, pose, optics.magnification, optics.pixel_pitch_m,
                                            optics.image_size, **optics.mount)
        return out
    theta = poses[:, 3].tolist()
    # cos(+-0) = 1 and sin(+-0) = +-0 exactly: a pose that has not turned needs no call
    c = np.array([1.0 if t == 0.0 else np.cos(t) for t in theta])[:, None]
    s = np.array([t if t == 0.0 else np.sin(t) for t in theta])[:, None]
    x, y = poses[:, 0, None], poses[:, 1, None]
    m = optics.magnification
    sx, sy = optics.pixel_pitch_m
    cx, cy = image_centre_px(optics.image_size)
    xt = c * p[:, 0] - s * p[:, 1] + x  # task_from_part
    yt = s * p[:, 0] + c * p[:, 1] + y
    out = np.empty((len(poses), len(p), 2))
    out[:, :, 0] = m * xt / sx + cx  # camera_from_task (X_C = X_T), sensor_from_camera, the image centre
    out[:, :, 1] = m * -yt / sy + cy  # Y_C = -Y_T
    return out


class Recorder:
    """Collects a run's rows as the loop produces them and freezes them into a :class:`Run`."""

    def __init__(self, n_features: int):
        self.m = n_features
        self.t, self.x, self.err, self.res, self.lost, self.u, self.missed = [], [], [], [], [], [], []
        # the stage series in chunks (one per stage_state or stage_samples call), joined once at the end
        self._stage = ([], [], [], [], [])  # t (n,), x_true, x_enc, current (n, 4), saturated (n, 4) bool
        self.cost = {"fmu": [], "render": [], "track": [], "control": []}  # a frame's wall time of each part, s

    def stage_state(self, state) -> None:
        """One stage sample (a :class:`microservo.fmus.stage.StageState`)."""
        t, true, enc, cur, sat = self._stage
        t.append(np.array([state.time], dtype=float))
        true.append(np.array(state.x_true, dtype=float).reshape(1, -1))
        enc.append(np.array(state.x_enc, dtype=float).reshape(1, -1))
        cur.append(np.array(state.current, dtype=float).reshape(1, -1))
        sat.append(np.array(state.saturated, dtype=bool).reshape(1, -1))

    def stage_samples(self, samples) -> None:
        """The stage samples of one frame (a :class:`microservo.fmus.stage.StageSamples`): its arrays are kept as
        they are when read-only (a stage's samples are fresh read-only arrays), else copied."""
        for chunks, a in zip(self._stage, (samples.t_s, samples.x_true, samples.x_enc, samples.current,
                                           samples.saturated)):
            chunks.append(a if not a.flags.writeable else np.array(a))

    def last_stage_samples(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The times (n,) and true poses (n, 4) of the last ``n`` stage samples (fewer if fewer were recorded)."""
        t, true = self._stage[0], self._stage[1]
        k, have = len(t), 0
        while k > 0 and have < n:
            k -= 1
            have += len(t[k])
        return (np.concatenate(t[k:]).astype(float)[-n:], np.concatenate(true[k:]).astype(float)[-n:])

    def frame(self, t_k: float, positions, error, residuals, lost, command, missed=None) -> None:
        """One frame's vision row (``missed``: the features whose prediction missed, default none)."""
        self.missed.append(np.zeros(self.m, bool) if missed is None else np.asarray(missed, dtype=bool))
        self.t.append(t_k)
        self.x.append(positions)
        self.err.append(error)
        self.res.append(residuals)
        self.lost.append(lost)
        self.u.append(command)

    def stopped_frame(self, t_k: float, command) -> None:
        """A frame after a safe stop: nothing measured."""
        self.frame(t_k, np.full((self.m, 2), np.nan), np.full((self.m, 2), np.nan), np.full(self.m, np.nan),
                   np.zeros(self.m, bool), command)

    def stage_at_frames(self, samples_per_frame: int) -> np.ndarray:
        """(K, 4) true stage pose at each frame time: the stage sample at t_k is index k * samples_per_frame."""
        return np.concatenate(self._stage[1]).astype(float)[::samples_per_frame][:len(self.t)].copy()

    def vision_series(self, true_features_px) -> VisionSeries:
        return VisionSeries(np.array(self.t), np.array(self.x), true_features_px, np.array(self.err),
                            np.array(self.res), np.array(self.lost, dtype=bool), np.array(self.u),
                            np.array(self.missed, dtype=bool).reshape(len(self.t), self.m))

    def stage_series(self) -> StageSeries:
        t, true, enc, cur, sat = (np.concatenate(chunks) if chunks else np.array([]) for chunks in self._stage)
        return StageSeries(t.astype(float), true.astype(float), enc.astype(float), cur.astype(float),
                           sat.astype(bool))

    def median_costs(self) -> dict:
        return {k: float(statistics.median(v)) if v else 0.0 for k, v in self.cost.items()}
