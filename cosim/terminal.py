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


def format_table(headers: list[str], rows: list[list]) -> str:
    """Right-aligned columns under a header and a rule; None/NaN shown as '-'."""
    cells = [[_cell(v) for v in r] for r in rows]
    widths = [max([len(h)] + [len(r[i]) for r in cells]) for i, h in enumerate(headers)]
    line = lambda vals: "  ".join(v.rjust(w) for v, w in zip(vals, widths))
    out = [line(headers), "  ".join("-" * w for w in widths)]
    out += [line(r) for r in cells]
    return "\n".join(out)
