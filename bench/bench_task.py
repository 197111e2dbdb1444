"""Benchmark of microassembly tasks: the placement over seeds, the analysis' phase times, the turret, adhesion.

Run:  .venv/bin/python bench/bench_task.py [--seeds 10] [--releases 100] [--workers N] [--out DIR]

1. ``examples/assembly_place_chip.toml`` over ``--seeds`` seeds (1..N): per seed the status, the lateral
   placement error and the height error at release (µm), the task's time; the largest over the seeds; each
   phase's mean share of the task's time; how many servo phases end within one frame of their prediction
   (:func:`microservo.analysis.task_prediction.with_prediction`, each from the error it started with).
   Beside it, in the same runs, where the encoders alone would have left the part: its offset from its place
   when the gripper let go, had the manipulator been stopped where its encoders said (the drift and the
   registration the vision corrected).
2. The turret: a change 100X -> 200X without re-acquiring, its parcentric offset known to the controller or
   not, for an offset the wider search finds and one beyond it: status, how far the prediction missed, why.
3. Adhesion: ``--releases`` seeded releases at 500X (the chip sticks for 5 µm and jumps up to 1.5 µm), the
   verify phase at 0.5 µm with up to 3 re-grasps: how many releases left the chip more than 0.5 µm off
   (truth), how many of those verify measured as off (detected), false alarms, and how the re-grasp loop
   ended.
Written to DIR/bench_task.json.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _paths  # noqa: E402,F401

from microservo.analysis.task_prediction import with_prediction  # noqa: E402
from microservo.cosim import scenario as sc_mod  # noqa: E402
from microservo.cosim.output.task_files import run_task_and_write, task_summary  # noqa: E402
from microservo.cosim.output.terminal import format_table  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
EXAMPLE = EXAMPLES / "assembly_place_chip.toml"
FINE = [{"kind": "acquire"}, {"kind": "servo", "name": "fine"}, {"kind": "release", "retract_um": 10.0}]


def variant(phases, **keys):
    """The example's rig with ``phases`` and keys replaced (``section__key``)."""
    return sc_mod.load(EXAMPLE).replace(task=phases, **keys)


def placement(seed: int) -> dict:
    sc = sc_mod.load(EXAMPLE).replace(run__seed=seed)
    start = time.perf_counter()
    summary = with_prediction(sc, task_summary(run_task_and_write(sc, None)))
    wall = time.perf_counter() - start
    pred = {p["name"]: p["predicted_s"] for p in summary["prediction"]["phases"]}
    T = 1.0 / sc.run.frame_rate_hz
    servo = [p for p in summary["phases"] if p["kind"] in ("servo", "zoom")]
    within = sum(1 for p in servo if pred[p["name"]] is not None and abs(p["duration_s"] - pred[p["name"]]) <= T + 1e-9)
    release = next((p for p in summary["phases"] if p["kind"] == "release"), None)
    return {"seed": seed, "status": summary["status"], "message": summary["message"],
            "lateral_um": summary["final_error_um"]["lateral"], "height_um": summary["placement_gap_error_um"],
            "total_s": summary["total_time_s"], "predicted_s": summary["prediction"]["total_s"],
            "share": summary["phase_share"], "servo_phases": len(servo), "servo_within_frame": within,
            "encoder_only_um": None if release is None else release.get("info", {}).get("encoder_only_um"),
            "wall_s": wall}


def turret(known: bool, offset_um) -> dict:
    phases = [{"kind": "acquire"}, {"kind": "servo", "tolerance_um": 1.0},
              {"kind": "objective", "to": "200X", "reacquire": False}, {"kind": "servo"}]
    sc = variant(phases, optics__objective="100X", part__start_um=[40.0, -30.0, 0.0], turret__parfocal_um={},
                 turret__parcentric_um={"200X": list(offset_um)}, turret__offsets_known=known, features__reach_px=24)
    d = task_summary(run_task_and_write(sc, None))
    obj = d["phases"][2] if len(d["phases"]) > 2 else {}
    miss = obj.get("info", {}).get("prediction_miss_px")
    return {"known": known, "offset_um": list(offset_um), "status": d["status"],
            "miss_px": None if not miss else max(miss.values()), "message": d["message"] or obj.get("message", ""),
            "total_s": d["total_time_s"]}


