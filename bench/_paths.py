"""What the benchmark scripts share: the repository's folders on ``sys.path``, the build before any clock
starts, the status line of the backends, and a switch to the portable code inside one process.

Each hot algorithm of microservo has one implementation with a compiled C backend and a portable
numpy/OpenCV body, chosen once per process by :mod:`microservo.native.backend`. Each kernel's wrapper
(:mod:`microservo.native.ssd_search`, ...) keeps its compiled function in the module-level list ``_FN``;
:func:`portable` empties it for a ``with`` block (``available()`` is then False, so the algorithm runs its
portable body) and puts it back after, so a script can time the compiled and the portable path of the same
code beside each other in the same process, alternating (:func:`alternating`).

    import _paths                      # bench/ is the script's folder: sys.path[0]
    _paths.prepare()                   # kernels and the FMU built or loaded; prints the status line
    with _paths.portable(track_step):  # the tracker's frame step by its portable body
        ...
"""
from __future__ import annotations

import statistics
import sys
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType
from typing import Callable, Iterable

from microservo.native import KERNELS

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
TESTS = REPO / "tests"

__all__ = ["ALL", "BENCH", "REPO", "TESTS", "alternating", "compiled_names", "median_ratio", "portable",
           "prepare", "status_line", "use_tests_folder", "wrappers"]


def use_tests_folder() -> None:
    """Put the repository's ``tests/`` folder on ``sys.path`` (``from reference import ...``)."""
    if str(TESTS) not in sys.path:
        sys.path.insert(0, str(TESTS))


def wrappers() -> dict[str, ModuleType]:
    """Every kernel's wrapper module of :mod:`microservo.native`, by kernel name."""
    import importlib

    return {name: importlib.import_module(f"microservo.native.{name}") for name in KERNELS}


#: Every kernel's name, in :data:`microservo.native.KERNELS`'s order (``portable(*ALL)``: the portable code
#: everywhere).
ALL = tuple(KERNELS)


def _module(m) -> ModuleType:
    return wrappers()[m] if isinstance(m, str) else m


@contextmanager
def portable(*modules):
    """Within the block, each wrapper module of ``modules`` (or kernel name) reports ``available()`` False,
    so its algorithm runs the portable numpy/OpenCV body; afterwards each holds its compiled function again.

    The process's choice is made first (``available()``), so the block does not decide it."""
    mods = [_module(m) for m in modules]
    saved = []
    try:
        for m in mods:
            m.available()
            saved.append((m, list(m._FN)))
            m._FN[:] = [None]
        yield
    finally:
        for m, fn in reversed(saved):
            m._FN[:] = fn


def compiled_names() -> list[str]:
    """The kernels whose compiled backend this process uses."""
    from microservo.native import backend_of

    return [name for name in ALL if backend_of(name) == "compiled"]


def status_line(portable_rows: str = "") -> str:
    """One line: per kernel, the backend this process uses (:func:`microservo.native.report`), and
    ``portable_rows``, what the script's portable rows switch off."""
    from microservo.native import ENV, mode, report

    parts = ", ".join(f"{name} {how}" for name, how in report().items())
    line = f"backends ({ENV}={mode()}): {parts}"
    return f"{line}; {portable_rows}" if portable_rows else line


def prepare(portable_rows: str = "", fmu: bool = True, quiet: bool = False) -> str:
    """Build or load every kernel (:func:`microservo.native.prepare`) and the stage FMU
    (:func:`microservo.fmus.build.build_fmu`) before anything is timed; print and return
    :func:`status_line`."""
    from microservo import native

    native.prepare()
    if fmu:
        from microservo.fmus.build import build_fmu

        build_fmu()
    line = status_line(portable_rows)
    if not quiet:
        print(line, flush=True)
    return line


def alternating(cases: dict[str, Callable[[], Iterable[float]]], repeats: int) -> dict[str, list[float]]:
    """Each case's run (a callable returning the seconds it measured) ``repeats`` times, the cases in turn
    and their order reversed every other round (a, b, b, a, ...), so a change of the machine's load reaches
    them alike: per case, every figure pooled."""
    names = list(cases)
    got: dict[str, list[float]] = {name: [] for name in names}
    for i in range(max(1, repeats)):
        for name in (names if i % 2 == 0 else names[::-1]):
            got[name] += list(cases[name]())
    return got


def median_ratio(slow: list[float], fast: list[float]) -> float:
    """``median(slow) / median(fast)``."""
    return statistics.median(slow) / statistics.median(fast)
