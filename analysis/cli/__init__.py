"""The ``microservo`` command line: the parser, one module per command, the user-error rule and the exit codes.

Each command module has ``register(subparsers)``, which adds its parser and sets
``func`` to its handler ``handle(args) -> int``. A handler parses nothing itself beyond
its options: it calls library functions and prints. Handlers import the library
inside the function, so that ``microservo --help`` and ``--version`` import nothing
heavy. Nothing in the library imports this package.

The ``microservo`` script and ``python -m microservo`` run :func:`entry`: :func:`main`, then
:func:`exit_process`.

Exit codes: :data:`EXIT_OK` (0) success; :data:`EXIT_FAILED` (1) the work ran but
failed its own criterion (a run that had to stop, an unstable design, a regression)
or microservo has a bug; :data:`EXIT_INPUT` (2) a mistake in the user's input.

The user-error rule (:func:`main`): an :class:`~microservo.errors.InputError` or
:class:`~microservo.errors.SetupError`, or an OS error on a path the user gave, is
printed as one line ``microservo: error: ...`` and exits 2; anything else is a bug
in microservo and is printed with its traceback and a request to report it (exit 1).
"""
from __future__ import annotations

import argparse
import atexit
import os
import sys
import threading
import traceback
import warnings

from microservo import __version__
from microservo.analysis.cli import (
    analyze,
    build,
    calibrate,
    check,
    design,
    dfd,
    fmu,
    mm,
    paper,
    report,
    run,
    ssp,
    sweep,
    track,
)
from microservo.errors import InputError, MicroservoWarning, SetupError

EXIT_OK, EXIT_FAILED, EXIT_INPUT = 0, 1, 2
#: The commands, in the order ``--help`` lists them.
COMMANDS = (paper, run, sweep, analyze, design, report, check, calibrate, track, dfd, fmu, ssp, mm, build)
#: The commands that simulate: the kernels are built or loaded before they start (:func:`prepare_kernels`).
SIMULATING = ("paper", "run", "sweep", "design", "report", "check", "calibrate", "track", "dfd", "mm", "ssp")


def build_parser() -> argparse.ArgumentParser:
    """The whole parser: global options and one subparser per command."""
    parser = argparse.ArgumentParser(prog="microservo",
                                     description="Design, simulate and verify visually servoed microscope stages.")
    parser.add_argument("--version", action="store_true", help="print the version and exit (with --verbose: the "
                                                                "compiler, the cache and the backends in use)")
    parser.add_argument("--verbose", action="store_true", help="with --version: say how microservo is built here")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS:
        command.register(sub)
    return parser


def version_text(verbose: bool) -> str:
    """``microservo X.Y.Z``; with ``verbose`` also the Python, the C compiler, the cache, the backend mode and
    each kernel's backend (compiled, or portable and why)."""
    line = f"microservo {__version__}"
    if not verbose:
        return line
    import platform

    from microservo import native
    from microservo.native import build as native_build

    cmd = native_build.compiler_command()
    try:
        compiler = native_build.compiler_identity(cmd) if cmd else "none found ($CC, cc, gcc)"
    except Exception as exc:  # a compiler that does not run is reported, not raised
        compiler = f"{' '.join(cmd)} does not run ({exc})"
    rows = [line, f"python {platform.python_version()} on {native_build.machine_tag()}", f"C compiler: {compiler}",
            f"cache: {native_build.cache_dir()}", f"{native.ENV}: {native.mode()}"]
    rows += [f"  {name}: {state}" for name, state in native.prepare().items()]
    return "\n".join(rows)


def prepare_kernels() -> None:
    """Build or load every kernel before a simulating command starts (:func:`microservo.native.prepare`), and
    say so in one line on stderr when something was compiled now or a kernel runs portable for want of a
    compiler."""
    import time

    from microservo import native
    from microservo.analysis.cli.build import summary_line
    from microservo.native.build import BUILT

    start, before = time.perf_counter(), len(BUILT)
    report = native.prepare()
    built = BUILT[before:]
    missing = native.mode() != "off" and any(v != "compiled" for v in report.values())
    if built or missing:
        print(summary_line(report, built, time.perf_counter() - start).replace("microservo build:", "microservo:"),
              file=sys.stderr)


def user_message(exc: BaseException) -> str | None:
    """The one-line message for a user's mistake, or None when ``exc`` is a bug (module docstring)."""
    if isinstance(exc, (InputError, SetupError)):
        return str(exc)
    if isinstance(exc, OSError):
        return f"{exc.filename}: {exc.strerror or exc}" if exc.filename else str(exc)
    return None


def _show_note(message, category, filename, lineno, file=None, line=None):
    if issubclass(category, MicroservoWarning):
        print(f"microservo: note: {message}", file=sys.stderr)
    else:
        _default_showwarning(message, category, filename, lineno, file, line)


_default_showwarning = warnings.showwarning


def main(argv: list[str] | None = None, *, helpers: bool = False) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), run the command, return its exit code.

    ``helpers``: a command may start helper processes of its own (``run``'s PNG helper,
    :mod:`microservo.cosim.batch.helper`). Only the script does (:func:`entry`): a spawned process
    imports the main module again, which a caller's own script without a ``__main__`` guard would
    run again."""
    warnings.showwarning = _show_note
    parser = build_parser()
    args = parser.parse_args(argv)
    args.helpers = helpers
    if not args.version and not getattr(args, "func", None):
        parser.print_help()
        return EXIT_OK
    try:
        if args.version:
            print(version_text(args.verbose))
            return EXIT_OK
        if args.command in SIMULATING:
            prepare_kernels()
        return int(args.func(args) or EXIT_OK)
    except BrokenPipeError:  # output piped into `head` and closed early: not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    except KeyboardInterrupt:
        print("microservo: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        text = user_message(exc)
        if text is not None:
            print(f"microservo: error: {text}", file=sys.stderr)
            return EXIT_INPUT
        traceback.print_exc()
        print("microservo: internal error: this is a bug in microservo, not a mistake in your input; "
              "please report it with the traceback above", file=sys.stderr)
        return EXIT_FAILED


def exit_process(code: int):
    """End the process with exit status ``code`` as Python's own exit does, less its last step.

    As at a normal exit: the standard streams are flushed and atexit's handlers run (what the
    libraries registered: logging, multiprocessing, temporary folders). Not done: freeing every
    object and module one by one, which costs 0.1-0.4 s once matplotlib or python-control is
    imported (more than a command's own work, for some) and changes nothing outside the process.
    A non-daemon thread still running (what an executor's own exit hook would stop), a profiler or
    tracer (``python -m cProfile``, a debugger, coverage: they write their results after the
    program), or an interpreter without atexit's runner gets the ordinary exit instead.
    """
    main_thread = threading.main_thread()
    if any(t is not main_thread and not t.daemon and t.is_alive() for t in threading.enumerate()) \
            or sys.getprofile() is not None or sys.gettrace() is not None or not hasattr(atexit, "_run_exitfuncs"):
        sys.exit(code)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (stdout into `head`) or a closed stream: nothing to flush
            pass
    os._exit(code)


def entry():
    """The ``microservo`` script: :func:`main` on the process's arguments (helper processes allowed), its code
    the exit status."""
    exit_process(main(helpers=True))
