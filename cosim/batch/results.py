"""The results table of a sweep: ``DIR/results.sqlite`` (SQLite, Python's standard library), one transaction per finished run.

Table ``runs``, one row per run: ``id`` (primary key), ``point``, ``sample``, ``repeat``, one
column per swept key path (named by it, values as given; list or table values as JSON text),
``seed``, ``status`` ("ok", "lost", "diverged" or "error"; a task's "ok", "failed" or "error"), the
metric columns (a step sweep's :data:`~microservo.cosim.batch.accept.METRICS`, where a run that
did not settle has settling_time_s = +inf; a task sweep's those of
:mod:`microservo.cosim.batch.columns`, which ``meta`` names under
:data:`~microservo.cosim.batch.columns.META_KEY`; a run that raised has NULL, read back as NaN),
``wall_s`` (the run's wall time in its worker, s), ``error`` (the message of a run that
raised) and, in a task sweep, ``message`` (why a task that failed stopped, as task.json says). Table ``meta``: key -> JSON value (the sweep file, the base scenario, the parameter
columns, the library version ...). A table whose ``meta`` names no metric columns is a step sweep's.

Journal: write-ahead log (``journal_mode=WAL``) with ``synchronous=NORMAL``. A row is one
transaction: once :meth:`Results.insert` returns, the row is in the log in the operating
system's hands, so a SIGKILL of the sweep at any instant leaves every committed row and no
partial one (SQLite's recovery drops an uncommitted tail of the log on the next open). WAL
rather than the rollback journal because a commit then costs one append and no fsync
(NORMAL: only a power cut can lose the last commits, which ``--resume`` re-runs; the
database itself stays whole), and because readers (``sweep-report`` during a sweep, a
user's ``sqlite3`` shell) do not block the writer, nor it them. The one writer is the
sweep's own process (workers return rows), so WAL's one-host requirement holds even on a
Dask cluster.
"""
from __future__ import annotations

import json
import math
import sqlite3
from pathlib import Path

from microservo.cosim.batch import columns as columns_mod

RESULTS_FILE = "results.sqlite"
HEAD = ("id", "point", "sample", "repeat")
_TYPES = {"id": "TEXT PRIMARY KEY", "point": "INTEGER", "sample": "INTEGER", "repeat": "INTEGER", "seed": "INTEGER",
          "status": "TEXT", "wall_s": "REAL", "error": "TEXT", "message": "TEXT"}


def tail(metrics) -> tuple[str, ...]:
    """The columns after the parameter columns, for a sweep with these metric columns (a task sweep's end with
    ``message``: why a task that failed stopped)."""
    return ("seed", "status", *metrics, "wall_s", "error", *(("message",) if columns_mod.is_task(metrics) else ()))


def quote(name: str) -> str:
    """``name`` as an SQL identifier."""
    return '"' + name.replace('"', '""') + '"'


def sidecar_files(path: Path) -> list[Path]:
    """The database and the files SQLite keeps beside it (the log and its index)."""
    return [path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")]


class Results:
    """An open results database (module docstring). Create with :meth:`create`, open with :meth:`open`."""

    def __init__(self, conn: sqlite3.Connection, path: Path):
        self._conn, self.path = conn, path
        meta = self.meta()
        self.parameter_columns = list(meta.get("parameter_columns", []))
        self.json_columns = set(meta.get("json_columns", []))
        self.metrics = columns_mod.of_meta(meta)
        self.columns = [*HEAD, *self.parameter_columns, *tail(self.metrics)]
        self._floats = (*self.metrics, "wall_s")
        cols = ", ".join(quote(c) for c in self.columns)
        self._insert_sql = f"INSERT INTO runs ({cols}) VALUES ({', '.join('?' * len(self.columns))})"

    @staticmethod
    def _connect(path: Path) -> sqlite3.Connection:
        conn = sqlite3.connect(str(path), timeout=60.0, isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        return conn

    @classmethod
    def create(cls, path: str | Path, meta: dict) -> "Results":
        """A new, empty database at ``path`` (which must not exist); ``meta["parameter_columns"]`` names the
        swept columns, ``meta["json_columns"]`` those stored as JSON text, and a task sweep's
        ``meta["metric_columns"]`` its metric columns (absent: the step metrics)."""
        path = Path(path)
        conn = cls._connect(path)
        params = [quote(c) for c in meta["parameter_columns"]]
        cols = ([f"{quote(c)} {_TYPES[c]}" for c in HEAD] + params
                + [f"{quote(c)} {_TYPES.get(c, 'REAL')}" for c in tail(columns_mod.of_meta(meta))])
        conn.execute("BEGIN")
        conn.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        conn.execute(f"CREATE TABLE runs ({', '.join(cols)})")
        conn.executemany("INSERT INTO meta VALUES (?, ?)", [(k, json.dumps(v)) for k, v in meta.items()])
        conn.execute("COMMIT")
        return cls(conn, path)

    @classmethod
    def open(cls, path: str | Path) -> "Results":
        """An existing database."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(2, "no sweep results here", str(path))
        return cls(cls._connect(path), path)

    def meta(self) -> dict:
        """The ``meta`` table, JSON values decoded."""
        return {k: json.loads(v) for k, v in self._conn.execute("SELECT key, value FROM meta")}

    def set_meta(self, items: dict) -> None:
        """Insert or replace ``meta`` entries (one transaction)."""
        with self._conn:
            self._conn.execute("BEGIN")
            self._conn.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)",
                                   [(k, json.dumps(v)) for k, v in items.items()])

    def _encode(self, row: dict) -> list:
        out = []
        for c in self.columns:
            v = row.get(c)
            if c in self.json_columns:
                v = json.dumps(v, sort_keys=True)
            out.append(v)
        return out

    def insert(self, row: dict) -> None:
        """Add one run's row (a key per column; missing ones NULL) in its own transaction."""
        with self._conn:
            self._conn.execute("BEGIN")
            self._conn.execute(self._insert_sql, self._encode(row))

    def completed_ids(self) -> set[str]:
        """Ids of every run in the table (a run that raised is complete: its row is its result)."""
        return {r[0] for r in self._conn.execute("SELECT id FROM runs")}

    def count(self) -> int:
        return self._conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0]

    def rows(self) -> list[dict]:
        """Every row, in the order (point, sample, repeat); JSON columns decoded, NULL metrics as NaN."""
        cols = ", ".join(quote(c) for c in self.columns)
        out = []
        for values in self._conn.execute(f"SELECT {cols} FROM runs ORDER BY point, sample, repeat, id"):
            row = dict(zip(self.columns, values))
            for c in self.json_columns:
                if row[c] is not None:
                    row[c] = json.loads(row[c])
            for c in self._floats:
                if row[c] is None:
                    row[c] = math.nan
            out.append(row)
        return out

    def close(self) -> None:
        """Close the connection (SQLite folds the log into the database)."""
        self._conn.close()

    def __enter__(self) -> "Results":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
