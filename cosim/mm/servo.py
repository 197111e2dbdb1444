"""The visual servo on any Micro-Manager core: the SSD tracker and the eq. 17 law, commanding relative XY moves.

One frame k at a time, on whatever core is passed (the simulated one in the tests, the
user's on a rig):

1. snapImage + getImage with its timestamp (:class:`microservo.cosim.mm.frames.FrameSource`);
2. the tracker measures the features x(k) (px) around the position predicted from the
   last move;
3. the safety layer stops on a lost feature or a diverging error;
4. the eq. 17 command ``u(k) = -K (x(k) - x_D)`` from the deadbanded error, with the
   controller's image map J and the scenario's Q and ``L = l J^T J``;
   ``controller.latency_frames`` delays it as in the master. J is the map the controller
   believes, not the true one: given, or ``controller.jacobian = "calibrated"``'s
   calibration.json, or else the core's (``J = -A⁻¹``, A the core's pixel-size affine,
   :mod:`microservo.cosim.mm.affine`). :func:`controller_image_map` is the native
   master's choice (:class:`microservo.cosim.components.ControllerJacobian`);
5. Micro-Manager stages take positions: the command is sent as the relative XY move
   ``u T`` (eq. 15, T = 1 / ``run.frame_rate_hz``) through
   :class:`microservo.cosim.mm.safety.SafeStage`, which waits until the stage is there.

The measured frame-to-frame interval (from the timestamps) is recorded: on the simulated
core a move that does not end within a period makes the next frame a later one.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from microservo.controllers.deadband import apply_deadband
from microservo.controllers.law import limit_velocity
from microservo.controllers.projection import image_centre_px
from microservo.cosim import components
from microservo.cosim import scenario as scenario_mod
from microservo.cosim.loop.master import step_region
from microservo.cosim.mm.affine import core_image_map
from microservo.cosim.mm.frames import FrameSource, frame_bit_depth
from microservo.cosim.mm.safety import SafeStage, SafetyLimits, SafetyStop
from microservo.cosim.output.terminal import progress as progress_bar
from microservo.errors import InputError

#: The dofs a Micro-Manager XY stage moves.
XY_DOFS = ("x", "y")


@dataclass(frozen=True)
class ServoRecord:
    """One servo run on a core: one row per frame read (px; commands in SI; moves in µm).

    Attributes
    ----------
    status : ``"ok"``, or why it stopped: ``"lost"``, ``"diverged"`` (the feature),
        ``"travel"``, ``"step"`` (a refused move); ``message`` says what happened.
    t_s : (K,) frame timestamps since frame 0, s (``timestamps`` says whose clock).
    frame_index : (K,) the camera's frame index of each row.
    features_px, error_px : (K, M, 2) measured positions and x - x_D, before the deadband.
    residual, lost : (K, M) the tracker's SSD residual and lost flags.
    command : (K, n_dofs) the command u applied after frame k, m/s.
    move_um : (K, 2) the relative XY move sent (or, dry run, logged) after frame k, µm.
    x0_px, desired_px : (M, 2) the features at frame 0 and the desired positions x_D.
    step_vector_px : (2,) the commanded step.
    image_map_px_per_m : (2, 2) the map J the law used.
    frame_period_s : the law's T.
    commands : the safety layer's log (:class:`microservo.cosim.mm.safety.Command`).
    costs_s : wall seconds per frame of each part (snap, track, control, move).
    """

    status: str
    message: str
    t_s: np.ndarray
    frame_index: np.ndarray
    features_px: np.ndarray
    error_px: np.ndarray
    residual: np.ndarray
    lost: np.ndarray
    command: np.ndarray
    move_um: np.ndarray
    x0_px: np.ndarray
    desired_px: np.ndarray
    step_vector_px: np.ndarray
    image_map_px_per_m: np.ndarray
    frame_period_s: float
    timestamps: str
    dry_run: bool
    limits: SafetyLimits
    commands: list = field(default_factory=list)
    costs_s: dict = field(default_factory=dict)
    loop_s: float = 0.0

    def latency(self) -> dict:
        """The measured frame-to-frame intervals (s, and in periods T) and the frames that came late."""
        dt = np.diff(self.t_s)
        if dt.size == 0:
            return {"frame_interval_s": None, "median_frames": None, "max_frames": None, "late_frames": 0}
        T = self.frame_period_s
        return {"frame_interval_s": {"median": float(np.median(dt)), "max": float(np.max(dt)),
                                     "min": float(np.min(dt))},
                "median_frames": float(np.median(dt) / T), "max_frames": float(np.max(dt) / T),
                "late_frames": int(np.sum(dt > 1.5 * T)), "timestamps": self.timestamps,
                "meaning": "interval between successive frames the servo read, from their timestamps; late: "
                           "more than 1.5 periods T (a move that did not end within a period)"}


def _xy_dofs(scenario) -> tuple:
    dofs = tuple(scenario.controller.dofs)
    bad = [d for d in dofs if d not in XY_DOFS]
    if bad:
        raise InputError(f"controller.dofs = {list(dofs)!r}: on a Micro-Manager core the visual servo drives the XY "
                         f"stage only; allowed: a subset of {list(XY_DOFS)}")
    return dofs


def controller_image_map(scenario, optics) -> np.ndarray:
    """The controller's map of the native master as the XY stage's image map (px/m, 2 × 2, columns x, y).

    :class:`microservo.cosim.components.ControllerJacobian` of ``scenario`` and ``optics``
    (``controller.jacobian``: ``"model"``, the optics without the camera's mount, or
    ``"calibrated"``, ``controller.calibration``'s map), its translation columns (eqs. 13, 14:
    the same at every pixel and pose). A column of an axis not in ``controller.dofs`` is zero.
    """
    dofs = _xy_dofs(scenario)
    centre = np.array([image_centre_px(optics.image_size)])
    J = np.zeros((2, 2))
    J[:, [XY_DOFS.index(d) for d in dofs]] = components.ControllerJacobian(scenario, optics)(centre, np.zeros(4))
    return J


def servo_core(core, scenario=None, *, limits: SafetyLimits | None = None, image_map_px_per_m=None,
               n_frames: int | None = None, progress: bool = False) -> ServoRecord:
    """Run the scenario's step (``[step]``, ``[features]``, ``[controller]``, ``run.frame_rate_hz``,
    ``run.duration_s``) on ``core`` (module docstring).

    Parameters
    ----------
    core : pymmcore_plus.CMMCorePlus
        Any core with a camera and an XY stage (the simulated one, or a rig's).
    scenario : Scenario, optional
        Default: the defaults (the paper's 50 px step; Q of the 100X objective).
    limits : SafetyLimits, optional
        Default: stop on a lost feature and beyond ``controller.diverge_px``, no travel limit.
    image_map_px_per_m : (2, 2), optional
        The map J the law uses (px/m, columns x, y); default: with ``controller.jacobian =
        "calibrated"`` the map of ``controller.calibration``, else the core's affine.
    n_frames : int, optional
        Frames to read; default ``run.duration_s * run.frame_rate_hz + 1``.

    A stop (lost feature, diverging error, refused move) ends the run early: the stages
    are halted and the record ends at that frame.
    """
    sc = scenario_mod.load(None) if scenario is None else scenario
    c = sc.controller
    dofs = _xy_dofs(sc)
    idx = [XY_DOFS.index(d) for d in dofs]
    T = 1.0 / sc.run.frame_rate_hz
    n_frames = int(round(sc.run.duration_s * sc.run.frame_rate_hz)) + 1 if n_frames is None else int(n_frames)
    limits = SafetyLimits(diverge_px=c.diverge_px) if limits is None else limits
    if image_map_px_per_m is None:
        image_map_px_per_m = (controller_image_map(sc, components.build_optics(sc)) if c.jacobian == "calibrated"
                              else core_image_map(core))
    J = np.asarray(image_map_px_per_m, dtype=float)
    if J.shape != (2, 2):
        raise InputError(f"image_map_px_per_m: shape {J.shape}; a 2 x 2 map (px/m, columns x, y) is required")
    safe = SafeStage(core, limits)
    depth = frame_bit_depth(core, sc)  # the core's camera's, unless the scenario states its own
    source = FrameSource(core, depth)
    tracker = components.build_tracker(sc, depth)

    first = source.snap()
    ang = np.deg2rad(sc.step.direction_deg)
    step_vec = sc.step.px * np.array([np.cos(ang), np.sin(ang)])
    region = step_region(step_vec, first.image.shape[::-1])
    x0 = tracker.select(first.image, points=sc.features.points_px or None, n=sc.features.count, region=region)
    x_d = x0 + step_vec
    M = len(x0)
    J0 = np.tile(J[:, idx], (M, 1))
    law = components.build_law(sc, J0)
    K0 = law.gain(J0)

    rows: dict = {k: [] for k in ("t", "i", "x", "err", "res", "lost", "u", "move")}
    costs: dict = {k: [] for k in ("snap", "track", "control", "move")}
    queue: deque = deque([np.zeros(len(dofs))] * c.latency_frames)
    predicted = x0.copy()
    status, message = "ok", ""
    bar = progress_bar(n_frames, "Micro-Manager servo", "frame", enabled=progress)
    loop_start = time.perf_counter()
    try:
        for k in range(n_frames):
            t0 = time.perf_counter()
            frame = first if k == 0 else source.snap()
            t1 = time.perf_counter()
            res = tracker.track(frame.image, predicted=predicted)
            t2 = time.perf_counter()
            x = res.positions
            err = x - x_d
            worst = float(np.max(np.hypot(err[:, 0], err[:, 1])))
            u_apply = np.zeros(len(dofs))
            move = np.zeros(2)
            try:
                safe.check_features(res.lost, worst, frame.t_s)
                e_db = apply_deadband(err, c.deadband_px, c.deadband_mode)
                queue.append(limit_velocity(-(K0 @ e_db.ravel()), law.v_max))
                u_apply = queue.popleft()
                move[idx] = u_apply * T
                t3 = time.perf_counter()
                if np.any(move):
                    safe.move_xy_relative(*(move * 1e6), t_s=frame.t_s)
                t4 = time.perf_counter()
                costs["control"].append(t3 - t2)
                costs["move"].append(t4 - t3)
            except SafetyStop as stop:
                status, message = stop.reason, str(stop)
            costs["snap"].append(t1 - t0)
            costs["track"].append(t2 - t1)
            for key, v in zip(rows, (frame.t_s, frame.index, x, err, res.residuals, res.lost, u_apply, move * 1e6)):
                rows[key].append(np.array(v))
            bar.update(1)
            if status != "ok":
                safe.stop()
                break
            # the stage moved by `move`: every feature by J move (px); nothing moved in a dry run
            predicted = x if limits.dry_run else x + J @ move
    finally:
        bar.close()
    return ServoRecord(
        status=status, message=message, t_s=np.array(rows["t"], dtype=float), frame_index=np.array(rows["i"], int),
        features_px=np.array(rows["x"]), error_px=np.array(rows["err"]), residual=np.array(rows["res"]),
        lost=np.array(rows["lost"], dtype=bool), command=np.array(rows["u"]), move_um=np.array(rows["move"]),
        x0_px=np.array(x0), desired_px=np.array(x_d), step_vector_px=step_vec, image_map_px_per_m=J,
        frame_period_s=T, timestamps=source.source, dry_run=limits.dry_run, limits=limits, commands=list(safe.log),
        costs_s={k: float(np.median(v)) if v else 0.0 for k, v in costs.items()},
        loop_s=time.perf_counter() - loop_start)
