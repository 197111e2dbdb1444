"""Thermal growth: what encoder-only positioning suffers, beside what the visual servo holds.

The StageServo FMU grows each lead screw by ``alpha (L_thermal + x) dT(t)`` with
``dT(t) = dT_amp (1 - exp(-t / tau))``; the encoder sits on the motor and never
sees it. Encoder-only positioning (the PID holding its encoder count, no vision)
therefore lets the TRUE position drift by that amount; the visual servo sees the
part itself and moves the encoder to cancel it. These functions run the
encoder-only twin of a scenario and put both side by side.
"""
from __future__ import annotations

import numpy as np

from microservo.cosim.components import stage_params
from microservo.cosim.loop.record import Run
from microservo.cosim.scenario import Scenario
from microservo.fmus.stage import StageFMU


def expected_drift_m(t_s, alpha_per_K: float, length_m: float, dT_amp_K: float, tau_s: float) -> np.ndarray:
    """Closed form of the growth at a held position: ``alpha L dT_amp (1 - exp(-t/tau))`` (m)."""
    t = np.asarray(t_s, dtype=float)
    return alpha_per_K * length_m * dT_amp_K * (1.0 - np.exp(-t / tau_s))


def encoder_only_drift(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Hold the stage by its encoders alone for the scenario's duration.

    Returns ``(t_s, drift_m)``: frame times and the (N, 2) drift of the TRUE X, Y
    position from where it started (m), with the same FMU parameters as the run.
    """
    T = 1.0 / scenario.run.frame_rate_hz
    n = int(round(scenario.run.duration_s * scenario.run.frame_rate_hz)) + 1
    with StageFMU(stage_params(scenario)) as stage:
        x0 = np.array(stage.state().x_true[:2])
        drift = [np.zeros(2)]
        for _ in range(n - 1):
            drift.append(np.array(stage.step(T).x_true[:2]) - x0)
    return np.arange(n) * T, np.array(drift)


def thermal_summary(run: Run, object_pixel_um: float) -> dict:
    """Encoder-only drift vs the visual servo's hold for a run with thermal growth."""
    sc = run.scenario
    t, drift = encoder_only_drift(sc)
    with StageFMU(stage_params(sc)) as stage:
        p = {k: v.start for k, v in stage.parameters().items()}
        p.update(stage_params(sc))
    alpha = float(p["alpha"])
    expected = np.array([expected_drift_m(t[-1], alpha, float(p[f"{a}.L_thermal"]), float(p["dT_amp"]),
                                          float(p["tau_thermal"])) for a in ("x", "y")])
    v = run.vision
    true_err = np.nanmean(v.true_features_px - run.desired_px[None], axis=1)
    true_err_px = np.hypot(*true_err.T)
    settled = v.t_s >= min(1.0, v.t_s[-1])
    # the tracker's own error (measured minus true, per feature) and one frame of drift bound how far
    # past the deadband a held feature can be seen before the servo acts
    # per feature: the set deadband is triggered by the features' own measurements
    track_err = v.features_px - v.true_features_px
    track_rms_px = float(np.sqrt(np.nanmean(np.sum(track_err ** 2, axis=2))))
    drift_per_frame_px = float(np.max(np.abs(np.diff(drift, axis=0))) * 1e6 / object_pixel_um) if len(drift) > 1 else 0.0
    margin_px = 3.0 * track_rms_px + drift_per_frame_px
    max_err = float(np.nanmax(true_err_px[settled]))
    enc_shift_um = (run.stage.x_enc[-1, :2] - run.stage.x_enc[0, :2]) * 1e6
    return {
        "dT_K": sc.thermal.dT_K,
        "tau_s": sc.thermal.tau_s,
        "duration_s": float(t[-1]),
        "expected_drift_xy_um": (expected * 1e6).tolist(),
        "expected_drift_um": float(np.hypot(*expected) * 1e6),
        "encoder_only_drift_xy_um": (drift[-1] * 1e6).tolist(),
        "encoder_only_drift_um": float(np.hypot(*drift[-1]) * 1e6),
        "encoder_only_drift_px": float(np.hypot(*drift[-1]) * 1e6 / object_pixel_um),
        "visual_servo_max_error_px": max_err,
        "visual_servo_final_error_px": float(true_err_px[-1]),
        "visual_servo_max_error_um": max_err * object_pixel_um,
        "visual_servo_encoder_correction_um": enc_shift_um.tolist(),
        "deadband_px": sc.controller.deadband_px,
        "tracking_rms_px": track_rms_px,
        "hold_margin_px": margin_px,
        "held_within_deadband": bool(max_err <= sc.controller.deadband_px + margin_px),
        "encoder_only_series": {"t_s": t.tolist(), "drift_um": (np.hypot(*drift.T) * 1e6).tolist()},
    }


