"""``microservo run [SCENARIO.toml] --out DIR``: one co-simulation run, its files and a short table."""
from __future__ import annotations

import argparse
import contextlib
import sys

from microservo.analysis.cli import options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run one scenario (co-simulation) and write its results",
                       description="Run one scenario: the stage FMU, the camera, the SSD tracker and the eq. 17 "
                                   "controller stepped together. Writes DIR/summary.json, vision.csv, stage.csv, "
                                   "scenario.toml and step_response.png. Exit 1 if the run had to stop.")
    options.add_scenario(p)
    options.add_out(p)
    options.add_set(p)
    p.add_argument("--allow-unstable", action="store_true", help="run a design that the linear analysis predicts unstable")
    p.set_defaults(func=handle)


def summary_rows(summary: dict, timing: dict | None = None) -> list[list]:
    """The terminal table of one run's summary (and its real-time factor from ``timing``)."""
    rows = [["status", summary["status"]], ["objective", summary["objective"]],
            ["step", f"{summary['step_px']:.1f} px = {summary['step_um']:.2f} µm"],
            ["settling time (s)", summary["settling_time_s"]], ["rise time (s)", summary["rise_time_s"]],
            ["overshoot (%)", summary["overshoot_pct"]], ["steady-state error (µm)", summary["steady_state_error_um"]],
            ["final error (px)", summary["final_error_px"]],
            ["real-time factor (frame loop)", (timing or {}).get("real_time_factor")]]
    if summary.get("focus"):
        fo = summary["focus"]
        rows += [["focus: settling time (s)", fo["settling_time_s"]], ["focus: overshoot (µm)", fo["overshoot_um"]],
                 ["focus: final |dz| (µm)", fo["final_abs_dz_um"]], ["focus: band (µm)", fo["band_um"]]]
    if "thermal" in summary:
        th = summary["thermal"]
        rows += [["thermal: encoder-only drift (µm)", th["encoder_only_drift_um"]],
                 ["thermal: expected alpha L dT (µm)", th["expected_drift_um"]],
                 ["thermal: servo max error (px)", th["visual_servo_max_error_px"]],
                 ["thermal: held within deadband (+ tracking margin)", th["held_within_deadband"]]]
    return rows


#: What the PNG helper imports while the run is set up and simulated (module docstring of cosim.batch.helper).
DRAWING_MODULES = ("microservo.cosim.output.plots", "matplotlib.figure", "matplotlib.backends.backend_agg")


def handle(args) -> int:
    from microservo.cosim.batch.helper import Helper, worth_a_helper

    # first, so that matplotlib is imported on the other core while this process imports and runs
    with contextlib.ExitStack() as stack:
        drawer = stack.enter_context(Helper(*DRAWING_MODULES)) if args.helpers and worth_a_helper() else None
        from microservo.analysis.preflight import run_preflight
        from microservo.cosim.output.run import run_and_write

        scenario = options.load_scenario(args)
        options.check_out(args)
        if scenario.task:
            return run_task(scenario, args)
        from microservo.analysis.preflight import preflight_notes

        for note in preflight_notes(scenario):
            print(note, file=sys.stderr)
        with options.output(args, "microservo run") as out:
            res = run_and_write(scenario, out, preflight=run_preflight, allow_unstable=args.allow_unstable,
                                progress=sys.stderr.isatty(), drawer=drawer)
    from microservo.cosim.output.terminal import format_table

    summary = res.summary
    for note in summary["notes"]:
        print(f"note: {note}")
    print(format_table(["metric", "value"], summary_rows(summary, res.timings)))
    if summary["message"]:
        print(summary["message"])
    print(f"results in {args.out}")
    return 0 if summary["status"] == "ok" else 1


def task_rows(summary: dict) -> list[list]:
    """The terminal table of a task: one row per phase, its time beside the analysis' prediction."""
    predicted = {p["name"]: p["predicted_s"] for p in summary.get("prediction", {}).get("phases", [])}
    rows = []
    for p in summary["phases"]:
        err = p["error_um"]
        shown = "" if err[0] != err[0] else f"{(err[0] ** 2 + err[1] ** 2) ** 0.5:.3g}"
        pred = predicted.get(p["name"])
        rows.append([p["name"], p["kind"], p["objective_end"], f"{p['start_s']:.2f}", f"{p['duration_s']:.3f}",
                     "" if pred is None else f"{pred:.3f}", "yes" if p["settled"] else "NO", shown, p["message"][:60]])
    return rows


def run_task(scenario, args) -> int:
    """``run`` of a task scenario (``[[task]]``): its phases in order, task.json and task.png."""
    from microservo.analysis.task_prediction import with_prediction
    from microservo.cosim.output.files import write_json
    from microservo.cosim.output.task_files import run_task_and_write, task_summary
    from microservo.cosim.output.terminal import format_table

    with options.output(args, "microservo run") as out:
        record = run_task_and_write(scenario, out)
        summary = with_prediction(scenario, task_summary(record))
        write_json(out / "task.json", summary)
    print(format_table(["phase", "kind", "objective", "start s", "time s", "predicted s", "done", "error µm",
                        "message"], task_rows(summary)))
    pred = summary["prediction"]
    if pred.get("error"):
        print(f"task time {summary['total_time_s']:.2f} s; no prediction: {pred['error']}")
    else:
        print(f"task time {summary['total_time_s']:.2f} s, predicted {pred['total_s']:.2f} s (each servo phase from "
              "the error it started with)")
    fe, gap = summary["final_error_um"], summary["placement_gap_error_um"]
    height = "" if gap is None else f"; its height when released {gap:+.3f} µm from the asked gap"
    print(f"placement error: x {fe['x']:+.3f} µm, y {fe['y']:+.3f} µm (lateral {fe['lateral']:.3f} µm){height}")
    if summary["message"]:
        print(summary["message"])
    print(f"results in {args.out}")
    return 0 if summary["status"] == "ok" else 1
