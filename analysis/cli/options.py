"""Options that several commands share (``--out``, ``--set``, a scenario file, objectives, the pool) and their checks."""
from __future__ import annotations

import argparse

from microservo.errors import InputError


def add_scenario(p: argparse.ArgumentParser, what: str = "omit for the defaults: the paper's 100X step") -> None:
    p.add_argument("scenario", nargs="?", help=f"scenario TOML file ({what})")


def add_set(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, e.g. --set controller.latency_frames=1 (repeatable)")


def add_out(p: argparse.ArgumentParser, what: str = "output folder") -> None:
    p.add_argument("--out", required=True, metavar="DIR",
                   help=f"{what}: written whole (a new folder, or an empty one; an earlier result only with --force)")
    p.add_argument("--force", action="store_true", help="replace an earlier result in --out whole")


def add_pool(p: argparse.ArgumentParser, what: str = "the runs") -> None:
    """``--workers`` and ``--scheduler``: where ``what`` run (:func:`microservo.cosim.batch.executor.open_pool`,
    the one executor of every batch command)."""
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help=f"local worker processes for {what} (default: the machine's cores; 1: this process alone); "
                        "with --scheduler local, Dask workers")
    p.add_argument("--scheduler", default=None, metavar="local|tcp://HOST:PORT",
                   help="run on Dask: 'local' starts a LocalCluster on loopback, tcp://HOST:PORT connects to a "
                        "running scheduler (needs pip install 'microservo[dask]'; docs/sweeps.md, on a cluster)")


def load_scenario(args):
    """The scenario of ``args.scenario`` with ``args.overrides`` applied (validated)."""
    from microservo.cosim import scenario

    return scenario.load(args.scenario, args.overrides)


def prepare_out(path):
    """Create a folder that a command fills as it goes (a sweep's, appended run by run)."""
    from microservo.cosim.output.files import prepare_out_dir

    return prepare_out_dir(path)


def check_out(args):
    """Refuse a bad ``--out`` before any work (:func:`microservo.cosim.output.files.check_out_path`)."""
    from microservo.cosim.output.files import check_out_path

    return check_out_path(args.out, force=args.force)


def output(args, what: str = "microservo"):
    """The ``--out`` folder written whole: a context manager yielding the folder to write into
    (:func:`microservo.cosim.output.files.result_folder`)."""
    from microservo.cosim.output.files import result_folder

    return result_folder(args.out, force=args.force, what=what)


def parse_objectives(text: str | None, default, extra=()) -> list[str]:
    """``"20X,500X"`` -> ``["20X", "500X"]``, each one of the optics catalog's names or of ``extra``."""
    from microservo.cosim.paper_table import OBJECTIVES

    if text is None:
        return list(default)
    known = [*OBJECTIVES, *extra]
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise InputError(f"--objectives {text!r}: unknown objective(s) {', '.join(bad) or '(none given)'}; "
                         f"known: {', '.join(known)}")
    return names
