"""Compile C with the machine's compiler and cache the result by source, machine and compiler.

Every compiled part of microservo (the stage FMU, any FMU source folder of a user's, the kernels of
:mod:`microservo.native`) is built here, by :func:`compile_shared_library`, and cached by
:func:`cached_build` under :func:`cache_dir` (``$MICROSERVO_CACHE_DIR``, else ``~/.cache/microservo/fmus``).

A cached file's name holds a hash of what went into it (its sources, the flags, the architecture and the
platform: :func:`machine_tag`) and a hash of the compiler's identity and version (its command line and the
first line of ``--version``). The cache is looked in before any compiler is looked for: a machine without
a compiler runs from what an earlier build (or another machine of the same kind, sharing the cache) left
there. A file is loaded only when its SHA-256 is the one written beside it and, for a shared library, its
ELF header names this machine's class, byte order and architecture; anything else is rebuilt where a
compiler is found, or refused with a message saying why (a truncated or foreign library crashes the process
that maps it). Files are written under temporary names and moved into place, readable by the group, so two
processes building at once end with one whole file and a group can share a cache.

``$CC`` is honoured as a command line (``CC="ccache gcc"``, ``CC="gcc -O0"``: its words come before the
project's flags, so later flags of the project's win where they conflict).
"""
from __future__ import annotations

import functools
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Callable

from microservo.errors import BuildError, CacheRepairedWarning

__all__ = ["CFLAGS", "LIBS", "NO_COMPILER_HELP", "cache_dir", "cache_problem", "cached_build", "compile_shared_library",
           "compiler_command", "compiler_identity", "find_compiler", "machine_tag", "sha256_file"]

CFLAGS = ("-std=c99", "-O2", "-shared", "-fPIC", "-fvisibility=default")
LIBS = ("-lm",)

#: What a user without a compiler is told: what to install, and what runs without it.
NO_COMPILER_HELP = (
    "install a C compiler (e.g. `apt-get install gcc` on Debian/Ubuntu, `dnf install gcc`, or Xcode's command "
    "line tools), or point $CC at one, then run `microservo build`. Without one: `--help`, `--version`, "
    "`analyze`, `design`, `report` of existing results and the commands' input checks run, and so does a run "
    "whose stage is your own prebuilt FMU ([stage] fmu = ...), with the kernels' portable code")


#: The files this process built (their paths), in order: what a command reports having compiled.
BUILT: list[Path] = []


