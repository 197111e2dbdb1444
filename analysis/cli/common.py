"""Command-line interface for the co-simulation side of microservo.

Each subcommand registers itself through ``add_commands(subparsers)``; the
console script (``microservo.analysis.cli:main``) adds the analysis commands on top, since
``analysis`` is the only package allowed to depend on all the others.
User mistakes raise :class:`InputError`; ``main`` prints them as one clear
message and exits with status 2, never with a traceback.
"""
from __future__ import annotations

import argparse

from microservo.errors import FMUParameterError, InputError, ScenarioError, TrackerError


def build_parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    from microservo import __version__

    parser = argparse.ArgumentParser(
        prog="microservo",
        description="Design, simulate and verify visually servoed microscope stages.",
    )
    parser.add_argument("--version", action="version", version=f"microservo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    add_commands(sub)
    return parser, sub


# Modules that own a subcommand, each exposing ``register(subparsers)`` whose
# parsers set ``func`` to a handler ``handler(args) -> int``. A user's mistake
# raised anywhere below a handler is printed by run_parsed (see is_user_error).
COMMAND_MODULES: list[str] = [
    "microservo.analysis.cli.track",
    "microservo.analysis.cli.fmu",
    "microservo.analysis.cli.run",
    "microservo.cosim.experiments.table1",
    "microservo.analysis.cli.dfd",
]


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register the cosim subcommands (fmu, track, run, dfd, paper)."""
    import importlib

    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)


#: The project's packages: a ValueError subclass defined in one of them is an input error
#: with a message written for the user (it names the field, the value and what is allowed).
PROJECT_PACKAGES = ("microservo",)


def is_user_error(exc: BaseException) -> bool:
    """True for a mistake in the user's input, false for a bug.

    User errors are :class:`InputError`, the ValueError subclasses that the project's own
    modules define (ScenarioError, InputError, TrackerError, InputError, FMUParameterError,
    ...), and OS errors on the user's paths (an --out that is a file, a missing input).
    A bare ValueError from inside numpy or a mistake in our code is a bug: it keeps its
    traceback.
    """
    if isinstance(exc, (InputError, OSError)):
        return True
    return isinstance(exc, ValueError) and type(exc).__module__.split(".")[0] in PROJECT_PACKAGES


def run_parsed(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    import sys

    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # output piped into `head` and closed early: not an error
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:
        if not is_user_error(exc):
            raise
        if isinstance(exc, OSError) and exc.filename:
            text = f"{exc.filename}: {exc.strerror or exc}"
        else:
            text = str(exc)
        print(f"microservo: error: {text}", file=sys.stderr)
        return 2
