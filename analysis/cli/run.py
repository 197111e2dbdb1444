"""``microservo run SCENARIO.toml --out DIR``: one co-simulation run, its files and a short table."""
from __future__ import annotations

import argparse
import sys
import time

from microservo.errors import InputError, ScenarioError

#: Set by the console script (microservo.analysis.cli): a callable(scenario) -> list of problems
#: that refuses an unstable design before anything runs. cosim cannot import analysis.
PREFLIGHT = None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run one scenario (co-simulation) and write its results",
                       description="Run one scenario: the StageServo FMU, the camera, the SSD tracker and the "
                                   "eq. 17 controller stepped together. Writes DIR/summary.json, vision.csv, "
                                   "stage.csv, scenario.toml and step_response.png.")
    p.add_argument("scenario", nargs="?", help="scenario TOML file (omit for the defaults: the paper's 100X step)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, e.g. --set controller.latency_frames=1 (repeatable)")
    p.add_argument("--allow-unstable", action="store_true", help="run a design that the linear analysis predicts unstable")
    p.set_defaults(func=handle)


def load_scenario(path, overrides):
    from microservo.cosim import scenario as scenario_mod

    try:
        return scenario_mod.load(path, overrides)
    except ScenarioError as exc:
        raise InputError(str(exc)) from None


def execute(scenario, out_dir, allow_unstable: bool = False, progress: bool = True) -> dict:
    """Run one scenario and write its files; returns the summary."""
    from microservo.cosim.loop.master import run_scenario
    from microservo.cosim.output.run import summarize, write_run

    if PREFLIGHT is not None:
        problems = PREFLIGHT(scenario)
        if problems and not allow_unstable:
            raise InputError("the design is predicted unstable, refusing to run (use --allow-unstable to run it anyway):\n  "
                            + "\n  ".join(problems))
    start = time.perf_counter()
    run = run_scenario(scenario, progress=progress)
    summary = summarize(run, wall_time_s=time.perf_counter() - start)
    if scenario.thermal.dT_K > 0 and scenario.thermal.compare_encoder_only:
        from pathlib import Path

        from microservo.cosim.loop.thermal import plot_thermal, thermal_summary

        summary["thermal"] = thermal_summary(run, summary["object_pixel_um"])
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        plot_thermal(run, summary["thermal"], summary["object_pixel_um"], Path(out_dir) / "thermal.png")
    write_run(run, out_dir, summary)
    return summary


def handle(args) -> int:
    from microservo.cosim.output.files import prepare_out_dir
    from microservo.cosim.output.terminal import format_table

    scenario = load_scenario(args.scenario, args.overrides)
    prepare_out_dir(args.out)
    summary = execute(scenario, args.out, allow_unstable=args.allow_unstable, progress=sys.stderr.isatty())
    rows = [["status", summary["status"]], ["objective", summary["objective"]],
            ["step", f"{summary['step_px']:.1f} px = {summary['step_um']:.2f} µm"],
            ["settling time (s)", summary["settling_time_s"]], ["rise time (s)", summary["rise_time_s"]],
            ["overshoot (%)", summary["overshoot_pct"]], ["steady-state error (µm)", summary["steady_state_error_um"]],
            ["final error (px)", summary["final_error_px"]], ["real-time factor (frame loop)", summary.get("real_time_factor")]]
    if summary.get("focus"):
        fo = summary["focus"]
        rows += [["focus: settling time (s)", fo["settling_time_s"]],
                 ["focus: overshoot (µm)", fo["overshoot_um"]],
                 ["focus: final |dz| (µm)", fo["final_abs_dz_um"]],
                 ["focus: band (µm)", fo["band_um"]]]
    if "thermal" in summary:
        th = summary["thermal"]
        rows += [["thermal: encoder-only drift (µm)", th["encoder_only_drift_um"]],
                 ["thermal: expected alpha L dT (µm)", th["expected_drift_um"]],
                 ["thermal: servo max error (px)", th["visual_servo_max_error_px"]],
                 ["thermal: held within deadband (+ tracking margin)", th["held_within_deadband"]]]
    print(format_table(["metric", "value"], rows))
    if summary["message"]:
        print(summary["message"])
    print(f"results in {args.out}")
    return 0 if summary["status"] == "ok" else 1
