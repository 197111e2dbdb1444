"""``microservo fmu build [--out PATH]`` and ``microservo fmu info``: the StageServo FMU.

``build`` compiles the FMU from ``fmus/src`` (or takes it from the cache) and prints the
.fmu path; ``info`` lists its variables with causality, unit, start value and description.
"""
from __future__ import annotations

import argparse

from microservo.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fmu", help="build the StageServo stage FMU or list its variables",
                       description="The StageServo FMI 2.0 Co-Simulation FMU of the probe-station stage.")
    fsub = p.add_subparsers(dest="fmu_command", metavar="ACTION")
    b = fsub.add_parser("build", help="build (or take from the cache) the .fmu and print its path")
    b.add_argument("--out", metavar="PATH", help="also copy the .fmu to PATH (a file, or a directory)")
    b.add_argument("--force", action="store_true", help="rebuild even if the cache holds these sources")
    b.set_defaults(func=handle_build)
    i = fsub.add_parser("info", help="list the FMU's variables with causality, units, start values")
    i.add_argument("--fmu", metavar="PATH", help="a built .fmu (default: build or take the cached one)")
    i.add_argument("--causality", choices=("input", "output", "parameter"), help="show only these variables")
    i.set_defaults(func=handle_info)
    p.set_defaults(func=lambda args: (p.print_help(), 0)[1])


def handle_build(args: argparse.Namespace) -> int:
    from microservo.fmus.build import build_fmu

    try:
        path = build_fmu(args.out, force=args.force)
    except OSError as exc:
        raise InputError(f"--out {args.out}: {exc.strerror or exc}") from None
    print(path)
    return 0


def format_table(rows: list[dict[str, object]]) -> str:
    """Plain-text table of variables: name, causality, type, unit, start, description."""
    from microservo.cosim.output.terminal import format_table as table

    cols = ("name", "causality", "type", "unit", "start", "description")
    return table(list(cols), [[str(r[c]) for c in cols] for r in rows], align="left")


def handle_info(args: argparse.Namespace) -> int:
    from pathlib import Path

    from microservo.fmus.build import fmu_path
    from microservo.fmus.stage import variable_table

    if args.fmu:
        path = Path(args.fmu)
        if not path.is_file():
            raise InputError(f"--fmu {args.fmu}: no such file")
    else:
        path = fmu_path()
    try:
        rows = variable_table(path)
    except Exception as exc:  # a file that is not an FMU
        raise InputError(f"--fmu {path}: cannot read its model description ({exc})") from None
    if args.causality:
        rows = [r for r in rows if r["causality"] == args.causality]
    print(f"{path}  ({len(rows)} variables; SI units; value at the last PID tick for outputs)")
    print(format_table(rows))
    return 0
