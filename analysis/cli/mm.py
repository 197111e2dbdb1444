"""``microservo mm-core`` and ``microservo servo-mm``: the co-simulated microscope as a Micro-Manager core.

``mm-core [SCENARIO.toml]`` opens a simulated core for an interactive Python session
(``core`` bound), or with ``--print`` (or when stdin is not a terminal) prints how to get
one in Python. ``servo-mm [SCENARIO.toml] --out DIR`` runs the scenario's step through
the core with the Micro-Manager visual servo, on the controller's map as ``microservo run``
(``controller.jacobian``), and writes what ``microservo run`` writes, plus commands.csv.
Both need the extra ``microservo[mm]`` and say so without it.
"""
from __future__ import annotations

import argparse
import sys

from microservo.analysis.cli import options
from microservo.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mm-core", help="the co-simulated microscope as a Micro-Manager core (interactive)",
                       description="Open the scenario's co-simulated microscope as a pymmcore-plus core (camera, XY "
                                   "stage and focus drive of the stage FMU) in an interactive Python session with "
                                   "`core` bound, or print how to get one in Python. Needs microservo[mm].")
    options.add_scenario(p, "omit for the defaults: the paper's 100X microscope")
    options.add_set(p)
    p.add_argument("--print", dest="print_only", action="store_true",
                   help="print how to get the core in Python instead of opening a session (also when stdin is "
                        "not a terminal)")
    p.add_argument("--interactive", action="store_true",
                   help="open the session even when stdin is not a terminal (commands read from stdin)")
    p.add_argument("--shutter", action="store_true", help="load a simulated shutter and keep auto-shutter on")
    p.add_argument("--log-file", metavar="PATH", help="let pymmcore-plus and the core log to PATH (default: no log)")
    p.set_defaults(func=handle_core)

    s = sub.add_parser("servo-mm", help="run a scenario through a simulated Micro-Manager core",
                       description="Run the scenario's step (default the paper's 50 px step at 100X) with the visual "
                                   "servo on a simulated Micro-Manager core: frames by snapImage/getImage, commands "
                                   "as relative XY moves through the safety layer, on the controller's map "
                                   "(controller.jacobian: 'model', or 'calibrated' with the calibration.json of "
                                   "`microservo calibrate --mm` for a turned or mirrored camera). Writes what "
                                   "`microservo run` writes (summary.json with a 'micromanager' block, vision.csv, "
                                   "stage.csv, scenario.toml, step_response.png) and commands.csv. Exit 1 if it had "
                                   "to stop. "
                                   "Needs microservo[mm].")
    options.add_scenario(s)
    options.add_out(s)
    options.add_set(s)
    s.add_argument("--travel-um", metavar="XMIN,XMAX,YMIN,YMAX",
                   help="travel limits of the XY stage, absolute µm: a move beyond them is refused (with a "
                        "negative first value write --travel-um=-500,500,-500,500)")
    s.add_argument("--max-step-um", type=float, metavar="S", help="longest XY move per frame, µm: a longer one is refused")
    s.add_argument("--dry-run", action="store_true", help="log the moves the servo would send, send none")
    s.add_argument("--allow-unstable", action="store_true",
                   help="run a design that the linear analysis predicts unstable")
    s.set_defaults(func=handle_servo)


def instructions(scenario_path: str | None, overrides) -> str:
    """How to get the simulated core in Python."""
    load = f"scenario.load({scenario_path!r}, {list(overrides)!r})" if (scenario_path or overrides) else "None"
    return "\n".join([
        "# the co-simulated microscope as a Micro-Manager core (pymmcore-plus UniMMCore):",
        "import useq",
        "from microservo.cosim import scenario",
        "from microservo.cosim.mm.core import sim_core",
        f"with sim_core({load}) as core:",
        "    core.setXYPosition(10.0, 5.0)          # µm, moved by the stage FMU; returns settled",
        "    core.snapImage(); image = core.getImage()",
        "    core.getPixelSizeUm(), core.getPixelSizeAffine()",
        "    # an MDA, written as OME-TIFF (absolute z: a relative z plan is relative to the position's z, or 0):",
        "    # core.mda.run(useq.MDASequence(z_plan=useq.ZAbsolutePositions(absolute=[-4, 0, 4])), output='z.ome.tiff')",
        "# or core = make_core(...) and close_core(core) when done (microservo.cosim.mm.core)",
    ])


