"""Benchmark: a camera turned against the stage, the controller on the model's map: each run's settling beside the
analysis' prediction of it.

Run:  .venv/bin/python bench/bench_turned_camera.py [--objectives 20X,100X,200X,500X] [--rotations 0,20,30,42,48,55]
          [--seeds 1] [--draws N] [--texture NAME] [--set key=value ...] [--out FILE]

Every point is a 2 s run of the default 50 px step with ``camera.rotation_deg`` = the rotation and
``controller.jacobian = "model"`` (the map does not know the camera is turned: a rotation error of that
angle; the analysis tolerates up to its ``max_rotation_deg``, about the phase margin). Per objective and
rotation the analysis' ``run`` entry (:func:`microservo.analysis.robust.robustness`): the loop on the stage
FMU over seeded draws of the tracker's measurement noise
(:func:`microservo.analysis.tracker_noise.measured_noise_px`), their median (the prediction) and range, and
the same loop with an ideal tracker. Per seed
(``run.seed`` 1..``--seeds``) the co-simulation (:func:`microservo.cosim.loop.master.run_scenario`), its
settling read by :func:`microservo.cosim.metrics.step_metrics`.

Printed: a row per objective, rotation and seed (frames of 1/30 s), the run within one frame of the
prediction, of the ideal tracker's figure, and of the noisy draws' range (a run that does not settle is
inside where some draws do not); per objective and rotation
the spread of the runs' own settling over the seeds (the co-simulation's, not the analysis'); the counts.
``--texture`` puts a natural texture of bench/natural_textures.py (scikit-image's, written to a PNG) under the
microscope instead of the default scene.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _paths  # noqa: E402

BASE = ["controller.jacobian=model", "run.duration_s=2.0"]


def texture_keys(name: str, objective: str, folder: str) -> list[str]:
    """Scenario keys putting scikit-image's ``name`` (its 512 px centre, as a PNG in ``folder``) under ``objective``:
    a texture pixel of 1.4 image pixels, so that the texture spans the frame and the step."""
    import cv2
    from natural_textures import texture

    from microservo.cosim.microscope.optics import catalog

    path = os.path.join(folder, f"{name}.png")
    if not os.path.exists(path):
        cv2.imwrite(path, np.clip(texture(name, size=512) * 255.0 + 0.5, 0, 255).astype(np.uint8))
    px_um = catalog()[objective].object_pixel_m[0] * 1e6 * 1.4
    return ["scene.name=image", f"scene.image={path}", f"scene.pixel_size_um={px_um:.6g}"]


def frames(ts: float | None) -> str:
    return "-" if ts is None else f"{ts * 30:.0f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objectives", default="20X,100X,200X,500X")
    ap.add_argument("--rotations", default="0,20,30,42,48,55", help="camera.rotation_deg values (deg)")
    ap.add_argument("--seeds", type=int, default=1, help="runs per point, run.seed = 1..N")
    ap.add_argument("--draws", type=int, default=None,
                    help="noisy draws of the prediction (default: robust.RUN_NOISE_DRAWS, what analyze uses)")
    ap.add_argument("--texture", default="", help="a scikit-image texture name (bench/natural_textures.py)")
    ap.add_argument("--set", action="append", default=[], help="more scenario keys, key=value")
    ap.add_argument("--out", default="", help="write the rows as JSON here")
    args = ap.parse_args(argv)
    _paths.prepare()

    from microservo.analysis import robust
    from microservo.cosim import scenario as sc_mod
    from microservo.cosim.loop.master import run_scenario
    from microservo.cosim.metrics import step_metrics

    T = 1.0 / 30.0
    folder = tempfile.mkdtemp(prefix="bench_turned_")
    rows, spreads = [], []
    start = time.perf_counter()
    print(f"{'obj':>5} {'rot':>4} {'seed':>4} | {'run':>4} | {'median':>6} {'1 fr':>4} | {'ideal':>5} {'1 fr':>4} | "
          f"{'noisy range':>11} {'in':>3} | noise px  (settling in frames of 1/30 s; '-' = not settled)")
    for obj in args.objectives.split(","):
        tex = texture_keys(args.texture, obj, folder) if args.texture else []
        for rot in (float(r) for r in args.rotations.split(",")):
            keys = BASE + tex + args.set + [f"optics.objective={obj}", f"camera.rotation_deg={rot:g}"]
            runs = []
            for seed in range(1, args.seeds + 1):
                sc = sc_mod.load(None, keys + [f"run.seed={seed}"])
                draws = robust.RUN_NOISE_DRAWS if args.draws is None else args.draws
                pred = robust.robustness(sc, [obj], noise_draws=draws)[obj]["run"]
                run = run_scenario(sc)
                v = run.vision
                m = step_metrics(v.t_s, v.error_px, run.step_vector_px, sc.controller.deadband_px)
                ts = m.settling_time_s if run.status == "ok" and m.settled else None
                p = pred["settling_time_s"] if pred["status"] == "ok" else None  # the noisy draws' median
                ideal = pred.get("ideal_settling_s", pred["settling_time_s"]) if pred["status"] == "ok" else None
                noise = pred.get("noise") or {}
                rng_s = noise.get("settling_range_s") if pred["status"] == "ok" else None
                one = ts is not None and p is not None and abs(ts - p) <= T + 1e-9
                one_ideal = ts is not None and ideal is not None and abs(ts - ideal) <= T + 1e-9
                # inside the draws' spread: within a frame of their range, or not settled where some draws do not
                inside = (ts is not None and rng_s is not None and rng_s[0] - T - 1e-9 <= ts <= rng_s[1] + T + 1e-9) \
                    or (ts is None and pred["status"] == "ok" and noise.get("settled_fraction", 1.0) < 1.0)
                spread = rng_s is None or rng_s[1] - rng_s[0] > T + 1e-9 or noise.get("settled_fraction", 1.0) < 1.0
                rows.append({"objective": obj, "rotation_deg": rot, "seed": seed, "run_status": run.status,
                             "run_settling_s": ts, "predicted_status": pred["status"], "predicted_settling_s": p,
                             "ideal_settling_s": ideal, "within_one_frame_of_ideal": one_ideal,
                             "noise_px": noise.get("noise_px"), "noisy_settling_s": noise.get("settling_time_s"),
                             "noisy_range_s": rng_s, "noisy_settled_fraction": noise.get("settled_fraction"),
                             "draws": noise.get("draws"), "noise_dependent": spread, "within_one_frame": one,
                             "within_range": inside})
                runs.append(ts)
                rs = "-" if rng_s is None else f"{frames(rng_s[0])}..{frames(rng_s[1])}"
                print(f"{obj:>5} {rot:4.0f} {seed:4d} | {frames(ts):>4} | {frames(p):>6} {'yes' if one else 'NO':>4} | "
                      f"{frames(ideal):>5} {'yes' if one_ideal else 'NO':>4} | {rs:>11} {'yes' if inside else 'NO':>3} | "
                      f"{noise.get('noise_px', math.nan):.4f}", flush=True)
            if args.seeds > 1:
                done = [r for r in runs if r is not None]
                spreads.append({"objective": obj, "rotation_deg": rot, "settled": len(done), "runs": len(runs),
                                "min_s": min(done) if done else None, "max_s": max(done) if done else None})
                print(f"{'':>5} {'':>4} runs' own settling over {len(runs)} seeds: {len(done)} settle, frames "
                      f"{frames(min(done) if done else None)}..{frames(max(done) if done else None)}")
    n = len(rows)
    settled = sum(r["run_settling_s"] is not None for r in rows)
    one = sum(r["within_one_frame"] for r in rows)
    one_ideal = sum(r["within_one_frame_of_ideal"] for r in rows)
    inside = sum(r["within_range"] for r in rows)
    wide = sum(s["max_s"] is None or s["max_s"] - s["min_s"] > T + 1e-9 or s["settled"] < s["runs"] for s in spreads)
    dep = [r for r in rows if r["noise_dependent"]]
    n_draws = max((r["draws"] or 0 for r in rows), default=0)
    print(f"{n} runs, {settled} settle; within one frame of the prediction (the noisy draws' median): {one}/{n}, "
          f"of the ideal tracker's: {one_ideal}/{n}; within one frame of the noisy draws' range: {inside}/{n}" + (f"; points whose own runs spread over more than a "
          f"frame across seeds: {wide}/{len(spreads)}" if spreads else "") +
          f"; {time.perf_counter() - start:.0f} s")
    if dep:
        print(f"runs whose draws spread over more than a frame: {len(dep)}; within one frame of the range: "
              f"{sum(r['within_range'] for r in dep)}/{len(dep)} (a run like one more draw: "
              f"{(n_draws - 1) / (n_draws + 1):.2f} expected with {n_draws} draws)")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"base": BASE + args.set, "texture": args.texture, "rows": rows, "spreads": spreads}, fh,
                      indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
