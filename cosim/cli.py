"""Command-line interface for the co-simulation side of microservo.

Each subcommand registers itself through ``add_commands(subparsers)``; the
console script (``analysis.cli:main``) adds the analysis commands on top, since
``analysis`` is the only package allowed to depend on all the others.
User mistakes raise :class:`UserError`; ``main`` prints them as one clear
message and exits with status 2, never with a traceback.
"""
from __future__ import annotations

import argparse


class UserError(Exception):
    """A mistake in the user's input: printed as ``microservo: error: <message>``, exit status 2."""


def build_parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    from cosim import __version__

    parser = argparse.ArgumentParser(
        prog="microservo",
        description="Design, simulate and verify visually servoed microscope stages.",
    )
    parser.add_argument("--version", action="version", version=f"microservo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    add_commands(sub)
    return parser, sub


# Modules that own a subcommand, each exposing ``register(subparsers)`` whose
# parsers set ``func`` to a handler ``handler(args) -> int``. Handlers turn a
# user's mistake (including the ValueError subclasses that fmus/ and
# controllers/ raise) into UserError.
COMMAND_MODULES: list[str] = [
    "cosim.cmd_track",
    "cosim.cmd_fmu",
    "cosim.cmd_run",
    "cosim.cmd_paper",
    "cosim.cmd_dfd",
]


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register the cosim subcommands (fmu, track, run, dfd, paper)."""
    import importlib

    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)


def run_parsed(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    import sys

    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"microservo: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into `head` and closed early: not an error
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
