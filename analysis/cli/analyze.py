"""``microservo analyze [SCENARIO.toml] [--objectives 20X,100X,...] --out DIR``: the python-control prediction.

Writes DIR/analysis.json (per objective: poles, stable, damping, settling_time_s,
overshoot_pct, gain_margin_db, phase_margin_deg, max_stable_latency_frames, ...),
DIR/pole_map.png (closed-loop poles as Q sweeps ``--q-range``, unit circle drawn),
DIR/step_response.png (predicted steps), with an identified stage model DIR/stage_fit.png
(measured vs simulated validation response per axis), DIR/robust.json (per objective the disk
margins and the robust margins: the largest rotation error, the scale range and the extra delay
the design tolerates, each flip's verdict; the capture verdict; what the scenario's run ends as and its
settling, the median and range over seeded draws of the tracker's noise measured on the scenario's frames),
and the tables on stdout. Exit 0 when
every design is stable, 1 when one is not (flagged in the table and the JSON).
"""
from __future__ import annotations

import argparse
import math

from microservo.analysis.cli import options
from microservo.errors import InputError

#: ``--stage-model`` choices (``microservo.analysis.design_stage.STAGE_MODELS``, not imported: the CLI loads the
#: library lazily).
STAGE_MODELS = ("auto", "physical", "identified")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "analyze", help="predict stability, margins and step response of the design (python-control)",
        description="Linear analysis of the discretized visual-servo loop (eq. 15 closed by eq. 17) at each "
                    "objective: closed-loop poles, damping, settling time, overshoot, gain/phase margins, "
                    "largest stable latency; a pole map as Q varies and the predicted step responses.")
    options.add_scenario(p, "omit for the defaults")
    p.add_argument("--objectives", default=None,
                   help="comma-separated objectives (default: 20X,100X,200X,500X; a custom objective: itself)")
    options.add_out(p)
    options.add_set(p)
    p.add_argument("--q-range", default="0.01:1000:41", metavar="LO:HI:N",
                   help="Q values of the pole map, N log-spaced from LO to HI (1/px^2); default 0.01:1000:41")
    p.add_argument("--sweep", action="store_true",
                   help="also tabulate every objective x Q x l of --sweep-q-factors and --sweep-l into DIR/sweep.json")
    p.add_argument("--sweep-q-factors", default="0.1,0.3,1,3,10", metavar="F,...",
                   help="Q values of the sweep as factors of each objective's Q (default 0.1,0.3,1,3,10)")
    p.add_argument("--sweep-l", default=None, metavar="L,...",
                   help="l values of the sweep (scenario units; default: the scenario's l times 0.1, 1, 10)")
    p.add_argument("--ideal-stage", action="store_true",
                   help="model the stage as the ideal integrator T/(z-1) of eq. 15 instead of its closed loop")
    p.add_argument("--stage-model", default="auto", choices=STAGE_MODELS,
                   help="the stage's closed loop: 'physical' (the built-in StageServo's PID loop from its "
                        "parameters), 'identified' (fitted to the stage's own response at the vision period), "
                        "'auto' (default: physical for the built-in stage, identified for your own FMU)")
    p.set_defaults(func=handle)


#: The pole map's Q range and points at most (the scenario's Q bounds, and a map a figure can show).
Q_RANGE = (1e-9, 1e9)
MAX_Q_POINTS = 1000


def parse_q_range(text: str) -> tuple[float, float, int]:
    """``LO:HI:N`` -> (lo, hi, n), 0 < lo < hi finite, n >= 2."""
    try:
        lo, hi, n = text.split(":")
        lo, hi, n = float(lo), float(hi), int(n)
        if not (Q_RANGE[0] <= lo < hi <= Q_RANGE[1] and 2 <= n <= MAX_Q_POINTS):
            raise ValueError
    except ValueError:
        raise InputError(f"--q-range {text!r}: must be LO:HI:N with {Q_RANGE[0]:g} <= LO < HI <= {Q_RANGE[1]:g} "
                         f"(1/px^2) and 2 <= N <= {MAX_Q_POINTS} points") from None
    return lo, hi, n


def parse_floats(text: str, option: str) -> list[float]:
    """``"0.1,1,10"`` -> [0.1, 1.0, 10.0], every value finite and > 0."""
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
        if not vals or not all(math.isfinite(v) and v > 0 for v in vals):
            raise ValueError
    except ValueError:
        raise InputError(f"{option} {text!r}: must be a comma-separated list of numbers > 0") from None
    return vals


