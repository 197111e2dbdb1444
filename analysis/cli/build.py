"""``microservo build``: compile the stage FMU and every C kernel now (or find them in the cache) and say so in one line.

The first command that simulates does the same before it starts its clock; ``build`` is for an
installation step (after ``pip install``), a shared cache, or a machine about to lose its compiler.
"""
from __future__ import annotations

import argparse
import time


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("build", help="build the stage FMU and the C kernels now (or find them in the cache)",
                       description="Compile the built-in StageServo FMU and microservo's C kernels with the "
                                   "machine's C compiler ($CC honoured), or find them in the cache, and print one "
                                   "line saying what is in use.")
    p.add_argument("--force", action="store_true", help="rebuild the FMU even if the cache holds it")
    p.set_defaults(func=handle)


def summary_line(report: dict, built: list, seconds: float, fmu=None) -> str:
    """One line: how many kernels run compiled, which do not and why, what was compiled now, and where."""
    from microservo.native.build import cache_dir

    compiled = [k for k, v in report.items() if v == "compiled"]
    portable = {k: v for k, v in report.items() if v != "compiled"}
    parts = [f"{len(compiled)} of {len(report)} kernels compiled"]
    if portable:
        why = sorted({v for v in portable.values()})
        parts.append(f"portable: {', '.join(portable)} ({why[0][len('portable ('):-1] if len(why) == 1 else 'see --version --verbose'})")
    if fmu is not None:
        parts.append(f"stage FMU {fmu.name}")
    parts.append(f"built now: {len(built)} file(s) in {seconds:.1f} s" if built else "all from the cache")
    return f"microservo build: {'; '.join(parts)}; cache {cache_dir()}"


def handle(args: argparse.Namespace) -> int:
    from microservo import native
    from microservo.fmus.build import build_fmu
    from microservo.native.build import BUILT

    start = time.perf_counter()
    fmu = build_fmu(force=args.force)
    report = native.prepare()
    print(summary_line(report, list(BUILT), time.perf_counter() - start, fmu))
    return 0
