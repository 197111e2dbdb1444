"""Options that several commands share (``--out``, ``--set``, a scenario file, objectives) and their checks."""
from __future__ import annotations

import argparse

from microservo.errors import InputError


def add_scenario(p: argparse.ArgumentParser, what: str = "omit for the defaults: the paper's 100X step") -> None:
    p.add_argument("scenario", nargs="?", help=f"scenario TOML file ({what})")


def add_set(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, e.g. --set controller.latency_frames=1 (repeatable)")


def add_out(p: argparse.ArgumentParser, what: str = "output directory") -> None:
    p.add_argument("--out", required=True, metavar="DIR", help=what)


def load_scenario(args):
    """The scenario of ``args.scenario`` with ``args.overrides`` applied (validated)."""
    from microservo.cosim import scenario

    return scenario.load(args.scenario, args.overrides)


def prepare_out(path):
    """Create the ``--out`` folder before any work, so a bad one fails at once."""
    from microservo.cosim.output.files import prepare_out_dir

    return prepare_out_dir(path)


def parse_objectives(text: str | None, default) -> list[str]:
    """``"20X,500X"`` -> ``["20X", "500X"]``, each one of the optics catalog's names."""
    from microservo.cosim.paper_table import OBJECTIVES

    if text is None:
        return list(default)
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in OBJECTIVES]
    if bad or not names:
        raise InputError(f"--objectives {text!r}: unknown objective(s) {', '.join(bad) or '(none given)'}; "
                         f"known: {', '.join(OBJECTIVES)}")
    return names
