"""Build the StageServo FMI 2.0 Co-Simulation .fmu from ``fmus/src`` with the machine's C compiler.

The .fmu is cached by a hash of everything that goes into it (our sources, the FMI
headers taken from the installed fmpy, the compiler and its flags) in
``~/.cache/microservo/fmus/`` (override with the environment variable
``MICROSERVO_CACHE_DIR``).  Files are written to a temporary name in the target
directory and moved into place with ``os.replace``, so two processes building at
once both end with a whole, identical file.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import fmpy

from microservo.errors import BuildError

MODEL_IDENTIFIER = "StageServo"
SRC_DIR = Path(__file__).resolve().parent / "src"
OUR_SOURCES = ("config.h", "defaults.h", "model.h", "model.c", "fmi2Functions.c")
C_FILES = ("model.c", "fmi2Functions.c")
FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
CFLAGS = ("-std=c99", "-O2", "-shared", "-fPIC", "-fvisibility=default")
LIBS = ("-lm",)
PLATFORM = "linux64"


def cache_dir() -> Path:
    """Directory of built FMUs: ``$MICROSERVO_CACHE_DIR`` or ``~/.cache/microservo/fmus``."""
    env = os.environ.get("MICROSERVO_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "microservo" / "fmus"


def fmi_header_dir() -> Path:
    """The FMI 2.0 headers shipped with the installed fmpy (``fmpy/c-code``)."""
    d = Path(fmpy.__file__).resolve().parent / "c-code"
    missing = [h for h in FMI_HEADERS if not (d / h).is_file()]
    if missing:
        raise BuildError(f"fmpy at {d.parent} lacks the FMI 2.0 headers {missing}; reinstall fmpy (pip install fmpy)")
    return d


def find_compiler() -> str:
    """Path of the C compiler: ``$CC``, else ``cc``, else ``gcc``."""
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name:
            path = shutil.which(name)
            if path:
                return path
    raise BuildError(
        "no C compiler found (looked for $CC, cc, gcc on PATH); the StageServo FMU is built from source: "
        "install one, e.g. `apt-get install gcc` (Debian/Ubuntu), then run `microservo fmu build`"
    )


def _source_files() -> dict[str, Path]:
    """Archive name (under ``sources/``) -> file on disk, ours and the FMI headers."""
    files = {name: SRC_DIR / name for name in OUR_SOURCES}
    hdr = fmi_header_dir()
    files.update({name: hdr / name for name in FMI_HEADERS})
    return files


def source_hash(compiler: str | None = None) -> str:
    """SHA-256 (hex, 16 characters) of the sources, modelDescription.xml, compiler and flags."""
    h = hashlib.sha256()
    for name, path in sorted(_source_files().items()):
        h.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    h.update((SRC_DIR / "modelDescription.xml").read_bytes())
    h.update(" ".join((compiler or "", *CFLAGS, *LIBS, PLATFORM)).encode())
    return h.hexdigest()[:16]


def _atomic_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".tmp", dir=dst.parent)
    try:
        with os.fdopen(fd, "wb") as out, open(src, "rb") as inp:
            shutil.copyfileobj(inp, out)
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # mkstemp makes 0600; a built .fmu gets the usual permissions
        os.replace(tmp, dst)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def compile_shared_library(source_dir: Path, out: Path, compiler: str | None = None) -> Path:
    """Compile ``model.c`` and ``fmi2Functions.c`` in ``source_dir`` (which holds every header) to ``out``."""
    cc = compiler or find_compiler()
    cmd = [cc, *CFLAGS, f"-I{source_dir}", *(str(source_dir / c) for c in C_FILES), "-o", str(out), *LIBS]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise BuildError(f"compiling the StageServo FMU failed ({' '.join(cmd)}):\n{proc.stderr.strip()}")
    return out


def _build_into(target: Path, compiler: str) -> None:
    files = _source_files()
    with tempfile.TemporaryDirectory(prefix="stageservo-", dir=target.parent) as tmp:
        tmpdir = Path(tmp)
        srcdir = tmpdir / "sources"
        srcdir.mkdir()
        for name, path in files.items():
            shutil.copyfile(path, srcdir / name)
        so = compile_shared_library(srcdir, tmpdir / f"{MODEL_IDENTIFIER}.so", compiler)
        zpath = tmpdir / "out.fmu"
        with zipfile.ZipFile(zpath, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.write(SRC_DIR / "modelDescription.xml", "modelDescription.xml")
            zf.write(so, f"binaries/{PLATFORM}/{MODEL_IDENTIFIER}.so")
            for name in sorted(files):
                zf.write(srcdir / name, f"sources/{name}")
        fd, part = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        os.close(fd)
        shutil.move(str(zpath), part)
        os.replace(part, target)


def build_fmu(out: str | os.PathLike | None = None, *, force: bool = False) -> Path:
    """Build (or take from the cache) the StageServo .fmu and return its path.

    Parameters
    ----------
    out : path, optional
        Also copy the .fmu there (atomically) and return that path.
    force : bool
        Rebuild even when the cache holds this source hash.

    Raises
    ------
    BuildError
        No C compiler, missing FMI headers, or a compile error (message says which).
    """
    if sys.platform != "linux":
        raise BuildError(f"building the StageServo FMU is supported on Linux only (this is {sys.platform})")
    compiler = find_compiler()
    cdir = cache_dir()
    cdir.mkdir(parents=True, exist_ok=True)
    cached = cdir / f"{MODEL_IDENTIFIER}-{source_hash(compiler)}.fmu"
    if force or not cached.is_file():
        _build_into(cached, compiler)
    if out is None:
        return cached
    out_path = Path(out).expanduser().resolve()
    if out_path.is_dir():
        out_path = out_path / f"{MODEL_IDENTIFIER}.fmu"
    _atomic_copy(cached, out_path)
    return out_path


def fmu_path() -> Path:
    """Path of the cached .fmu for the current sources, building it on first use."""
    return build_fmu()
