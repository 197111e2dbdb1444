"""``microservo analyze [SCENARIO.toml] [--objectives 20X,100X,...] --out DIR``.

The python-control prediction of a design at each objective: DIR/analysis.json (per
objective: poles, stable, damping, settling_time_s, overshoot_pct, gain_margin_db,
phase_margin_deg, max_stable_latency_frames, ...), DIR/pole_map.png (closed-loop poles
as Q sweeps ``--q-range``, unit circle drawn), DIR/step_response.png (predicted steps of
the objectives) and a table on stdout. Exit 0 when every design is stable, 1 when one
is not (it is flagged in the table and the JSON), 2 on a user error.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from microservo.errors import InputError, ScenarioError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "analyze", help="predict stability, margins and step response of the design (python-control)",
        description="Linear analysis of the discretized visual-servo loop (eq. 15 closed by eq. 17) at each "
                    "objective: closed-loop poles, damping, settling time, overshoot, gain/phase margins, "
                    "largest stable latency; a pole map as Q varies and the predicted step responses.")
    p.add_argument("scenario", nargs="?", help="scenario TOML file (omit for the defaults)")
    p.add_argument("--objectives", default=None,
                   help="comma-separated objectives (default: 20X,100X,200X,500X)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, e.g. --set controller.latency_frames=1 (repeatable)")
    p.add_argument("--q-range", default="0.01:1000:41", metavar="LO:HI:N",
                   help="Q values of the pole map, N log-spaced from LO to HI (1/px^2); default 0.01:1000:41")
    p.add_argument("--sweep", action="store_true",
                   help="also tabulate every objective x Q x l of --sweep-q-factors and --sweep-l into DIR/sweep.json")
    p.add_argument("--sweep-q-factors", default="0.1,0.3,1,3,10", metavar="F,...",
                   help="Q values of the sweep as factors of each objective's Q (default 0.1,0.3,1,3,10)")
    p.add_argument("--sweep-l", default=None, metavar="L,...",
                   help="l values of the sweep (scenario units; default: the scenario's l times 0.1, 1, 10)")
    p.add_argument("--ideal-stage", action="store_true",
                   help="model the stage as the ideal integrator T/(z-1) of eq. 15 instead of its PID loop")
    p.set_defaults(func=handle)


def _objectives(text: str | None) -> list[str]:
    from microservo.analysis.design import OBJECTIVES, objective_names

    if text is None:
        return list(OBJECTIVES)
    names = [s.strip() for s in text.split(",") if s.strip()]
    known = objective_names()
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise InputError(f"--objectives {text!r}: unknown objective(s) {', '.join(bad) or '(none given)'}; "
                        f"known: {', '.join(known)}")
    return names


def _q_range(text: str) -> np.ndarray:
    try:
        lo, hi, n = text.split(":")
        lo, hi, n = float(lo), float(hi), int(n)
        if not (0 < lo < hi and np.isfinite(hi) and n >= 2):
            raise ValueError
    except ValueError:
        raise InputError(f"--q-range {text!r}: must be LO:HI:N with 0 < LO < HI (1/px^2) and N >= 2 points") from None
    return np.logspace(np.log10(lo), np.log10(hi), n)


def _floats(text: str, option: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
        if not vals or not all(np.isfinite(v) and v > 0 for v in vals):
            raise ValueError
    except ValueError:
        raise InputError(f"{option} {text!r}: must be a comma-separated list of numbers > 0") from None
    return vals


SWEEP_KEYS = ("objective", "q_per_px2", "l", "latency_frames", "spectral_radius", "stable", "settling_time_s",
              "overshoot_pct", "gain_margin_db", "phase_margin_deg", "max_stable_latency_frames")


def sweep_table(scenario, objectives, q_factors, l_values, out_dir, stage_dynamics: bool = True) -> list[dict]:
    """Figures of every objective x (Q factor x Table-1/scenario Q) x l; writes DIR/sweep.json."""
    from microservo.analysis import design as dz
    from microservo.cosim.output.files import write_json

    rows = []
    stage = None
    for name in objectives:
        base = dz.design_from_scenario(scenario, name, stage_dynamics)
        stage = dz.stage_for(base) if stage is None else stage
        q0 = np.asarray(dz.design_matrices(base).Q)
        q_values = [f * (q0[0, 0] if np.allclose(q0, q0[0, 0] * np.eye(len(q0))) else q0) for f in q_factors]
        for row in dz.sweep(base, [name], q_values, l_values, stage):
            rows.append({k: row[k] for k in SWEEP_KEYS})
    write_json(Path(out_dir) / "sweep.json", {"tool": "microservo analyze --sweep", "seed": int(scenario.run.seed),
                                              "q_factors": list(q_factors), "l_values": list(l_values),
                                              "rows": rows})
    return rows


def analyze(scenario, objectives, out_dir, q_values, stage_dynamics: bool = True) -> dict:
    """Compute the figures of ``scenario``'s design at each objective and write DIR's files.

    Returns the analysis dict written to DIR/analysis.json.
    """
    from microservo.analysis import design as dz
    from microservo.cosim.output.files import write_json

    designs = {name: dz.design_from_scenario(scenario, name, stage_dynamics) for name in objectives}
    stage = dz.stage_for(next(iter(designs.values())))
    results, loci, steps = {}, {}, {}
    for name, d in designs.items():
        results[name] = dz.figures(d, stage)
        loci[name] = (q_values, dz.pole_locus(d, name, q_values, stage))
        sys = dz.closed_loop(d, stage)
        if results[name]["stable"]:
            steps[name] = dz.step_response(sys, dz.design_matrices(d).J, d.T_s, d.step_px, n_frames=15)
        results[name]["preflight_problems"] = dz.problems_of(results[name])
    first = next(iter(designs.values()))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = {
        "tool": "microservo analyze",
        "scenario_source": getattr(scenario, "source", None),
        "seed": int(scenario.run.seed),
        "T_s": first.T_s,
        "stage_model": results[next(iter(results))]["stage_model"],
        "settling_band": dz.SETTLING_BAND,
        "step_px": first.step_px,
        "preflight_thresholds": {"min_gain_margin_db": dz.MIN_GAIN_MARGIN_DB,
                                 "min_phase_margin_deg": dz.MIN_PHASE_MARGIN_DEG},
        "objectives": results,
        "pole_map": {"q_values_per_px2": list(map(float, q_values)),
                     "poles": {k: [[[float(z.real), float(z.imag)] for z in row] for row in v[1]]
                               for k, v in loci.items()}},
    }
    write_json(out / "analysis.json", data)
    dz.plot_pole_map(loci, out / "pole_map.png",
                     title=f"Closed-loop poles as Q varies (l = {first.l} ({first.l_space}), "
                           f"latency {first.latency_frames})")
    dz.plot_steps(steps, out / "step_response.png", first.step_px)
    return data


def handle(args) -> int:
    from microservo.analysis import design as dz
    from microservo.cosim import scenario as scenario_mod
    from microservo.cosim.output.files import prepare_out_dir

    prepare_out_dir(args.out)
    objectives = _objectives(args.objectives)
    q_values = _q_range(args.q_range)
    try:
        scenario = scenario_mod.load(args.scenario, args.overrides)
    except ScenarioError as exc:
        raise InputError(str(exc)) from None
    q_factors = _floats(args.sweep_q_factors, "--sweep-q-factors")
    l_values = (_floats(args.sweep_l, "--sweep-l") if args.sweep_l is not None
                else [float(scenario.controller.l) * f for f in (0.1, 1.0, 10.0)]
                if np.ndim(scenario.controller.l) == 0 else [scenario.controller.l])
    try:
        data = analyze(scenario, objectives, args.out, q_values, stage_dynamics=not args.ideal_stage)
        sweep_rows = (sweep_table(scenario, objectives, q_factors, l_values, args.out, not args.ideal_stage)
                      if args.sweep else None)
    except (InputError, InputError, InputError, InputError) as exc:
        raise InputError(str(exc)) from None
    rows = list(data["objectives"].values())
    print(f"stage model: {data['stage_model']}; T = {data['T_s']:.5f} s; step {data['step_px']:g} px")
    print(dz.format_table(rows))
    unstable = [r["objective"] for r in rows if not r["stable"]]
    for r in rows:
        for problem in r["preflight_problems"]:
            print(f"warning: {problem}")
    if sweep_rows is not None:
        print(f"\nsweep (Q factors {args.sweep_q_factors} of each objective's Q, l in {l_values}):")
        print(dz.format_table(sweep_rows))
    print(f"results in {args.out}")
    return 1 if unstable else 0
