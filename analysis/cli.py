"""The ``microservo`` console script: cosim commands plus analyze / report / check."""
from __future__ import annotations

import sys

from cosim.cli import build_parser, run_parsed


def main(argv: list[str] | None = None) -> int:
    parser, sub = build_parser()
    args = parser.parse_args(argv)
    return run_parsed(parser, args)


if __name__ == "__main__":
    sys.exit(main())
