"""Atomic results: a file is either absent or complete, and so is a result folder.

Each writer writes to a temporary file in the destination's directory and then
``os.replace``-s it into place, so an interrupted run keeps the results that were
already on disk. :func:`result_folder` does the same for a whole folder: the command
writes into a hidden sibling marked ``PARTIAL`` and the finished folder replaces the
old one in one rename, so ``--out`` holds either the previous complete result or the
new one; a killed command leaves only the marked sibling. The replaced result is marked
``PARTIAL`` before it is removed and the marker goes last, so wherever a ``kill -9``
lands, every folder is complete with :data:`RESULT_MARKER`, marked ``PARTIAL``, or empty.
"""
from __future__ import annotations

import contextlib
import csv
import ctypes
import ctypes.util
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from microservo.errors import InputError

#: The file every complete result folder holds (what made it), and the one an unfinished folder holds.
RESULT_MARKER = ".microservo-result"
PARTIAL_MARKER = "PARTIAL"


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux renameat2 RENAME_EXCHANGE); False where the system cannot."""
    libc_name = ctypes.util.find_library("c")
    if not libc_name:
        return False
    libc = ctypes.CDLL(libc_name, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        return False
    at_fdcwd, rename_exchange = -100, 2
    return fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


def check_out_path(path, *, force: bool = False, option: str = "--out") -> Path:
    """The ``option`` folder a command may write: not empty text, not a file, and holding no earlier
    result unless ``force`` (and then only a microservo result, never other files)."""
    if path is None or str(path).strip() == "":
        raise InputError(f"{option} {str(path)!r}: give a folder for the results")
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InputError(f"{option} {str(p)!r}: exists and is not a folder ({option} takes a folder)")
    if p.is_dir() and any(p.iterdir()):
        if not (p / RESULT_MARKER).is_file():
            raise InputError(f"{option} {str(p)!r}: holds files that are not a microservo result; choose an empty "
                             "or new folder")
        if not force:
            raise InputError(f"{option} {str(p)!r}: holds an earlier result; use --force to replace it whole, or "
                             "choose another folder")
    return p


@contextlib.contextmanager
def result_folder(path, *, force: bool = False, option: str = "--out", what: str = "microservo"):
    """Write a result folder whole (module docstring): yields the hidden sibling to write into.

    On success the sibling gets :data:`RESULT_MARKER` and replaces ``path`` in one rename
    (the previous result, if any, is then removed). On an exception the sibling stays, marked
    :data:`PARTIAL_MARKER`, unless nothing was written into it; ``path`` is untouched.
    """
    final = check_out_path(path, force=force, option=option)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.partial-", dir=final.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    (tmp / PARTIAL_MARKER).write_text(f"an unfinished {what} result for {final}: the command was interrupted\n")
    try:
        yield tmp
    except BaseException:
        if [f.name for f in tmp.iterdir()] == [PARTIAL_MARKER]:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    (tmp / RESULT_MARKER).write_text(f"{what}\n")
    (tmp / PARTIAL_MARKER).unlink()
    if final.is_dir() and any(final.iterdir()):
        if _exchange(tmp, final):
            _discard(tmp, what)
        else:
            old = Path(tempfile.mkdtemp(prefix=f".{final.name}.old-", dir=final.parent))
            (old / PARTIAL_MARKER).write_text(f"a replaced {what} result being removed\n")
            os.replace(final, old / "d")
            os.replace(tmp, final)
            _discard(old, what)
    else:
        os.replace(tmp, final)


def _discard(folder: Path, what: str) -> None:
    """Remove a replaced result so that it never looks complete while half gone: it is marked
    ``PARTIAL`` and loses :data:`RESULT_MARKER` first, and the ``PARTIAL`` marker is removed last."""
    (folder / PARTIAL_MARKER).write_text(f"a replaced {what} result being removed\n")
    with contextlib.suppress(FileNotFoundError):
        (folder / RESULT_MARKER).unlink()
    for entry in folder.iterdir():
        if entry.name == PARTIAL_MARKER:
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                entry.unlink()
    shutil.rmtree(folder, ignore_errors=True)


def prepare_out_dir(path: str | Path, option: str = "--out") -> Path:
    """Create a folder that a command fills as it goes (a sweep's results), before any work is done."""
    if path is None or str(path).strip() == "":
        raise InputError(f"{option} {str(path)!r}: give a folder for the results")
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{option} {str(path)!r}: exists and is not a folder ({option} takes a folder)")
    path.mkdir(parents=True, exist_ok=True)
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_with(path: str | Path, write) -> Path:
    """Let ``write(tmp_path)`` write a temporary file beside ``path``, then move it into place.

    For writers that want a file name (cv2.imwrite, tifffile); the temporary keeps
    ``path``'s suffix so such writers pick the right format.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix or ".tmp", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; a result file gets the usual permissions
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (parents created)."""
    return atomic_write_with(path, lambda tmp: Path(tmp).write_bytes(data))


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def _jsonable(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(path: str | Path, data) -> Path:
    """JSON with NaN written as null (valid JSON for every reader)."""
    def clean(o):
        if isinstance(o, float) and not np.isfinite(o):
            return None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, np.ndarray):
            return clean(o.tolist())
        if isinstance(o, np.floating):
            return clean(float(o))
        return o
    return atomic_write_text(path, json.dumps(clean(data), indent=2, default=_jsonable) + "\n")


def write_csv(path: str | Path, header: list[str], rows) -> Path:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([f"{v:.10g}" if isinstance(v, (float, np.floating)) else v for v in r])
    return atomic_write_text(path, buf.getvalue())


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Save a matplotlib figure as PNG atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return atomic_write_bytes(path, buf.getvalue())
