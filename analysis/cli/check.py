"""``microservo check [SCENARIO ... | DIR] [--baseline FILE] [--update] [--junit F] [--json F] [--summary F]``.

Runs the scenarios against a baseline (by default the committed one: the paper's four objectives and a
20 s thermal hold; with scenario files or a folder of them, the user's own), prints scenario, check,
baseline, measured, tolerance, ok; exit 0 when all hold, 1 naming each regressed metric or tube, 2 on a
user error (an unknown scenario, a missing or garbled baseline or curve file, a built-in scenario the
baseline was written for with other settings). ``--update`` runs the scenarios and writes the baseline
and its reference curves atomically, keeping its tolerances.
"""
from __future__ import annotations

import argparse
import math
import sys

from microservo.analysis.cli import options
from microservo.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check", help="regression check of settling time and the step response against a baseline",
        description="Run scenarios and compare their settling time, overshoot and steady-state error (thermal: the "
                    "servo's max error and the encoder-only drift) and their step response's curve (a tube) with a "
                    "baseline file. With no SCENARIO, the baseline's own (the committed baseline: the built-in "
                    "scenarios).")
    p.add_argument("scenarios_given", nargs="*", metavar="SCENARIO",
                   help="scenario files, folders of them (their *.toml), or built-in scenario names")
    p.add_argument("--baseline", default=None, metavar="FILE",
                   help="baseline TOML (default: the committed analysis/data/baseline.toml); its reference curves "
                        "are in FILE's folder, <stem>.curves/")
    p.add_argument("--tolerance-s", type=float, default=None, metavar="SECONDS",
                   help="settling-time tolerance, replacing the baseline's (default: the file's, one frame)")
    p.add_argument("--scenarios", default=None, metavar="NAME,...",
                   help="check only these of the baseline's scenarios; with --update: the built-in scenarios to "
                        "write (default: the baseline's)")
    p.add_argument("--signals", default=None, metavar="NAME,...",
                   help="with --update: the recorded signals to keep reference curves of and tube (default: "
                        "error_norm_px; 'none': metrics only; see docs/regression_checks.md for the list)")
    p.add_argument("--update", action="store_true", help="run the scenarios and write (or refresh) the baseline")
    p.add_argument("--junit", default=None, metavar="FILE", help="also write the results as JUnit XML")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the results as JSON")
    p.add_argument("--summary", default=None, metavar="FILE", help="also write a Markdown summary (a CI job summary)")
    p.add_argument("--out", default=None, metavar="DIR", help="keep each run's files (CSV, plots) in DIR/<scenario>")
    options.add_pool(p, "the scenarios")
    p.set_defaults(func=handle)


def _check_args(args) -> None:
    from microservo.cosim.batch.executor import check_scheduler

    check_scheduler(args.scheduler, args.workers)
    if args.tolerance_s is not None and not (args.tolerance_s > 0 and math.isfinite(args.tolerance_s)):
        raise InputError(f"--tolerance-s {args.tolerance_s!r}: must be a finite number of seconds > 0")
    if args.update and (args.junit or args.json or args.summary):
        raise InputError("--junit, --json and --summary report a check; --update writes a baseline (run check "
                         "again after it)")
    if args.signals is not None and not args.update:
        raise InputError("--signals chooses what --update records; a check tubes the baseline's signals")


def handle(args) -> int:
    from microservo.analysis import check as ck
    from microservo.analysis import check_report

    _check_args(args)
    if args.update:
        return _update(args)
    sources = ck.discover(args.scenarios_given) if args.scenarios_given else None
    names = None
    if args.scenarios is not None:
        if sources:
            raise InputError("give the scenarios either as SCENARIO arguments or with --scenarios, not both")
        base = ck.load_baseline(args.baseline or ck.default_baseline_path())
        names = ck.parse_names(args.scenarios, base.scenarios)
    res = ck.run_check(args.baseline, names, args.tolerance_s, progress=sys.stderr.isatty(), sources=sources,
                       workers=args.workers, out_dir=args.out, scheduler=args.scheduler)
    for note in res.notes:
        print(f"note: {note}")
    print(ck.format_rows(res.rows))
    bad = res.failures
    for line in bad:
        print(f"REGRESSION {line}")
    print(f"{len(res.rows) - len(bad)}/{len(res.rows)} checks within tolerance")
    for flag, write in ((args.junit, check_report.write_junit), (args.json, check_report.write_json),
                        (args.summary, check_report.write_summary)):
        if flag:
            print(f"wrote {write(flag, res)}")
    return 1 if bad else 0


def _update(args) -> int:
    from microservo.analysis import check as ck
    from microservo.cosim.output.terminal import format_table

    path = args.baseline or ck.default_baseline_path()
    old = None
    try:
        old = ck.load_baseline(path)
    except InputError:
        pass  # a missing or unreadable file is rewritten with the default tolerances
    if args.scenarios_given:
        sources = ck.discover(args.scenarios_given)
    elif args.scenarios is not None:
        sources = [ck.builtin_source(n) for n in ck.parse_names(args.scenarios)]
    elif old:
        sources = [ck.source_of(old, n) for n in old.scenarios]
    else:
        sources = [ck.builtin_source(n) for n in ck.DEFAULT_CHECK_SCENARIOS]
    signals = ck.parse_signals(args.signals)
    if signals is None:
        signals = {s.name: (old.scenarios[s.name]["signals"] if old and s.name in old.scenarios
                            and old.scenarios[s.name]["signals"] else list(ck.signals_mod.DEFAULT_SIGNALS))
                   for s in sources}
    tolerances = dict(old.tolerances) if old else {}
    reasons = dict(old.reasons) if old else {}
    if args.tolerance_s is not None:
        tolerances["settling_time_s"] = args.tolerance_s
        reasons["settling_time_s"] = "set with --tolerance-s"
    meas = ck.measure_all(sources, progress=sys.stderr.isatty(), out_dir=args.out, signals=signals,
                          workers=args.workers, scheduler=args.scheduler)
    ck.write_baseline(path, meas, tolerances, reasons, old=old)
    print(format_table(["scenario", "metric", "value"],
                       [[n, k, v] for n, m in meas.items() for k, v in m.metrics.items()]))
    print(f"baseline written: {path} (reference curves in {ck.curves_file(path, 'x').parent})")
    return 0
