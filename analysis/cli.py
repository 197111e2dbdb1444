"""The ``microservo`` console script: the cosim commands plus analyze / report / check.

It lives in ``analysis`` because analysis is the one package allowed to depend on
all the others: it registers its own subcommands beside cosim's and installs the
linear-analysis preflight that makes ``microservo run`` refuse an unstable design.
"""
from __future__ import annotations

import sys

from cosim.cli import build_parser, run_parsed

ANALYSIS_COMMAND_MODULES = [
    "analysis.cmd_analyze",
]


def main(argv: list[str] | None = None) -> int:
    import importlib

    import cosim.cmd_run
    from analysis.design import preflight

    cosim.cmd_run.PREFLIGHT = preflight
    parser, sub = build_parser()
    for name in ANALYSIS_COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    args = parser.parse_args(argv)
    return run_parsed(parser, args)


if __name__ == "__main__":
    sys.exit(main())
