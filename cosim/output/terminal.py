"""What the terminal shows: plain-text tables (no colour, fixed width, safe to pipe) and progress bars."""
from __future__ import annotations

import sys


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if v != v:  # NaN
            return "-"
        return f"{v:.4g}"
    return str(v)


def format_table(headers: list[str], rows: list[list], align: str = "right") -> str:
    """Columns under a header and a rule, right-aligned (numbers) or left-aligned (text);
    None/NaN shown as '-'. Trailing spaces are trimmed."""
    cells = [[_cell(v) for v in r] for r in rows]
    widths = [max([len(h)] + [len(r[i]) for r in cells]) for i, h in enumerate(headers)]
    pad = str.rjust if align == "right" else str.ljust
    line = lambda vals: "  ".join(pad(v, w) for v, w in zip(vals, widths)).rstrip()
    out = [line(headers), "  ".join("-" * w for w in widths)]
    out += [line(r) for r in cells]
    return "\n".join(out)


class _NoBar:
    """What :func:`progress` returns when no bar is shown: the same calls, doing nothing."""

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


#: A bar whose rate and time left are the caller's (in its postfix), not tqdm's own.
OWN_RATE_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]"


def progress(total: int, desc: str, unit: str, enabled: bool = True, leave: bool = False, bar_format=None):
    """A tqdm progress bar on stderr, or an object with the same ``update``/``close`` that shows nothing.

    ``enabled`` is usually ``sys.stderr.isatty()``: bars on a terminal, none in a pipe or a log.
    ``bar_format``: tqdm's (for example :data:`OWN_RATE_FORMAT`).
    """
    if not enabled:
        return _NoBar()

    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, leave=leave, file=sys.stderr, bar_format=bar_format)
