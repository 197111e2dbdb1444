"""The Table 1 shipped in code (cosim.paper_table) is the paper's table (../shared/paper/table1.csv)."""
import csv
from pathlib import Path

import pytest

from cosim.paper_table import TABLE1

CSV = Path(__file__).resolve().parents[2] / "shared/paper/table1.csv"


def test_shipped_table_equals_the_papers_csv():
    if not CSV.exists():
        pytest.skip(f"Table 1 data not found at {CSV} (the shared/ folder sits beside the repository)")
    rows = {r["objective"]: r for r in csv.DictReader(CSV.open())}
    assert set(rows) == set(TABLE1)
    for obj, ours in TABLE1.items():
        for key, value in ours.items():
            assert float(rows[obj][key]) == pytest.approx(value, rel=0, abs=1e-12), (obj, key)
