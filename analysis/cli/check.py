"""``microservo check [--baseline FILE] [--tolerance-s SECONDS] [--update] [--scenarios NAMES]``.

Runs the baseline's scenarios (by default the committed baseline: the paper's four
objectives and a 20 s thermal hold), prints scenario, metric, baseline, measured,
tolerance, ok; exit 0 when all hold, 1 naming each regressed metric and scenario,
2 on a user error (unknown scenario, missing or garbled baseline, unknown metric, a
baseline written for other scenarios). ``--update`` runs the scenarios and rewrites
the baseline atomically, keeping its tolerances.
"""
from __future__ import annotations

import argparse
import sys

from microservo.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check", help="settling-time regression check against the committed baseline",
        description="Run the baseline scenarios and compare settling time, overshoot and steady-state error "
                    "(thermal: the servo's max error and the encoder-only drift) with the baseline file.")
    p.add_argument("--baseline", default=None, metavar="FILE",
                   help="baseline TOML (default: the committed analysis/data/baseline.toml)")
    p.add_argument("--tolerance-s", type=float, default=None, metavar="SECONDS",
                   help="settling-time tolerance, replacing the baseline's (default: the file's, one frame)")
    p.add_argument("--scenarios", default=None, metavar="NAME,...",
                   help="check only these (must be in the baseline); with --update: the built-in scenarios to "
                        "write (default: the baseline's)")
    p.add_argument("--update", action="store_true", help="run the scenarios and rewrite the baseline")
    p.set_defaults(func=handle)


def handle(args) -> int:
    from microservo.analysis import check as ck

    if args.update:
        return _update(args)
    names = None
    if args.scenarios is not None:
        base = ck.load_baseline(args.baseline or ck.default_baseline_path())
        names = ck.parse_names(args.scenarios, base.scenarios)
    notes: list[str] = []
    rows = ck.check(args.baseline, names, args.tolerance_s, progress=sys.stderr.isatty(), notes=notes)
    for note in notes:
        print(f"note: {note}")
    print(ck.format_rows(rows))
    bad = ck.failures(rows)
    for line in bad:
        print(f"REGRESSION {line}")
    print(f"{len(rows) - len(bad)}/{len(rows)} metrics within tolerance")
    return 1 if bad else 0


def _update(args) -> int:
    import math

    from microservo.analysis import check as ck
    from microservo.cosim.output.terminal import format_table

    path = args.baseline or ck.default_baseline_path()
    old = None
    try:
        old = ck.load_baseline(path)
    except InputError:
        pass  # a missing or unreadable file is rewritten with the default tolerances
    if args.scenarios is not None:
        names = ck.parse_names(args.scenarios)
    else:
        names = [n for n in old.scenarios if n in ck.BUILTIN_SCENARIOS] if old else list(ck.DEFAULT_CHECK_SCENARIOS)
    tolerances = dict(old.tolerances) if old else {}
    reasons = dict(old.reasons) if old else {}
    if args.tolerance_s is not None:
        if not (args.tolerance_s > 0 and math.isfinite(args.tolerance_s)):
            raise InputError(f"--tolerance-s {args.tolerance_s!r}: must be a finite number of seconds > 0")
        tolerances["settling_time_s"] = args.tolerance_s
        reasons["settling_time_s"] = "set with --tolerance-s"
    meas = ck.measure_all(names, progress=sys.stderr.isatty())
    ck.write_baseline(path, meas, tolerances, reasons)
    print(format_table(["scenario", "metric", "value"],
                       [[n, k, v] for n, m in meas.items() for k, v in m.metrics.items()]))
    print(f"baseline written: {path}")
    return 0