def handle(args) -> int:
    import numpy as np

    from microservo.analysis import plots, robust, tables
    from microservo.analysis.analyze import analyze
    from microservo.analysis.design_sweep import sweep_table
    from microservo.analysis.prediction import SETTLING_BAND
    from microservo.cosim.output.files import write_json
    from microservo.cosim.output.terminal import format_table
    from microservo.cosim.paper_table import OBJECTIVES

    options.check_out(args)
    scenario = options.load_scenario(args)
    if scenario.task:
        return analyze_task(scenario, args)
    own = scenario.optics.objective
    # a custom objective is analysed as itself; a catalog one at the paper's four by default
    objectives = options.parse_objectives(args.objectives, OBJECTIVES if own in OBJECTIVES else [own],
                                          extra=() if own in OBJECTIVES else (own,))
    lo, hi, n = parse_q_range(args.q_range)
    q_values = np.logspace(np.log10(lo), np.log10(hi), n)
    q_factors = parse_floats(args.sweep_q_factors, "--sweep-q-factors")
    l0 = scenario.controller.l
    l_values = (parse_floats(args.sweep_l, "--sweep-l") if args.sweep_l is not None
                else [float(l0) * f for f in (0.1, 1.0, 10.0)] if np.ndim(l0) == 0 else [l0])
    stage_dynamics = not args.ideal_stage
    with options.output(args, "microservo analyze") as out:
        result = analyze(scenario, objectives, q_values, stage_dynamics=stage_dynamics, stage_model=args.stage_model)
        data, first = result.data, result.first
        write_json(out / "analysis.json", data)
        if result.stage is not None and result.stage.identification is not None:
            plots.plot_stage_fit(result.stage.identification, out / "stage_fit.png")
        plots.plot_pole_map(result.loci, out / "pole_map.png",
                            title=f"Closed-loop poles as Q varies (l = {first.l} ({first.l_space}), "
                                  f"latency {first.latency_frames})")
        plots.plot_steps(result.steps, out / "step_response.png", first.step_px, SETTLING_BAND)
        rob = robust.robustness(scenario, objectives, stage_dynamics, args.stage_model)
        write_json(out / "robust.json", {"tool": "microservo analyze", "scenario_source": data["scenario_source"],
                                         "objectives": rob})
        sweep_rows = None
        if args.sweep:
            sweep_rows = sweep_table(scenario, objectives, q_factors, l_values, stage_dynamics, args.stage_model)
            write_json(out / "sweep.json", {"tool": "microservo analyze --sweep", "seed": int(scenario.run.seed),
                                            "q_factors": list(q_factors), "l_values": list(l_values),
                                            "rows": sweep_rows})
    rows = list(data["objectives"].values())
    print(f"stage model: {data['stage_model']}; T = {data['T_s']:.5f} s; step {data['step_px']:g} px")
    for axis, a in data["stage"].get("axes", {}).items():
        if "nrmse" in a:
            o, v = a["orders"], a["nrmse"]["validation"]
            print(f"  {axis}: orders na={o['na']} nb={o['nb']} nk={o['nk']}, validation NRMSE "
                  f"{v['increment']:.4f} (increment) {v['position']:.5f} (position), velocity gain "
                  f"{a['velocity_gain']:.5f}")
    print(tables.format_table(rows))
    for r in rows:
        for problem in r["preflight_problems"]:
            print(f"warning: {problem}")
    print("\nrobust margins (stability; the design's map error and rig delay included) and capture (the "
          "tracker keeps the features):")
    print(format_table(robust.MARGIN_HEADERS, robust.margin_rows(rob)))
    for name, e in rob.items():
        sentence = robust.capture_sentence(e["capture"], name)
        if sentence:
            print(f"{'warning' if e['capture']['verdict'] == 'lost' else 'note'}: {sentence}")
    if sweep_rows is not None:
        print(f"\nsweep (Q factors {args.sweep_q_factors} of each objective's Q, l in {l_values}):")
        print(tables.format_table(sweep_rows))
    print(f"results in {args.out}")
    return 1 if any(not r["stable"] for r in rows) else 0


def analyze_task(scenario, args) -> int:
    """``analyze`` of a task scenario: each servo phase at its objective and the task's predicted time
    (:mod:`microservo.analysis.task_prediction`), in DIR/task_analysis.json and a table."""
    from microservo.analysis.task_prediction import predict_task
    from microservo.cosim.output.files import write_json
    from microservo.cosim.output.terminal import format_table

    with options.output(args, "microservo analyze") as out:
        pred = predict_task(scenario)
        write_json(out / "task_analysis.json", {"tool": "microservo analyze", "seed": int(scenario.run.seed), **pred})
    print(format_table(["phase", "kind", "objective", "predicted s"],
                       [[p["name"], p["kind"], p["objective"], p["predicted_s"]] for p in pred["phases"]]))
    print("\nservo phases (python-control at each phase's objective; the positioner as the stage):")
    print(format_table(["phase", "objective", "positioner", "step px", "stable", "PM deg", "GM dB", "predicted s"],
                       [[s["name"], s["objective"], s["positioner"], round(s["step_px"], 1), s["stable"],
                         s["phase_margin_deg"], s["gain_margin_db"], s["predicted_s"]] for s in pred["servo"]]))
    print(f"predicted task time: {pred['total_s']:.2f} s" + ("" if pred["complete"] else
                                                            " (a servo phase is not predicted to end within its timeout)"))
    print(f"results in {args.out}")
    return 0 if pred["complete"] and all(s["stable"] for s in pred["servo"]) else 1
