"""``microservo report --out DIR [--repeats N] [--quick] [--sweep SWEEP_DIR] [--workers N] [--scheduler S]``: the control-design report.

Writes DIR/report.html (self-contained: figures embedded as base64 PNG, no external
reference, opens offline), DIR/report.json (every number of the report), the PNG
figures and the paper runs' own files under DIR/runs/. A progress bar goes to stderr.
Table 1's runs and Figure 6's stacks share ``--workers`` local processes (or ``--scheduler``), as in ``paper``
(default: the machine's cores; 1 runs everything in this process); report.json does not depend on it.
"""
from __future__ import annotations

import argparse
import contextlib
import sys

from microservo.analysis.cli import options
from microservo.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report", help="control-design report: one self-contained HTML file, PNG figures and report.json",
        description="Table 1 reproduced beside the paper, Figure 5, prediction vs co-simulation, pole maps, "
                    "margins, latency sensitivity (and where prediction and co-simulation part), the thermal-growth "
                    "comparison and depth from defocus (Figure 6; skipped with --quick).")
    options.add_out(p)
    p.add_argument("--repeats", type=int, default=5, help="seeded repeats per objective for Table 1 (default 5)")
    p.add_argument("--quick", action="store_true",
                   help="one seed, coarse pole map, 2-case sweep, 10 s thermal hold, no depth from defocus (for tests)")
    p.add_argument("--sweep", default=None, metavar="DIR",
                   help="add a section on the sweep in DIR (the --out of `microservo sweep`): its per-point table, "
                        "verdicts and heat map")
    options.add_pool(p, "Table 1's runs and Figure 6")
    p.set_defaults(func=handle)


def handle(args) -> int:
    from microservo.analysis.report import build_report
    from microservo.cosim.batch.executor import check_scheduler, default_workers, open_pool

    if args.sweep is not None:
        from microservo.cosim.batch.summary import summarize

        summarize(args.sweep)  # a folder without sweep results fails here, before the report's runs
    if args.repeats < 1:  # before the pool starts (build_report checks it too)
        raise InputError(f"--repeats {args.repeats!r}: must be a whole number >= 1")
    check_scheduler(args.scheduler, args.workers)
    options.check_out(args)
    workers = args.workers or default_workers()
    with options.output(args, "microservo report") as out, contextlib.ExitStack() as stack:
        pooled = args.scheduler is not None or workers > 1
        executor = stack.enter_context(open_pool(args.scheduler, args.workers or None)).executor if pooled else None
        report = build_report(out, repeats=args.repeats, quick=args.quick, progress=sys.stderr.isatty(),
                              sweep_dir=args.sweep, executor=executor)
    rows = report["table1"]["records"]
    print("objective  settle s (paper 0.1)  overshoot %  repeatability µm (paper)")
    for r in rows:
        print(f"{r['objective']:>9}  {r['settling_time_s']:>20.4f}  {r['overshoot_pct']:>11.2f}  "
              f"{r['repeatability_um']:.3f} ({r['paper']['repeatability_um']})".replace("nan", "n/a"))
    parted = [c["label"] for c in report["latency"]["sweep"] if c["parted"]]
    print(f"sweep cases where prediction and co-simulation part: {', '.join(parted) or 'none'}")
    if "sweep" in report:
        sw = report["sweep"]
        print(f"sweep {args.sweep}: " + ("every point passes" if sw["passed"] else
                                         f"point(s) {', '.join(map(str, sw['failed_points']))} fail"))
    print(f"report: {args.out}/report.html (and report.json, PNG figures)")
    return 0