def adhesion(seed: int) -> dict:
    phases = FINE + [{"kind": "verify", "tolerance_um": 0.5, "regrasp": 3}]
    sc = variant(phases, optics__objective="500X", part__start_um=[18.0, -12.0, 0.0], run__seed=seed,
                 mechanics__adhesion_retract_um=5.0, mechanics__adhesion_jump_um=1.5)
    d = task_summary(run_task_and_write(sc, None))
    attempts = d["phases"][-1].get("info", {}).get("attempts", [])
    first = attempts[0] if attempts else None
    return {"seed": seed, "status": d["status"], "attempts": len(attempts),
            "first_true_um": None if first is None else math.hypot(*first["true_um"]),
            "first_measured_um": None if first is None else math.hypot(*first["measured_um"]),
            "final_um": d["final_error_um"]["lateral"], "message": d["message"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--releases", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="bench_task_"))
    out.mkdir(parents=True, exist_ok=True)
    with ProcessPoolExecutor(args.workers) as pool:
        runs = list(pool.map(placement, range(1, args.seeds + 1)))
        tur = list(pool.map(turret, (True, False, True, False), ([15.0, -12.0], [15.0, -12.0], [4.0, -3.0], [4.0, -3.0])))
        adh = list(pool.map(adhesion, range(1, args.releases + 1)))

    print(f"1. {EXAMPLE.name} over {args.seeds} seeds")
    print(format_table(["seed", "status", "lateral µm", "encoders alone µm", "height µm", "task s", "predicted s",
                        "servo in 1 frame", "wall s"],
                       [[r["seed"], r["status"], round(r["lateral_um"], 3),
                         None if r["encoder_only_um"] is None else round(r["encoder_only_um"], 3),
                         None if r["height_um"] is None else round(r["height_um"], 3), round(r["total_s"], 3),
                         round(r["predicted_s"], 3), f"{r['servo_within_frame']}/{r['servo_phases']}",
                         round(r["wall_s"], 1)] for r in runs]))
    ok = [r for r in runs if r["status"] == "ok"]
    lat = max(r["lateral_um"] for r in runs)
    hgt = max(abs(r["height_um"]) for r in runs if r["height_um"] is not None)
    within = sum(r["servo_within_frame"] for r in runs), sum(r["servo_phases"] for r in runs)
    print(f"   ok {len(ok)}/{len(runs)}; largest lateral error {lat:.3f} µm (goal 0.5); largest height error "
          f"{hgt:.3f} µm (goal 0.25); servo phases within one frame of the prediction {within[0]}/{within[1]}")
    names = list(runs[0]["share"])
    mean_total = sum(r["total_s"] for r in runs) / len(runs)
    print(f"   mean task time {mean_total:.2f} s simulated; mean share of each phase:")
    print(format_table(["phase", "share %"],
                       [[n, round(100 * sum(r["share"].get(n, 0.0) for r in runs) / len(runs), 1)] for n in names]))

    print("\n2. turret 100X -> 200X without re-acquiring (features.reach_px = 24)")
    print(format_table(["offsets known", "parcentric µm", "status", "prediction miss px", "why"],
                       [[t["known"], t["offset_um"], t["status"], None if t["miss_px"] is None else round(t["miss_px"], 1),
                         t["message"][:110]] for t in tur]))

    off = [a for a in adh if a["first_true_um"] is not None and a["first_true_um"] > 0.5]
    detected = [a for a in off if a["first_measured_um"] > 0.5]
    false_alarms = [a for a in adh if a["first_true_um"] is not None and a["first_true_um"] <= 0.5
                    and a["first_measured_um"] > 0.5]
    ended_ok = sum(1 for a in adh if a["status"] == "ok")
    said = sum(1 for a in adh if a["status"] != "ok" and "re-grasp" in a["message"])
    within_tol = sum(1 for a in adh if a["status"] == "ok" and a["final_um"] <= 0.5 + 0.06)
    print(f"\n3. adhesion: {len(adh)} seeded releases at 500X (sticks 5 µm, jumps up to 1.5 µm), verify at 0.5 µm, "
          "up to 3 re-grasps")
    print(f"   released more than 0.5 µm off: {len(off)}; detected by verify: {len(detected)}/{len(off)}; "
          f"false alarms: {len(false_alarms)}")
    print(f"   the re-grasp loop ended within tolerance in {ended_ok} (true error within 0.5 µm + 0.06 in "
          f"{within_tol}), said it could not in {said}, other ends {len(adh) - ended_ok - said}")
    result = {"placement": runs, "turret": tur, "adhesion": adh,
              "summary": {"largest_lateral_um": lat, "largest_height_um": hgt, "servo_within_frame": within,
                          "misplaced": len(off), "detected": len(detected), "false_alarms": len(false_alarms),
                          "regrasp_ok": ended_ok, "regrasp_said_could_not": said}}
    (out / "bench_task.json").write_text(json.dumps(result, indent=1, default=str))
    print(f"\nwritten {out / 'bench_task.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
