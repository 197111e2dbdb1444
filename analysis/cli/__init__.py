"""The ``microservo`` console script: the cosim commands plus analyze / report / check.

It lives in ``analysis`` because analysis is the one package allowed to depend on
all the others: it registers its own subcommands beside cosim's and installs the
linear-analysis preflight that makes ``microservo run`` refuse an unstable design.
"""
from __future__ import annotations

import sys

from microservo.analysis.cli.common import build_parser, run_parsed

ANALYSIS_COMMAND_MODULES = [
    "microservo.analysis.cli.analyze",
    "microservo.analysis.cli.check",
    "microservo.analysis.cli.report",
]


def main(argv: list[str] | None = None) -> int:
    import functools
    import importlib

    import microservo.analysis.cli.run
    from microservo.analysis.design import preflight

    # run refuses only a design predicted unstable; thin margins are for `analyze` to report
    microservo.analysis.cli.run.PREFLIGHT = functools.partial(preflight, min_gain_margin_db=0.0, min_phase_margin_deg=0.0)
    parser, sub = build_parser()
    for name in ANALYSIS_COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    args = parser.parse_args(argv)
    return run_parsed(parser, args)


if __name__ == "__main__":
    sys.exit(main())
