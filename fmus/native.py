"""Small C kernels built the way the stage FMU is built, cached and checked the way its .fmu is.

A kernel is one C file compiled by :func:`microservo.fmus.build.compile_shared_library` (the machine's
C compiler, the FMU's flags) into ``kernels/`` of the FMU cache (:func:`~microservo.fmus.build.cache_dir`),
named by a hash of its source, the compiler and the flags, with its SHA-256 written beside it first:
a library that does not match its checksum (truncated, changed, the checksum missing) is rebuilt,
never loaded (a truncated library crashes the process that maps it). Both files are written to
temporary names and moved into place, so two processes building at once end with one whole library.

A :class:`Kernel` is one function of such a library, loaded on first use, with its verdict per setting.
Its users (:mod:`microservo.cosim.vision.lk_native`, :mod:`microservo.cosim.microscope.render_native`) check
on seeded inputs that it gives their Python path's bits for a setting before they use it there, and keep
the Python path where it does not (or where no compiler is found).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import re
import tempfile
from pathlib import Path

from microservo.errors import BuildError
from microservo.fmus.build import CFLAGS, LIBS, cache_dir, cache_problem, compile_shared_library, find_compiler

__all__ = ["Kernel", "library_path", "load_library"]


def _sources(source: Path) -> list[Path]:
    """``source`` and the files it includes by ``#include "name"`` (beside it, transitively), in order."""
    out, todo = [], [Path(source)]
    while todo:
        path = todo.pop(0)
        if path in out:
            continue
        out.append(path)
        todo += [path.parent / name for name in _INCLUDE.findall(path.read_text(encoding="utf-8"))]
    return out


_INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"', re.MULTILINE)


def library_path(source: Path, compiler: str) -> Path:
    """Where the kernel built from ``source`` by ``compiler`` is cached (by a hash of both, the files it
    includes and the flags)."""
    h = hashlib.sha256()
    for path in _sources(source):
        h.update(path.read_bytes())
    h.update(" ".join((compiler, *CFLAGS, *LIBS)).encode())
    return cache_dir() / "kernels" / f"{Path(source).stem}-{h.hexdigest()[:16]}.so"


def load_library(source: Path, what: str) -> ctypes.CDLL:
    """The kernel of the C file ``source`` (built and cached when it is not, or not whole), loaded.

    Raises :class:`~microservo.errors.BuildError` (no compiler, or it failed) or :class:`OSError`.
    """
    source = Path(source)
    cc = find_compiler()
    path = library_path(source, cc)
    if cache_problem(path) is not None:  # not built, or truncated or changed: never loaded as it is
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".so", dir=path.parent)
        os.close(fd)
        fd, side = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".sha256", dir=path.parent)
        os.close(fd)
        try:
            compile_shared_library(source.parent, Path(tmp), cc, c_files=(source.name,), what=what)
            digest = hashlib.sha256(Path(tmp).read_bytes()).hexdigest()
            Path(side).write_text(f"{digest}  {path.name}\n", encoding="ascii")
            os.replace(side, path.with_name(path.name + ".sha256"))  # the checksum first, as the FMU cache
            os.replace(tmp, path)  # whole or not at all
        finally:
            for leftover in (tmp, side):
                if os.path.exists(leftover):
                    os.unlink(leftover)
    if cache_problem(path) is not None:  # pragma: no cover - another process replaced it meanwhile
        raise BuildError(f"{what}: the cached library {path} {cache_problem(path)}")
    return ctypes.CDLL(str(path))


def pointer(a):
    """A pointer to numpy array ``a``'s data for a ``c_void_p`` argument (a third of ``a.ctypes.data``'s cost;
    a read-only array, which ``from_buffer`` refuses, by ``a.ctypes.data`` without the refusal's exception)."""
    if a.flags.writeable:
        try:
            return ctypes.byref(ctypes.c_char.from_buffer(a))
        except (TypeError, ValueError):  # not a buffer ctypes takes (e.g. not contiguous)
            pass
    return a.ctypes.data


class Kernel:
    """The function ``symbol`` of the kernel built from ``source`` (:func:`load_library`), loaded on first
    use with its ``restype`` and ``argtypes``, and ``verdicts``: per setting, whether the kernel gives its
    Python path's bits there (each setting checked once per process)."""

    def __init__(self, source: Path, symbol: str, what: str, restype, argtypes: list):
        self.source, self.symbol, self.what = Path(source), symbol, what
        self._restype, self._argtypes = restype, argtypes
        self.fn = None
        self.error: str | None = None  # why it could not be built or loaded
        self.verdicts: dict = {}

    def load(self):
        """The function, or None when it cannot be built or loaded (:attr:`error` says why; tried once)."""
        if self.fn is None and self.error is None:
            try:
                fn = getattr(load_library(self.source, self.what), self.symbol)
                fn.restype, fn.argtypes = self._restype, self._argtypes
                self.fn = fn
            except (BuildError, OSError, AttributeError) as exc:
                self.error = f"{type(exc).__name__}: {exc}"
        return self.fn

    def status(self, what: str, fallback: str, key=None) -> str:
        """One line: whether the kernel is in use and for which settings (``what`` names them, ``key`` picks
        that part of a verdict's setting), or why not; ``fallback`` names the path taken where it is not."""
        if self.error is not None:
            return f"C kernel unavailable ({self.error}): {fallback}"
        if self.fn is None:
            return "C kernel not loaded yet"
        key = key or (lambda setting: setting)
        ok = sorted({key(s) for s, v in self.verdicts.items() if v})
        bad = sorted({key(s) for s, v in self.verdicts.items() if not v})
        return (f"C kernel in use for {what} {ok or 'none'}"
                + (f"; {fallback} for {what} {bad} (the kernel's results differed from it here)" if bad else ""))

    def usable(self, setting, agrees) -> bool:
        """Whether the kernel loads and ``agrees()`` (its bits equal to the Python path's) for ``setting``;
        the verdict is kept, so ``agrees`` runs once per setting."""
        got = self.verdicts.get(setting)
        if got is None:
            got = self.verdicts[setting] = self.load() is not None and bool(agrees())
        return got
