"""Plain-text tables for the terminal (no colour, fixed width, safe to pipe)."""
from __future__ import annotations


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
