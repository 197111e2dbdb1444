"""``microservo design [SCENARIO.toml] --out DIR``: search the fastest robust Q per objective, confirm it by co-simulation.

The search runs on the linear model under the stated constraints (overshoot, disk margin, a
calibration-error box, an extra-delay range; :mod:`microservo.analysis.search`); the best
candidates and Table 1's Q are co-simulated with seeds through the sweep engine. Writes
DIR/designs.json (constraints, every searched Q, candidates predicted and co-simulated, the
confirmed design beside Table 1's), DIR/design_search.png (predicted and co-simulated steps side
by side), DIR/design_<objective>.toml (a scenario `microservo run` accepts, per objective with a
confirmed design) and DIR/confirmation/ (the sweep's results). Exit 0 when every objective has a
confirmed design, 1 otherwise.
"""
from __future__ import annotations

import argparse

from microservo.analysis.cli import options
from microservo.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "design", help="search the fastest robust Q per objective on the linear model; confirm by co-simulation",
        description="Find the Q (and optionally the deadband) that minimise the settling time at each objective "
                    "subject to an overshoot limit, a disk margin, stability over a calibration-error box and a "
                    "delay range; searched on the linear model, the best candidates and Table 1's Q co-simulated "
                    "with seeds (the sweep engine).")
    options.add_scenario(p, "omit for the defaults: the paper's rig")
    options.add_out(p)
    options.add_set(p)
    p.add_argument("--objectives", default=None, help="comma-separated objectives (default: 20X,100X,200X,500X)")
    p.add_argument("--max-overshoot", type=float, default=5.0, metavar="PCT", help="overshoot limit, %% (default 5)")
    p.add_argument("--min-disk-margin", type=float, default=0.5, metavar="ALPHA",
                   help="smallest per-axis symmetric disk margin (default 0.5)")
    p.add_argument("--scale-box", default="0.8:1.25", metavar="LO:HI",
                   help="uniform scale error of the controller's map the design must stay stable over (default 0.8:1.25)")
    p.add_argument("--rotation-deg", type=float, default=10.0, metavar="DEG",
                   help="rotation error of the map, +- this, it must stay stable over (default 10)")
    p.add_argument("--extra-delay-frames", default="0:0.5", metavar="LO:HI",
                   help="extra delay on top of the scenario's, in (fractional) frames (default 0:0.5)")
    p.add_argument("--q-range", default="1:10000:81", metavar="LO:HI:N", help="searched Q, N log-spaced (1/px^2)")
    p.add_argument("--top", type=int, default=3, help="candidates co-simulated per objective (default 3)")
    p.add_argument("--seeds", type=int, default=3, help="seeded co-simulations per candidate (default 3)")
    p.add_argument("--deadbands", default=None, metavar="PX,...",
                   help="also search the deadband: co-simulate each candidate at these deadbands (px)")
    options.add_pool(p, "the confirmation runs")
    p.set_defaults(func=handle)


def _pair(text: str, option: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(":"))
    except ValueError:
        raise InputError(f"{option} {text!r}: must be LO:HI (two numbers)") from None
    return a, b


def handle(args) -> int:
    import math

    import numpy as np

    from microservo.analysis import plots, search
    from microservo.analysis.cli.analyze import parse_floats, parse_q_range
    from microservo.analysis.design import design_from_scenario, design_matrices
    from microservo.analysis.prediction import closed_loop, step_response
    from microservo.cosim.batch.executor import check_scheduler
    from microservo.cosim.loop.master import run_scenario
    from microservo.cosim.metrics import feature_mean
    from microservo.cosim.output.files import write_json
    from microservo.cosim.output.terminal import format_table
    from microservo.cosim.paper_table import OBJECTIVES

    check_scheduler(args.scheduler, args.workers)
    options.check_out(args)
    scenario = options.load_scenario(args)
    own = scenario.optics.objective
    objectives = options.parse_objectives(args.objectives, OBJECTIVES if own in OBJECTIVES else [own],
                                          extra=() if own in OBJECTIVES else (own,))
    lo, hi, n = parse_q_range(args.q_range)
    c = search.Constraints(max_overshoot_pct=args.max_overshoot, min_disk_margin=args.min_disk_margin,
                           scale_box=_pair(args.scale_box, "--scale-box"), rotation_deg=args.rotation_deg,
                           extra_delay_frames=_pair(args.extra_delay_frames, "--extra-delay-frames"))
    deadbands = parse_floats(args.deadbands, "--deadbands") if args.deadbands else None
    with options.output(args, "microservo design") as out:
        record = search.design_search(scenario, objectives, out, c, np.geomspace(lo, hi, n), args.top, args.seeds,
                                      deadbands, args.workers, progress=True, scheduler=args.scheduler)
        record.update({"tool": "microservo design", "scenario_source": getattr(scenario, "source", None),
                       "seed": int(scenario.run.seed)})
        panels = {}
        for name, res in record["objectives"].items():
            base = design_from_scenario(scenario, name)
            curves = {}
            for label, p in (("found", res["chosen"]), ("Table 1", res["table1_cosim"])):
                if p is None:
                    continue
                d = base.replace(q=p["q"])
                pred = step_response(closed_loop(d), design_matrices(d).J, d.T_s, d.step_px, n_frames=15)
                run = run_scenario(scenario.replace(optics__objective=name, controller__q=float(p["q"]),
                                                    controller__deadband_px=float(p["deadband_px"])))
                v = run.step_vector_px / max(float(np.hypot(*run.step_vector_px)), 1e-12)
                disp = float(np.hypot(*run.step_vector_px)) + feature_mean(run.vision.error_px) @ v
                curves[f"{label}: Q = {p['q']:.4g}"] = {"predicted": (pred[0].tolist(), pred[1].tolist()),
                                                       "cosim": (run.vision.t_s[:16].tolist(), disp[:16].tolist())}
            panels[name] = curves
        plots.plot_design_search(panels, out / "design_search.png")
        record["figure"] = {"file": "design_search.png", "curves": panels}
        search.write_scenarios(scenario, record, out)
        write_json(out / "designs.json", record)
    rows = []
    for name, res in record["objectives"].items():
        ch, t1 = res["chosen"], res["table1_cosim"]

        def fig(p, key):
            return None if p is None else p[key]
        rows.append([name, fig(ch, "q"), fig(ch, "deadband_px"), None if ch is None else ch["predicted"]["settling_time_s"],
                     fig(ch, "settling_median_s"), fig(ch, "overshoot_max_pct"),
                     None if ch is None else ch["predicted"]["disk_margin"], search.table1_q(name),
                     res["table1"]["settling_time_s"], fig(t1, "settling_median_s"), fig(t1, "overshoot_max_pct"),
                     res["table1"]["disk_margin"]])
    print(format_table(["objective", "Q found", "deadband", "pred. settle s", "cosim median s", "cosim OS %",
                        "disk α", "Q Table 1", "T1 pred. s", "T1 cosim s", "T1 OS %", "T1 disk α"],
                       [[(round(v, 4) if isinstance(v, float) and math.isfinite(v) else v) for v in r] for r in rows]))
    missing = [name for name, res in record["objectives"].items() if res["chosen"] is None]
    for name in missing:
        print(f"warning: {name}: no candidate met the constraints in co-simulation")
    print(f"results in {args.out}")
    return 1 if missing else 0