def handle_core(args) -> int:
    from microservo.cosim.mm.extra import load

    load("microservo mm-core")
    text = instructions(args.scenario, args.overrides)
    if args.print_only or not (args.interactive or sys.stdin.isatty()):
        print(text)
        return 0
    import code

    import numpy as np

    from microservo.cosim.mm.core import close_core, make_core

    _, _, useq = load("microservo mm-core")
    scenario = options.load_scenario(args)
    core = make_core(scenario, shutter=args.shutter, log_file=args.log_file)
    banner = (f"microservo mm-core: `core` is a simulated Micro-Manager core ({core.getImageWidth()}x"
              f"{core.getImageHeight()} px, {core.getPixelSizeUm():.4g} µm/px); `useq`, `np` and `scenario` are "
              "bound. Ctrl-D ends the session and closes the core.")
    try:
        code.interact(banner=banner, local={"core": core, "useq": useq, "np": np, "scenario": scenario},
                      exitmsg="microservo mm-core: core closed")
    finally:
        close_core(core)
    return 0


def parse_travel(text: str | None):
    """``"XMIN,XMAX,YMIN,YMAX"`` (µm) -> ``((xmin, xmax), (ymin, ymax))``, or None."""
    if text is None:
        return None
    try:
        v = [float(t) for t in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 4 or not (v[0] < v[1] and v[2] < v[3]):
        raise InputError(f"--travel-um {text!r}: must be XMIN,XMAX,YMIN,YMAX in µm with XMIN < XMAX and YMIN < YMAX")
    return (v[0], v[1]), (v[2], v[3])


def handle_servo(args) -> int:
    from microservo.analysis.cli.run import summary_rows
    from microservo.analysis.preflight import run_preflight
    from microservo.cosim.mm.extra import load
    from microservo.cosim.output.terminal import format_table

    load("microservo servo-mm")
    from microservo.cosim.mm.experiments import run_servo_mm
    from microservo.cosim.mm.safety import SafetyLimits

    travel = parse_travel(args.travel_um)
    if args.max_step_um is not None and not args.max_step_um > 0:
        raise InputError(f"--max-step-um {args.max_step_um!r}: must be a length > 0 µm")
    scenario = options.load_scenario(args)
    options.check_out(args)
    problems = run_preflight(scenario)
    if problems and not args.allow_unstable:
        raise InputError("the design is predicted unstable, refusing to run (use --allow-unstable to run it "
                         "anyway):\n  " + "\n  ".join(problems))
    limits = SafetyLimits(travel_x_um=travel and travel[0], travel_y_um=travel and travel[1],
                          max_step_um=args.max_step_um, diverge_px=scenario.controller.diverge_px,
                          dry_run=args.dry_run)
    with options.output(args, "microservo servo-mm") as out:
        summary = run_servo_mm(scenario, out, limits=limits, progress=sys.stderr.isatty()).summary
    mm = summary["micromanager"]
    lat = mm["latency"]
    rows = summary_rows(summary) + [
        ["core", mm["core"]], ["frame interval median / max (periods)",
                               "-" if lat["median_frames"] is None else
                               f"{lat['median_frames']:.2f} / {lat['max_frames']:.2f}"],
        ["late frames", lat["late_frames"]],
        ["moves sent / logged", f"{mm['commands_sent']} / {mm['commands_logged']}"]]
    print(format_table(["metric", "value"], rows))
    if summary["message"]:
        print(summary["message"])
    print(f"results in {args.out}")
    return 0 if summary["status"] == "ok" else 1
