"""The fixed-width text table of predicted-design figures (one line per design)."""
from __future__ import annotations

from collections.abc import Sequence

from microservo.cosim.output.terminal import format_table as _format_table

TABLE_HEADERS = ["objective", "Q 1/px2", "l", "d", "|z|max", "stable", "settle s", "OS %", "GM dB", "PM deg",
                 "d_max"]


def table_rows(rows: Sequence[dict]) -> list[list]:
    """Rows for ``microservo.cosim.output.terminal.format_table(TABLE_HEADERS, ...)`` from figures dicts."""
    out = []
    for r in rows:
        q = r["q_per_px2"] if not isinstance(r["q_per_px2"], list) else "matrix"
        l = r["l"] if not isinstance(r["l"], list) else "per dof"
        out.append([r["objective"], q, l, r["latency_frames"], round(r["spectral_radius"], 6),
                    "yes" if r["stable"] else "NO (unstable)", r["settling_time_s"], r["overshoot_pct"],
                    r["gain_margin_db"] if r["gain_margin_db"] is not None else "inf",
                    r["phase_margin_deg"] if r["phase_margin_deg"] is not None else "inf",
                    r["max_stable_latency_frames"]])
    return out


def format_table(rows: Sequence[dict]) -> str:
    """A fixed-width text table of figures rows (one line per design)."""
    return _format_table(TABLE_HEADERS, table_rows(rows))
