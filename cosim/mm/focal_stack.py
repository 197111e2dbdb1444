"""Focal stacks through any Micro-Manager core: a useq-schema z-stack run by the core's MDA runner.

:func:`mda_z_stack` runs ``MDASequence(z_plan=ZAbsolutePositions(...))`` (absolute z, so
the stack does not depend on where the focus is: a relative z plan is relative to the
position's z, or to 0 without one, never to the current focus), collects each frame with
the focus position the engine read back, and optionally hands ``output`` to the runner
(an ``.ome.tiff`` / ``.ome.zarr`` path: what Micro-Manager's writers write). On the
simulated core the true z of each frame is recorded too.
"""
from __future__ import annotations

import numpy as np

from microservo.cosim.loop.focal_stack import FocalStack
from microservo.cosim.mm.extra import load
from microservo.cosim.output.images import to_grey
from microservo.errors import AcquisitionError, InputError


def mda_z_stack(core, z_um, *, output=None) -> FocalStack:
    """The focal stack at the absolute focus positions ``z_um`` (µm, in order) by the core's MDA.

    Returns a :class:`microservo.cosim.loop.focal_stack.FocalStack`: frames (K, H, W), the
    encoder z of each frame (m; the engine's read-back), the true z (m; NaN but on the
    simulated core).
    """
    _, _, useq = load("an MDA z-stack")
    z = np.asarray(z_um, dtype=float).ravel()
    if z.size < 3 or not np.all(np.isfinite(z)):
        raise InputError(f"z_um: {z.size} positions; a focal stack needs at least 3 finite z values (µm)")
    if not core.getFocusDevice():
        raise InputError("the core has no focus device (setFocusDevice) to move through the stack")
    seq = useq.MDASequence(z_plan=useq.ZAbsolutePositions(absolute=z.tolist()))
    scope = getattr(core, "microscope", None)
    frames, z_enc, z_true, poses = [], [], [], []

    def on_frame(img, event, meta):
        frames.append(to_grey(np.array(img, copy=True), len(frames)))
        position = (meta or {}).get("position") or {}
        z_enc.append(float(position["z"]) if position.get("z") is not None else float(core.getPosition()))
        if scope is not None:
            rec = scope.frames[-1]
            z_true.append(float(rec.pose[2]))
            poses.append(rec.pose)

    core.mda.events.frameReady.connect(on_frame)
    try:
        core.mda.run(seq, output=output)
    finally:
        core.mda.events.frameReady.disconnect(on_frame)
    if len(frames) != z.size:
        raise AcquisitionError(f"the MDA z-stack returned {len(frames)} of {z.size} frames (see the pymmcore-plus log)")
    z_enc_m = np.array(z_enc) * 1e-6
    return FocalStack(frames=np.stack(frames), z_encoder_m=z_enc_m,
                      z_true_m=np.array(z_true) if scope is not None else np.full(z.size, np.nan),
                      poses_true=np.array(poses) if scope is not None else None,
                      meta={"z_requested_m": (z * 1e-6).tolist(), "source": "Micro-Manager MDA",
                            "output": None if output is None else str(output)})
