"""The one place that decides, once per process, which kernels run compiled and which run portable.

``MICROSERVO_NATIVE`` (read once, at the first question): ``auto`` (the default) uses each compiled
kernel that builds or is found in the cache (:mod:`microservo.native.build`) and the portable numpy/OpenCV
code for any that does not; ``off`` uses the portable code everywhere. The answer for a kernel does not
change during the process: :func:`function` loads it on the first question and keeps it, or keeps why not.

:func:`prepare` asks for every kernel at once, so that a command builds and loads them all before it
starts its clock (``microservo build`` does it alone); :func:`report` says, per kernel, which backend is in
use and why the compiled one is not.
"""
from __future__ import annotations

import ctypes
import os
import re
import threading
from dataclasses import dataclass
from pathlib import Path

from microservo.errors import BuildError, SetupError
from microservo.native import build

__all__ = ["ENV", "KERNELS", "MODES", "backend_of", "function", "library_path", "load", "mode", "prepare", "report", "source_files"]

ENV = "MICROSERVO_NATIVE"
MODES = ("auto", "off")
SRC_DIR = Path(__file__).resolve().parent / "src"


@dataclass(frozen=True)
class KernelSource:
    """A kernel: its C file under ``native/src`` and what it computes (for messages)."""

    source: str
    what: str


#: The kernels, by name: the C file each is built from (with the files it includes).
KERNELS = {
    "ssd_search": KernelSource("ssd_search.c", "the SSD search"),
    "lk_translation": KernelSource("lk_translation.c", "the Lucas-Kanade translation loop"),
    "track_step": KernelSource("track_step.c", "the tracker's frame step"),
    "render_windows": KernelSource("render_windows.c", "the camera's window render"),
    "frame_draws": KernelSource("frame_draws.c", "the camera's noise draws"),
    "fft_grid": KernelSource("fft_grid.c", "the fft focus measure's patch grid"),
    "fmi2_samples": KernelSource("fmi2_samples.c", "the FMU's per-frame sample loop"),
}

_INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"', re.MULTILINE)
_lock = threading.Lock()
_mode: str | None = None
_libraries: dict[tuple, ctypes.CDLL | str] = {}  # (name, defines) -> library, or why it is not in use


def source_files(name: str) -> list[Path]:
    """The kernel's C file and the files it includes by ``#include "name"`` (transitively), in order."""
    out, todo = [], [SRC_DIR / KERNELS[name].source]
    while todo:
        path = todo.pop(0)
        if path in out:
            continue
        out.append(path)
        todo += [path.parent / inc for inc in _INCLUDE.findall(path.read_text(encoding="utf-8"))]
    return out


def mode() -> str:
    """``auto`` or ``off``: ``$MICROSERVO_NATIVE`` as read at the first question of the process."""
    global _mode
    if _mode is None:
        value = os.environ.get(ENV, "auto").strip().lower() or "auto"
        if value not in MODES:
            raise SetupError(f"{ENV}={os.environ.get(ENV)!r} is not allowed; one of {', '.join(MODES)} is required "
                             "(auto: compiled kernels where they build, off: the portable code everywhere)")
        _mode = value
    return _mode


def _key(name: str, defines: tuple) -> str:
    import hashlib

    h = hashlib.sha256()
    for path in source_files(name):
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(" ".join((*build.CFLAGS, *build.LIBS, *defines, build.machine_tag())).encode())
    return h.hexdigest()[:16]


def library_path(name: str, defines: tuple = ()) -> Path:
    """The kernel ``name`` built (or found in the cache) with the preprocessor ``defines``: its path.

    Raises :class:`~microservo.errors.BuildError` when it can be neither found nor built."""
    files = source_files(name)
    what = f"the {name} kernel ({KERNELS[name].what})"

    def make(out: Path, cc: list[str]) -> None:
        build.compile_shared_library(files[0].parent, out, cc, c_files=(files[0].name,), what=what, defines=defines)

    stem = name + ("-" + "-".join(d.lower().replace("=", "") for d in defines) if defines else "")
    return build.cached_build(stem, _key(name, defines), ".so", make, what=what, subdir="kernels",
                              check=build.foreign_library)


def load(name: str, defines: tuple = ()) -> ctypes.CDLL:
    """The kernel ``name``'s library, built or taken from the cache and loaded (not kept: :func:`function`
    is the process's choice). Raises BuildError or OSError."""
    return ctypes.CDLL(str(library_path(name, defines)))


def _library(name: str) -> ctypes.CDLL | str:
    """The kernel's loaded library, or why the portable code runs instead (decided once and kept)."""
    with _lock:
        lib = _libraries.get((name, ()))
        if lib is None:
            if mode() == "off":
                lib = f"{ENV}=off"
            else:
                try:
                    lib = load(name)
                except (BuildError, OSError) as exc:
                    short = ("no C compiler, and not in the cache" if build.compiler_command() is None
                             else str(exc).splitlines()[0])
                    lib = f"{short}\n{type(exc).__name__}: {exc}"  # report() says the first line
            _libraries[(name, ())] = lib
    return lib


def function(name: str, symbol: str, restype, argtypes) -> ctypes._CFuncPtr | None:
    """The compiled function ``symbol`` of kernel ``name`` (a new function object with this ``restype`` and
    ``argtypes``) when the compiled backend is in use for it, else None (the caller runs its portable code).
    Decided at the first question and kept for the process."""
    lib = _library(name)
    if isinstance(lib, str):
        return None
    fn = lib[symbol]
    fn.restype, fn.argtypes = restype, argtypes
    return fn


def prepare() -> dict[str, str]:
    """Build or load every kernel now (before a command's clock starts): :func:`report`."""
    for name in KERNELS:
        _library(name)
    return report()


def report() -> dict[str, str]:
    """Per kernel: ``"compiled"`` when its compiled backend is in use, ``"portable (why)"`` when not, or
    ``"not decided yet"`` when nothing has asked for it in this process."""
    out = {}
    for name in KERNELS:
        lib = _libraries.get((name, ()))
        if lib is None:
            out[name] = "not decided yet"
        elif isinstance(lib, str):
            out[name] = f"portable ({lib.splitlines()[0]})"
        else:
            out[name] = "compiled"
    return out


def backend_of(name: str) -> str:
    """``"compiled"`` or ``"portable"`` for kernel ``name`` (deciding it now if nothing has)."""
    return "portable" if isinstance(_library(name), str) else "compiled"
