"""Benchmark of the robust analysis against co-simulation: a grid across each predicted boundary, the agreement rate.

Run:  .venv/bin/python bench/bench_robust.py [--out DIR] [--seeds 3] [--workers N] [--objective 100X]

For the paper's design at one objective, the linear model predicts four boundaries
(:mod:`microservo.analysis.robust`): the uniform scale error of the controller's map (its
smallest stable scale), the rotation error (its largest), the rig's delay (the largest stable
``timing.compute_s``) and the jitter (the largest uniform ``timing.jitter_s`` on top of 30 ms of
computation whose worst case is stable). Each is crossed by a grid of points on both sides,
every point co-simulated with ``--seeds`` seeds through the sweep engine
(:func:`microservo.cosim.batch.sweep.run_sweep`) and predicted with the same seed's delays
(:func:`microservo.analysis.robust.predicted_status`: the loop on the stage FMU with an ideal camera, over
seeded draws of the tracker's noise measured on that run's frames, the draws' median settling, as the
analysis' ``run`` entry predicts it). The runs: 2 s, a 50 px step at 30 deg (a
mirror must be excited across it), a search radius of 48 px so that near the scale boundary the
tracker's own prediction (the controller's wrong map) does not lose the features first.

A point agrees when both settle within the run (the prediction: a stable loop whose tracker keeps the features
and whose simulated step settles), or neither does (a stop, a loop still ringing, or an unstable loop that
stayed bounded in a limit cycle the tracker's wider search follows);
its settling agrees when both settle within one frame of each other (and, for the lightly damped
loops near a boundary, within the larger of a frame and 10 %). The *band* is the grid
point on each side nearest the boundary (one step of the grid): the goal is every run outside
it agreeing. Printed: per boundary and overall, the agreement rate of all runs and of those
outside the band, and the settling agreement; written to DIR/bench_robust.json.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

BASE = ["run.duration_s=2.0", "step.direction_deg=30", "features.search_radius_px=48"]
JITTER_COMPUTE_S = 0.030
SCALE_FACTORS = (0.6, 0.8, 0.9, 0.95, 1.05, 1.12, 1.3, 1.7, 2.6)
ROTATION_OFFSETS_DEG = (-35.0, -20.0, -10.0, -4.0, 4.0, 10.0, 20.0)
DELAY_FACTORS = (0.4, 0.7, 0.85, 0.95, 1.05, 1.15, 1.35)
JITTER_OFFSETS_S = (-0.015, -0.008, -0.003, 0.003, 0.008, 0.015)


def boundaries(objective: str) -> dict:
    """The predicted boundaries and the grid across each: {name: (boundary, key, [(value, scenario value)])}."""
    from microservo.analysis import design, robust
    from microservo.cosim import scenario as sc_mod

    sc = sc_mod.load(None, BASE + [f"optics.objective={objective}"])
    d = design.design_from_scenario(sc)
    m = robust.robust_margins(d)
    s0, r0, t0 = m["scale_min"], m["max_rotation_deg"], m["max_extra_delay_s"]
    j0 = robust.max_stable_delay_s(d.replace(delay_s=JITTER_COMPUTE_S))
    T = d.T_s
    jit = [j0 + x for x in JITTER_OFFSETS_S if 0 < j0 + x < T]
    return {
        "scale": (s0, "controller.map_scale", [(s0 * f, [s0 * f, s0 * f]) for f in SCALE_FACTORS]),
        "rotation": (r0, "controller.map_rotation_deg", [(r0 + x, r0 + x) for x in ROTATION_OFFSETS_DEG]),
        "latency": (t0, "timing.compute_s", [(t0 * f, t0 * f) for f in DELAY_FACTORS]),
        "jitter": (j0, "timing.jitter_s", [(j, j) for j in jit]),
    }


def band_of(boundary: float, values: list[float]) -> set[int]:
    """Indices of the grid point on each side nearest the boundary."""
    below = [i for i, v in enumerate(values) if v < boundary]
    above = [i for i, v in enumerate(values) if v >= boundary]
    return ({max(below, key=lambda i: values[i])} if below else set()) | (
        {min(above, key=lambda i: values[i])} if above else set())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="folder for the sweeps and bench_robust.json (default: a temporary one)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--objective", default="100X")
    args = ap.parse_args(argv)


    from microservo.analysis import design, robust
    from microservo.analysis.tracker_noise import measured_noise_px
    from microservo.cosim import scenario as sc_mod
    from microservo.cosim.batch import spec
    from microservo.cosim.batch.results import RESULTS_FILE, Results
    from microservo.cosim.batch.sweep import run_sweep

    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_robust_"))
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    T = 1 / 30
    report = {"objective": args.objective, "seeds": args.seeds, "base": BASE, "boundaries": {}}
    totals = {"runs": 0, "agree": 0, "outside": 0, "agree_outside": 0, "settle_pairs": 0, "settle_agree": 0,
              "settle_10": 0}
    for name, (b, key, grid) in boundaries(args.objective).items():
        extra = [f"timing.compute_s={JITTER_COMPUTE_S}"] if name == "jitter" else []
        base = sc_mod.load(None, BASE + extra + [f"optics.objective={args.objective}"])
        data = base.to_dict()
        data["sweep"] = {"repeats": args.seeds, "grid": {key: [v for _, v in grid]}}
        sweep = spec.from_dict(data, source=f"bench_robust {name}", base_dir=".")
        run_sweep(sweep, out / name, workers=args.workers, force=True)
        db = Results.open(out / name / RESULTS_FILE)
        rows = db.rows()
        db.close()
        band = band_of(b, [x for x, _ in grid])
        points = []
        for i, (x, v) in enumerate(grid):
            text = json.dumps(v) if isinstance(v, list) else repr(v)
            sc_over = BASE + extra + [f"optics.objective={args.objective}", f"{key}={text}"]
            for r in (r for r in rows if r["point"] == i):
                sc = sc_mod.load(None, sc_over + [f"run.seed={r['seed']}"])
                d = design.design_from_scenario(sc)
                a = math.radians(sc.step.direction_deg)
                p = robust.predicted_status(d, step_vec_px=(sc.step.px * math.cos(a), sc.step.px * math.sin(a)),
                                            search_radius_px=max(sc.features.search_radius_px,
                                                                 sc.features.reach_px),  # lost beyond the reach
                                            frames=int(round(sc.run.duration_s * 30)), seed=sc.run.seed,
                                            deadband_px=sc.controller.deadband_px,
                                            noise_px=measured_noise_px(sc), noise_draws=robust.RUN_NOISE_DRAWS)
                ts_c = r["settling_time_s"]
                settled = r["status"] == "ok" and ts_c is not None and math.isfinite(ts_c)
                agree = (p["status"] == "ok" and p["settling_time_s"] is not None) == settled
                pair = p["settling_time_s"] is not None and ts_c is not None and math.isfinite(ts_c)
                settle_ok = pair and abs(p["settling_time_s"] - ts_c) <= T + 1e-9
                settle_10 = pair and abs(p["settling_time_s"] - ts_c) <= max(T, 0.1 * ts_c) + 1e-9
                points.append({"value": x, "seed": r["seed"], "in_band": i in band, "predicted": p["status"],
                               "cosim": r["status"], "agree": agree, "predicted_settling_s": p["settling_time_s"],
                               "cosim_settling_s": ts_c if ts_c is None or math.isfinite(ts_c) else None,
                               "settling_within_one_frame": settle_ok if pair else None,
                               "settling_within_10_pct": settle_10 if pair else None})
        n = len(points)
        outside = [p for p in points if not p["in_band"]]
        pairs = [p for p in points if p["settling_within_one_frame"] is not None]
        rec = {"boundary": b, "key": key, "runs": n, "agreement": sum(p["agree"] for p in points) / max(1, n),
               "outside_band_runs": len(outside),
               "agreement_outside_band": sum(p["agree"] for p in outside) / max(1, len(outside)),
               "settling_pairs": len(pairs),
               "settling_within_one_frame": sum(p["settling_within_one_frame"] for p in pairs) / max(1, len(pairs)),
               "settling_within_10_pct": sum(p["settling_within_10_pct"] for p in pairs) / max(1, len(pairs)),
               "points": points}
        report["boundaries"][name] = rec
        totals["runs"] += n
        totals["agree"] += sum(p["agree"] for p in points)
        totals["outside"] += len(outside)
        totals["agree_outside"] += sum(p["agree"] for p in outside)
        totals["settle_pairs"] += len(pairs)
        totals["settle_agree"] += sum(p["settling_within_one_frame"] for p in pairs)
        totals["settle_10"] += sum(p["settling_within_10_pct"] for p in pairs)
        print(f"{name:9s} boundary {b:.4g} ({key}): {n} runs, agreement {rec['agreement']:.3f}, outside the band "
              f"{rec['agreement_outside_band']:.3f} ({len(outside)} runs), settling within one frame "
              f"{rec['settling_within_one_frame']:.3f}, within max(a frame, 10 %) {rec['settling_within_10_pct']:.3f} "
              f"({len(pairs)} settled pairs)")
        for p in points:
            if not p["agree"]:
                print(f"          disagrees: value {p['value']:.4g} seed {p['seed']}: predicted {p['predicted']}, "
                      f"co-simulated {p['cosim']}{' (in the band)' if p['in_band'] else ''}")
    report["agreement_rate"] = totals["agree"] / max(1, totals["runs"])
    report["agreement_rate_outside_band"] = totals["agree_outside"] / max(1, totals["outside"])
    report["settling_within_one_frame_rate"] = totals["settle_agree"] / max(1, totals["settle_pairs"])
    report["settling_within_10_pct_rate"] = totals["settle_10"] / max(1, totals["settle_pairs"])
    report["seconds"] = time.perf_counter() - start
    (out / "bench_robust.json").write_text(json.dumps(report, indent=1, default=float))
    print(f"overall: {totals['runs']} runs, agreement rate {report['agreement_rate']:.3f}; outside the one-step band "
          f"{report['agreement_rate_outside_band']:.3f} ({totals['outside']} runs); settling within one frame "
          f"{report['settling_within_one_frame_rate']:.3f}, within max(a frame, 10 %) "
          f"{report['settling_within_10_pct_rate']:.3f} ({totals['settle_pairs']} pairs); "
          f"{report['seconds']:.0f} s; {out / 'bench_robust.json'}")
    return 0 if report["agreement_rate_outside_band"] == 1.0 else 1


if __name__ == "__main__":
    sys.exit(main())