def cache_dir() -> Path:
    """Directory of built files: ``$MICROSERVO_CACHE_DIR`` or ``~/.cache/microservo/fmus``."""
    env = os.environ.get("MICROSERVO_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "microservo" / "fmus"


def machine_tag() -> str:
    """This machine's architecture and platform as a cache key reads them, e.g. ``x86_64-linux``."""
    return f"{platform.machine() or 'unknown'}-{sys.platform}"


def compiler_command() -> list[str] | None:
    """The C compiler's command line: ``$CC`` split as a shell would (its first word found on PATH), else
    ``cc``, else ``gcc``; None when there is none."""
    env = os.environ.get("CC", "").strip()
    if env:
        words = shlex.split(env)
        path = shutil.which(words[0])
        return [path, *words[1:]] if path else None
    for name in ("cc", "gcc"):
        path = shutil.which(name)
        if path:
            return [path]
    return None


def find_compiler() -> list[str]:
    """:func:`compiler_command`, or :class:`~microservo.errors.BuildError` saying what to install."""
    cmd = compiler_command()
    if cmd is None:
        env = os.environ.get("CC", "").strip()
        looked = f"$CC={env!r} is not on PATH" if env else "no cc or gcc on PATH and $CC is not set"
        raise BuildError(f"no C compiler found ({looked}); {NO_COMPILER_HELP}")
    return cmd


@functools.lru_cache(maxsize=None)
def _identity(cmd: tuple) -> str:
    try:
        proc = subprocess.run([*cmd, "--version"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise BuildError(f"the C compiler {' '.join(cmd)} does not run ({exc}); {NO_COMPILER_HELP}") from None
    first = (proc.stdout or proc.stderr).strip().splitlines()
    return f"{' '.join(cmd)} :: {first[0] if first else 'unknown version'}"


def compiler_identity(cmd: list[str]) -> str:
    """The compiler's command line and the first line of its ``--version`` (asked once per process)."""
    return _identity(tuple(cmd))


def sha256_file(path: Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def cache_problem(path: Path) -> str | None:
    """What is wrong with a cached file, or None: it must be a file whose SHA-256 is the one written beside
    it when it was built (a truncated, emptied or replaced file fails)."""
    if not path.exists() and not path.is_symlink():
        return "not built yet"
    if not path.is_file():
        return "is not a file"
    try:
        expected = _sidecar(path).read_text(encoding="ascii").split()[0]
    except (OSError, UnicodeDecodeError, IndexError):
        return "has no checksum beside it"
    if sha256_file(path) != expected:
        return "does not match its checksum (truncated or changed)"
    return None


_ELF_MACHINES = {3: "x86", 62: "x86_64", 40: "arm", 183: "aarch64", 243: "riscv", 20: "ppc", 21: "ppc64", 22: "s390"}


def _elf_header(path: Path) -> tuple[int, int, int] | None:
    """(class, byte order, machine) of an ELF file, or None when it is not one."""
    try:
        with open(path, "rb") as f:
            head = f.read(20)
    except OSError:
        return None
    if len(head) < 20 or head[:4] != b"\x7fELF":
        return None
    order = "little" if head[5] == 1 else "big"
    return head[4], head[5], int.from_bytes(head[18:20], order)


def foreign_library(path: Path) -> str | None:
    """Why the shared library ``path`` cannot be loaded on this machine (not ELF, another class, byte order or
    architecture than this Python's own executable), or None. Off Linux, None."""
    if not sys.platform.startswith("linux"):
        return None
    ours = _elf_header(Path(sys.executable).resolve()) or _elf_header(Path("/proc/self/exe"))
    theirs = _elf_header(path)
    if theirs is None:
        return "is not an ELF shared library"
    if ours is not None and theirs != ours:
        arch = _ELF_MACHINES.get(theirs[2], f"ELF machine {theirs[2]}")
        bits = {1: 32, 2: 64}.get(theirs[0], "?")
        return f"was built for another machine ({arch}, {bits}-bit), not this {platform.machine()}"
    return None


def group_readable(path: Path) -> None:
    """Give ``path`` the permissions of a new file under the umask, and read access for the group."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, (0o666 & ~mask) | 0o040)


def compile_shared_library(source_dir: Path, out: Path, compiler: list[str] | None = None, c_files=(),
                           what: str = "a C library", defines: tuple = ()) -> Path:
    """Compile ``c_files`` in ``source_dir`` (which holds every header) to the shared library ``out``.

    ``compiler`` is a command line (:func:`find_compiler` by default); ``defines`` are ``NAME`` or
    ``NAME=VALUE`` preprocessor definitions."""
    cc = list(compiler or find_compiler())
    cmd = [*cc, *CFLAGS, *(f"-D{d}" for d in defines), f"-I{source_dir}",
           *(str(Path(source_dir) / c) for c in c_files), "-o", str(out), *LIBS]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True)
    except OSError as exc:
        raise BuildError(f"compiling {what} failed: {' '.join(cmd)} could not run ({exc})") from None
    if proc.returncode != 0:
        raise BuildError(f"compiling {what} failed ({' '.join(cmd)}):\n{proc.stderr.strip()}")
    return out


def _write_whole(target: Path, make: Callable[[Path], None]) -> None:
    """``make(tmp)`` writes the file at a temporary path beside ``target``; its checksum, then the file, are
    moved into place (a reader that sees the file can check it)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, part = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    fd, side = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".sha256", dir=target.parent)
    os.close(fd)
    try:
        make(Path(part))
        Path(side).write_text(f"{sha256_file(Path(part))}  {target.name}\n", encoding="ascii")
        group_readable(Path(side))
        group_readable(Path(part))
        os.replace(side, _sidecar(target))
        os.replace(part, target)
    finally:
        for leftover in (part, side):
            if os.path.exists(leftover):
                os.unlink(leftover)


def cached_build(stem: str, key: str, suffix: str, make: Callable[[Path, list[str]], None], *, what: str,
                 subdir: str = "", check: Callable[[Path], str | None] | None = None, force: bool = False) -> Path:
    """The cached file ``{stem}-{key}-{compiler hash}{suffix}`` (module docstring), built by
    ``make(path, compiler)`` where it is missing or not whole.

    ``key`` must already hold the sources, flags and :func:`machine_tag`. ``check(path)`` names what makes a
    whole file unusable here (e.g. :func:`foreign_library`), or None. Without a compiler, any whole and
    usable build of ``key`` in the cache is taken (the newest); with one, the build of that compiler.

    Raises :class:`~microservo.errors.BuildError`: no usable build and no compiler, or the compile failed.
    """
    folder = cache_dir() / subdir if subdir else cache_dir()
    check = check or (lambda path: None)

    def problem(path: Path) -> str | None:
        return cache_problem(path) or check(path)

    cmd = compiler_command()
    if cmd is None:
        found = sorted(folder.glob(f"{stem}-{key}-*{suffix}"), key=lambda p: p.stat().st_mtime, reverse=True)
        refused = []
        for path in found:
            why = problem(path)
            if why is None and not force:
                return path
            refused.append(f"{path} {why or 'is to be rebuilt'}")
        detail = f" ({'; '.join(refused)})" if refused else ""
        raise BuildError(f"{what} is not built for this machine{detail} and no C compiler is found; "
                         f"{NO_COMPILER_HELP}")
    ident = hashlib.sha256(compiler_identity(cmd).encode()).hexdigest()[:8]
    target = folder / f"{stem}-{key}-{ident}{suffix}"
    why = None if force else problem(target)
    if force or why is not None:
        if why is not None and why != "not built yet":
            warnings.warn(f"the cached {target.name} {why}; rebuilt from its sources", CacheRepairedWarning,
                          stacklevel=3)
        if target.is_dir() and not target.is_symlink():  # what a damaged cache may hold at the name
            shutil.rmtree(target, ignore_errors=True)
        elif target.is_symlink():
            target.unlink()
        _write_whole(target, lambda tmp: make(tmp, cmd))
        BUILT.append(target)
        late = problem(target)
        if late is not None:  # pragma: no cover - another process replaced it meanwhile, or the compiler lies
            raise BuildError(f"{what}: the library just built at {target} {late}")
    return target
