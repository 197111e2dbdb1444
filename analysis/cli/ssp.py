"""``microservo ssp export [SCENARIO] --out system.ssp`` and ``microservo ssp check [SCENARIO]``: the stage
as an SSP 1.0 system, and its cross-check in libcosim (docs/ssp.md)."""
from __future__ import annotations

import argparse

from microservo.analysis.cli import options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ssp", help="export the scenario's stage as an SSP system, or cross-check it in libcosim",
                       description="The stage as an SSP 1.0 system (System Structure and Parameterization): "
                                   "export it, or run the exported system in libcosim with a run's commands and "
                                   "compare it with microservo's own stepping.")
    s = p.add_subparsers(dest="ssp_command", metavar="ACTION")
    e = s.add_parser("export", help="write the SSP archive (SSD, the FMUs, the parameter set) and validate it "
                                    "against the SSP 1.0 schema")
    options.add_scenario(e)
    options.add_set(e)
    e.add_argument("--out", required=True, metavar="FILE.ssp", help="the archive to write (replaced if it exists)")
    e.set_defaults(func=handle_export)
    c = s.add_parser("check", help="run the exported system open-loop in libcosim with a microservo run's commands; "
                                   "exit 1 if the positions differ by more than one PID tick of motion")
    options.add_scenario(c)
    options.add_set(c)
    c.add_argument("--ssp", metavar="FILE.ssp", help="also keep the exported archive here")
    c.set_defaults(func=handle_check)
    p.set_defaults(func=lambda args: (p.print_help(), 0)[1])


def handle_export(args) -> int:
    import zipfile

    from microservo.cosim.ssp_system import scenario_system
    from microservo.errors import SetupError
    from microservo.fmus.ssp import schema

    sc = options.load_scenario(args)
    system = scenario_system(sc)
    try:
        path = system.write(args.out, stop_time=sc.run.duration_s)
    except OSError as exc:
        from microservo.errors import InputError
        raise InputError(f"--out {args.out}: {exc.strerror or exc}; allowed: a file path in a folder you can "
                         "write") from None
    with zipfile.ZipFile(path) as z:
        docs = {n: z.read(n) for n in z.namelist() if n.endswith((".ssd", ".ssv"))}
    print(path)
    try:
        found = {n: schema.problems(d, "ssd" if n.endswith(".ssd") else "ssv") for n, d in docs.items()}
    except SetupError as exc:
        print(f"not validated: {exc}")
        return 0
    for n, probs in found.items():
        print(f"{n}: {'valid SSP 1.0' if not probs else 'INVALID: ' + '; '.join(probs)}")
    print("[stage] table that runs it as the plant:")
    table = system.stage_table()
    print(f'  ssp = "{path.name}"')
    for key, value in table.items():
        if isinstance(value, dict):
            print(f"  {key} = {{ " + ", ".join(f'{a} = "{v}"' for a, v in value.items()) + " }")
        else:
            print(f'  {key} = "{value}"')
    return 0 if not any(found.values()) else 1


def handle_check(args) -> int:
    from microservo.analysis.ssp_check import cross_check
    from microservo.cosim.output.terminal import format_table

    sc = options.load_scenario(args)
    r = cross_check(sc, args.ssp)
    rows = [[o.name, f"{o.diff_si:.3g}", f"{o.diff_unit:.3g} {o.unit or '(SI)'}", f"{o.ticks:.3g}",
             "ok" if o.ticks <= r.tolerance_ticks else "DIFFERS"] for o in r.outputs]
    print(format_table(["output", "largest difference (m, rad)", "in the FMU's unit", "PID ticks of motion", ""],
                       rows))
    what = "one PID tick" if not sc.stage.fmu else "one tick (your FMU has no PID of microservo's: a stage sample)"
    print(f"{r.n_steps} steps of {r.step_ns} ns in libcosim; {what} = {r.tick_s:.6g} s at the run's fastest "
          f"motion {r.v_max:.6g} m/s = {r.v_max * r.tick_s:.3g} m; tolerance {r.tolerance_ticks:g} tick; "
          f"microservo's open-loop replay vs its closed-loop run: {r.replay_vs_run_m:.3g} m")
    return 0 if r.ok else 1
