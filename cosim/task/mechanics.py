"""The micro-mechanics of handling a part: adhesion at release, electrostatic snap, re-grasping.

At the micrometre scale surface forces outweigh gravity, which is why the paper argues for visual
feedback at all: a released part does not simply stay where it was put. Each model here is seeded
by ``run.seed`` (the runner's generator ``rng``, a stream of its own) and sized by ``[mechanics]``:

- **adhesion at release**: the opened gripper drags the part along until it has retracted by
  ``adhesion_retract_um``; the part then lets go and lands ``r`` from where it was, ``r`` uniform in
  ``[0, adhesion_jump_um]`` in a uniform direction;
- **electrostatic snap**: a held part whose lower face comes within ``snap_gap_um`` of the target
  jumps onto it (the gap closes) and sideways by ``snap_jump_um`` in a uniform direction (it slips in
  the gripper);
- **re-grasp**: the gripper comes down on the part where it lies and closes; it holds it with the
  offset it found (the controller's belief of that offset is the nominal one, corrected by the next
  servo's registration-free tracking).
"""
from __future__ import annotations

import math

import numpy as np

from microservo.cosim.task.record import TaskFailed

#: Frames the gripper takes to open or close.
GRIP_FRAMES = 2


def _jump(rng: np.random.Generator, size_m: float) -> np.ndarray:
    """A lateral jump of uniform direction and a length uniform in [0, size_m] (x, y, m)."""
    a = rng.uniform(0.0, 2.0 * math.pi)
    r = rng.uniform(0.0, size_m)
    return np.array([r * math.cos(a), r * math.sin(a)])


def snap(runner) -> None:
    """Electrostatic snap of a held part within ``mechanics.snap_gap_um`` of the target (module docstring)."""
    m = runner.sc.mechanics
    if m.snap_gap_um <= 0 or not runner.held or runner.snapped:
        return
    st, mn = runner.stage.state(), runner.manip.state()
    gap = mn.x_true[2] + runner.grip[2] - st.x_true[2]
    if 0.0 < gap <= m.snap_gap_um * 1e-6:
        runner.grip[2] -= gap
        runner.grip[:2] += _jump(runner.rng, m.snap_jump_um * 1e-6)
        runner.snapped = True
        runner.record.event(runner, "snap", f"the part snapped onto the target across {gap * 1e6:.3g} µm")


def release(runner, phase) -> dict:
    """Open the gripper and retract it by ``phase['retract_um']``; with adhesion the part follows until the
    gripper has retracted ``mechanics.adhesion_retract_um``, then lets go and jumps (module docstring). A part
    still on the gripper when the retraction ends fails the phase. Returns what happened."""
    m = runner.sc.mechanics
    runner._step(GRIP_FRAMES, phase=phase)
    sticks = m.adhesion_retract_um > 0
    out = {"adhesion": sticks}
    if not sticks:
        out.update(_let_go(runner, np.zeros(2)))
    retract = phase["retract_um"] * 1e-6
    v = runner.sc.controller.v_max_mm_s * 1e-3
    n = max(1, int(math.ceil(retract / (v * runner.T))))
    z0 = runner.manip_z
    for i in range(1, n + 1):
        runner.manip_z = z0 + retract * i / n
        runner._step(1, phase=phase)
        if runner.held and runner.manip_z - z0 >= m.adhesion_retract_um * 1e-6 - 1e-12:
            jump = _jump(runner.rng, m.adhesion_jump_um * 1e-6)
            out.update(_let_go(runner, jump), jump_um=(jump * 1e6).tolist())
            runner.record.event(runner, "adhesion", f"the part stuck to the gripper for {m.adhesion_retract_um:g} µm "
                                                    f"and jumped {np.hypot(*jump) * 1e6:.3g} µm on letting go")
    runner.last_retract_m = retract
    if runner.held:
        raise TaskFailed(f"the part still sticks to the gripper after retracting {phase['retract_um']:g} µm "
                         f"(mechanics.adhesion_retract_um = {m.adhesion_retract_um:g}); retract further (retract_um)")
    runner._step(GRIP_FRAMES, phase=phase)
    return out


def _let_go(runner, jump) -> dict:
    """The part leaves the gripper now and comes to rest on the target, ``jump`` (x, y, m) from where it was;
    the controller believes it where its belief put it (it knows nothing of the jump: a verify phase measures
    it). Returns where positioning by the encoders alone would have left it: the belief's error then."""
    st, mn = runner.stage.state(), runner.manip.state()
    target = runner._target_xyz(st.x_true[:3])
    part = runner._part_xyz(mn.x_true[:3], runner.grip)
    believed = runner._poses(True)
    drift = (part[:2] - target[:2]) - (believed.part[:2] - believed.target[:2])
    runner.held = False
    runner.rest = np.array([part[0] - target[0] + jump[0], part[1] - target[1] + jump[1], runner.thickness_m])
    runner.rest_belief = np.array([*(believed.part[:2] - believed.target[:2]), runner.thickness_m])
    return {"encoder_only_um": float(np.hypot(*drift) * 1e6)}


def regrasp(runner, phase) -> None:
    """Come down on the part where it lies and close the gripper on it (module docstring); the caller servos
    it back onto its place and releases it again."""
    runner.manip_z -= runner.last_retract_m
    runner._step(GRIP_FRAMES + 3, phase=phase)
    st, mn = runner.stage.state(), runner.manip.state()
    part = runner._target_xyz(st.x_true[:3]) + runner.rest
    runner.grip = np.array([part[0] - mn.x_true[0], part[1] - mn.x_true[1], part[2] - runner.thickness_m - mn.x_true[2]])
    believed = runner._target_xyz(st.x_enc[:3]) + runner.rest_belief
    runner.grip_belief = np.array([believed[0] - mn.x_enc[0], believed[1] - mn.x_enc[1],
                                   believed[2] - runner.thickness_m - mn.x_enc[2]])
    runner.held = True
    runner.snapped = False
    runner._step(GRIP_FRAMES, phase=phase)
    runner.record.event(runner, "regrasp", "the gripper took the part again where it lay")
