"""``microservo fmu build [--sources DIR] [--out PATH]`` and ``microservo fmu info [--fmu PATH]``: stage FMUs.

``build`` compiles the built-in StageServo from ``fmus/src``, or any FMI 2.0 / 3.0 C source
folder of your own (``--sources``, e.g. ``examples/piezo_stage``), or takes it from the cache,
and prints the .fmu path; ``info`` lists an FMU's variables with causality, unit, start value
and description (the StageServo's by default, any other with ``--fmu``).
"""
from __future__ import annotations

import argparse

from microservo.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fmu", help="build a stage FMU (the built-in StageServo or your own sources) or list its variables",
                       description="Stage FMUs: the built-in StageServo FMI 2.0 Co-Simulation FMU, or your own "
                                   "FMI 2.0 / 3.0 Co-Simulation FMU built from a C source folder.")
    fsub = p.add_subparsers(dest="fmu_command", metavar="ACTION")
    b = fsub.add_parser("build", help="build (or take from the cache) the .fmu and print its path")
    b.add_argument("--sources", metavar="DIR",
                   help="build your own FMU from this folder (its modelDescription.xml, C files and headers; "
                        "default: the built-in StageServo)")
    b.add_argument("--fmi-version", type=int, choices=(2, 3),
                   help="with --sources: which of the folder's model descriptions to build (default: FMI 2.0, "
                        "or the only one)")
    b.add_argument("--out", metavar="PATH", help="also copy the .fmu to PATH (a file, or a directory)")
    b.add_argument("--force", action="store_true", help="rebuild even if the cache holds these sources")
    b.set_defaults(func=handle_build)
    i = fsub.add_parser("info", help="list the FMU's variables with causality, units, start values")
    i.add_argument("--fmu", metavar="PATH", help="a .fmu, the StageServo or your own, or an FMU source folder (built "
                                                 "through the cache; default: build or take the cached StageServo)")
    i.add_argument("--causality", choices=("input", "output", "parameter"), help="show only these variables")
    i.set_defaults(func=handle_info)
    p.set_defaults(func=lambda args: (p.print_help(), 0)[1])


def handle_build(args: argparse.Namespace) -> int:
    from microservo.fmus.build import build_fmu, build_from_sources

    if args.fmi_version is not None and not args.sources:
        raise InputError(f"--fmi-version {args.fmi_version}: only with --sources DIR (the StageServo is FMI 2.0)")
    try:
        if args.sources:
            try:
                path = build_from_sources(args.sources, args.out, fmi_version=args.fmi_version, force=args.force)
            except InputError as exc:
                raise InputError(f"--sources {exc}") from None  # the message starts with the folder
        else:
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

    from microservo.fmus.build import fmu_file, fmu_path
    from microservo.fmus.mapping import inspect_fmu
    from microservo.fmus.stage import variable_table

    if args.fmu:
        path = Path(args.fmu)
        if not path.exists():
            raise InputError(f"--fmu {args.fmu}: no such file or folder")
        path = fmu_file(path)
    else:
        path = fmu_path()
    try:
        info = inspect_fmu(path)
        rows = variable_table(path)
    except Exception as exc:  # a file that is not an FMU
        raise InputError(f"--fmu {path}: cannot read its model description ({exc})") from None
    if args.causality:
        rows = [r for r in rows if r["causality"] == args.causality]
    if info.model_name == "StageServo" and info.fmi_major == 2:
        print(f"{path}  ({len(rows)} variables; SI units; value at the last PID tick for outputs)")
    else:
        kinds = " + ".join(k for k, on in (("co-simulation", info.co_simulation),
                                           ("model exchange", info.model_exchange)) if on) or "no interface"
        step = ("any communication step" if info.variable_step
                else f"fixed communication step {info.default_step_s} s" if info.variable_step is False else "")
        binary = f"binary for this platform: {'yes' if info.has_binary else 'no'} ({info.expected_binary})"
        print(f"{path}: {info.model_name}, FMI {info.fmi_version} {kinds}; {binary}"
              + (f"; {step}" if step else ""))
        print(f"{len(rows)} variables; units as the FMU declares them (stage.inputs/outputs convert them to SI)")
    print(format_table(rows))
    return 0
