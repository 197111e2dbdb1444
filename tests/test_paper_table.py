"""Table 1 as the project holds it: in code (microservo.cosim.paper_table) and as the test copy
(tests/data/table1.csv), both equal to the paper's table (../shared/paper/table1.csv)."""
import csv
from pathlib import Path

import pytest

from microservo.cosim.paper_table import TABLE1

COPY = Path(__file__).resolve().parent / "data" / "table1.csv"
SHARED = Path(__file__).resolve().parents[2] / "shared/paper/table1.csv"


def _rows(path):
    return {r["objective"]: r for r in csv.DictReader(path.open())}


def test_shipped_table_equals_the_test_copy():
    rows = _rows(COPY)
    assert set(rows) == set(TABLE1)
    for obj, ours in TABLE1.items():
        for key, value in ours.items():
            assert float(rows[obj][key]) == pytest.approx(value, rel=0, abs=1e-12), (obj, key)


def test_test_copy_equals_the_papers_csv():
    if not SHARED.exists():
        pytest.skip(f"the shared original is not beside the repository ({SHARED}); the copy stands in")
    assert COPY.read_text() == SHARED.read_text()
