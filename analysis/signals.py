"""A run's recorded signals on the vision frame grid, by name: what a regression tube compares.

Every signal is sampled at the frame times ``t_k = k T`` (s). The vision signals are the frame's own;
the stage's (recorded at its faster rate) are linearly interpolated at the frame times; the commands
are the ones applied over ``[t_k, t_k + T]``. Units are in the names.
"""
from __future__ import annotations

import numpy as np

from microservo.cosim.metrics import feature_mean

__all__ = ["DEFAULT_SIGNALS", "SIGNALS", "run_signals", "unknown_signals"]

_AXES = ("x", "y", "z")

#: The signals by name: what each is.
SIGNALS: dict[str, str] = {
    "error_norm_px": "|x - x_D| of the features' mean, as tracked (the step response's error), px",
    "true_error_norm_px": "|x - x_D| of the features' mean where they truly are, px",
    "error_x_px": "x - x_D of the features' mean, column, as tracked, px",
    "error_y_px": "x - x_D of the features' mean, row, as tracked, px",
    **{f"{a}_true_um": f"the stage's true {a} position (thermal growth included), µm" for a in _AXES},
    **{f"{a}_enc_um": f"the stage's {a} encoder, µm" for a in _AXES},
    **{f"u_{a}_mm_s": f"the command on {a} applied over the frame, mm/s" for a in _AXES},
}
#: What a tube compares when the user names no signal.
DEFAULT_SIGNALS = ("error_norm_px",)


def unknown_signals(names) -> list[str]:
    """The names in ``names`` that are not signals."""
    return [n for n in names if n not in SIGNALS]


def run_signals(run, names=DEFAULT_SIGNALS) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``(t_s, {name: values})`` of a finished run (:class:`microservo.cosim.loop.record.Run`) at its frame
    times. A command on an axis the controller does not drive is zero."""
    bad = unknown_signals(names)
    if bad:
        raise ValueError(f"unknown signal(s) {', '.join(bad)}; known: {', '.join(SIGNALS)}")
    v, s = run.vision, run.stage
    t = np.asarray(v.t_s, dtype=float)
    out = {}
    err = feature_mean(v.error_px) if len(t) else np.empty((0, 2))
    for name in names:
        if name == "error_norm_px":
            out[name] = np.hypot(err[:, 0], err[:, 1])
        elif name == "true_error_norm_px":
            te = feature_mean(v.true_features_px) - np.asarray(run.desired_px, dtype=float).mean(axis=0)
            out[name] = np.hypot(te[:, 0], te[:, 1])
        elif name in ("error_x_px", "error_y_px"):
            out[name] = err[:, 0 if name == "error_x_px" else 1].copy()
        elif name.endswith(("_true_um", "_enc_um")):
            axis = _AXES.index(name[0])
            rec = s.x_true if name.endswith("_true_um") else s.x_enc
            out[name] = np.interp(t, np.asarray(s.t_s, float), np.asarray(rec, float)[:, axis]) * 1e6
        else:  # u_<axis>_mm_s
            dofs = list(run.scenario.controller.dofs)
            axis = name[2]
            out[name] = (np.asarray(v.command, float)[:, dofs.index(axis)] * 1e3 if axis in dofs
                         else np.zeros(len(t)))
    return t, out
