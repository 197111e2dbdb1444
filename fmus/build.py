"""Build FMI 2.0 / 3.0 Co-Simulation .fmu files from C sources with the machine's C compiler.

One path builds every FMU: the built-in StageServo (``fmus/src``, :func:`build_fmu`) and any
source folder of your own (:func:`build_from_sources`, e.g. ``examples/piezo_stage``). A
source folder holds its model description(s) (``*.xml`` whose root is ``fmiModelDescription``,
FMI 2.0 or 3.0), the C files they name (FMI 2.0: ``<SourceFiles>`` of ``<CoSimulation>``;
FMI 3.0: ``buildDescription.xml``; without a list, every ``*.c``) and their headers, either
beside the model description or in a ``sources/`` folder under it (an extracted source FMU).
The FMI headers of that version come from the installed fmpy unless the folder has its own.

The .fmu is compiled and cached by :mod:`microservo.native.build`: by a hash of everything that goes
into it (the model description, the sources, the FMI headers, the flags, the machine) and of the
compiler's identity and version, in ``~/.cache/microservo/fmus/`` (override with the environment
variable ``MICROSERVO_CACHE_DIR``). The cache is looked in before a compiler is looked for, so a
machine without one runs an FMU built before.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import sys
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path

import fmpy

from microservo.errors import BuildError, InputError
from microservo.native.build import (  # noqa: F401  (the compile step, re-exported for the FMU's users)
    CFLAGS,
    LIBS,
    cache_dir,
    cache_problem,
    cached_build,
    compile_shared_library,
    find_compiler,
    machine_tag,
)

MODEL_IDENTIFIER = "StageServo"
SRC_DIR = Path(__file__).resolve().parent / "src"
#: The StageServo's own files in ``fmus/src`` (all go into the .fmu's ``sources/``).
OUR_SOURCES = ("config.h", "defaults.h", "model.h", "model.c", "fmi2Functions.c")
#: The StageServo's C files, as its model description lists them.
C_FILES = ("model.c", "fmi2Functions.c")
#: The FMI headers of each major version, from fmpy's ``c-code`` folder.
FMI_HEADERS = {
    2: ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"),
    3: ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h"),
}
#: FMI 3.0 source list, in the folder and in the .fmu's ``sources/``.
BUILD_DESCRIPTION = "buildDescription.xml"


def binary_dir(fmi_major: int) -> str:
    """The ``binaries/`` folder fmpy loads from on this machine: FMI 2 ``linux64``, FMI 3 ``x86_64-linux``."""
    return fmpy.platform if fmi_major < 3 else fmpy.platform_tuple


def fmi_header_dir(fmi_major: int = 2) -> Path:
    """The FMI headers of ``fmi_major`` (2 or 3) shipped with the installed fmpy (``fmpy/c-code``)."""
    d = Path(fmpy.__file__).resolve().parent / "c-code"
    missing = [h for h in FMI_HEADERS[fmi_major] if not (d / h).is_file()]
    if missing:
        raise BuildError(f"fmpy at {d.parent} lacks the FMI {fmi_major}.0 headers {missing}; reinstall fmpy "
                         "(pip install fmpy)")
    return d


@dataclass(frozen=True)
class SourceFolder:
    """A source folder resolved for one FMI version (what :func:`build_from_sources` packages).

    Attributes
    ----------
    root : pathlib.Path
        The folder given.
    fmi_major : int
        2 or 3.
    model_description : pathlib.Path
        The model description of that version (packaged as ``modelDescription.xml``).
    model_identifier : str
        Of its ``<CoSimulation>``: the name of the shared library.
    c_files : tuple of str
        The C files to compile, relative to the sources.
    files : dict of str to pathlib.Path
        Name under the .fmu's ``sources/`` -> file on disk: the C files, every header, the FMI
        headers and (FMI 3.0) ``buildDescription.xml``.
    """

    root: Path
    fmi_major: int
    model_description: Path
    model_identifier: str
    c_files: tuple
    files: dict


def _model_descriptions(root: Path) -> dict[int, tuple[Path, ET.Element]]:
    """FMI major version -> (file, parsed root) of every model description in ``root``."""
    found: dict[int, tuple[Path, ET.Element]] = {}
    for path in sorted(root.glob("*.xml")):
        try:
            el = ET.parse(path).getroot()
        except ET.ParseError as exc:
            if "modelDescription" in path.name:
                raise InputError(f"{root}: {path.name} is not valid XML ({exc})") from None
            continue
        if el.tag != "fmiModelDescription":
            continue
        version = el.get("fmiVersion", "")
        major = version.split(".")[0]
        if major not in ("2", "3"):
            raise InputError(f"{root}: {path.name} has fmiVersion = {version!r}; allowed: FMI 2.0 or 3.0")
        if int(major) in found:
            raise InputError(f"{root}: two FMI {major}.0 model descriptions ({found[int(major)][0].name}, "
                             f"{path.name}); allowed: one per FMI version")
        found[int(major)] = (path, el)
    return found


def read_source_folder(src_dir: str | os.PathLike, fmi_version: int | None = None) -> SourceFolder:
    """The model description, C files and headers of the FMU source folder ``src_dir`` (module docstring).

    Parameters
    ----------
    src_dir : path
        The folder.
    fmi_version : {2, 3}, optional
        Which model description to build when the folder has both; default the FMI 2.0 one
        (or the only one).

    Raises
    ------
    InputError
        No such folder, no model description (of that version), no ``<CoSimulation>``, a
        listed source file that is missing.
    """
    root = Path(src_dir)
    if not root.is_dir():
        raise InputError(f"{src_dir}: no such folder; allowed: a folder with a modelDescription.xml and its C sources")
    mds = _model_descriptions(root)
    if not mds:
        raise InputError(f"{src_dir}: no model description (an .xml file with root fmiModelDescription, "
                         "fmiVersion 2.0 or 3.0)")
    if fmi_version is None:
        major = min(mds)
    elif fmi_version in mds:
        major = int(fmi_version)
    else:
        have = ", ".join(f"FMI {k}.0 ({p.name})" for k, (p, _) in sorted(mds.items()))
        raise InputError(f"{src_dir}: no FMI {fmi_version}.0 model description; the folder has {have}")
    md_path, el = mds[major]
    cs = el.find("CoSimulation")
    if cs is None or not cs.get("modelIdentifier"):
        raise InputError(f"{src_dir}: {md_path.name} has no <CoSimulation modelIdentifier=...>; allowed: a "
                         "co-simulation model description (only co-simulation FMUs are built)")
    ident = cs.get("modelIdentifier")
    src = root / "sources" if (root / "sources").is_dir() else root
    bd = src / BUILD_DESCRIPTION if (src / BUILD_DESCRIPTION).is_file() else None
    if major == 2:
        listed = [f.get("name") for f in cs.findall("SourceFiles/File")]
    elif bd is not None:
        listed = [f.get("name") for f in ET.parse(bd).getroot().iter("SourceFile")]
    else:
        listed = []
    c_files = tuple(listed) if listed else tuple(sorted(p.name for p in src.glob("*.c")))
    if not c_files:
        raise InputError(f"{src_dir}: no C files to compile ({md_path.name} lists none and the folder has no *.c)")
    missing = [c for c in c_files if not (src / c).is_file()]
    if missing:
        raise InputError(f"{src_dir}: {md_path.name} lists source file(s) {missing} that are not in {src}")
    files = {c: src / c for c in c_files}
    files.update({p.name: p for p in sorted(src.glob("*.h"))})
    hdr = None
    for name in FMI_HEADERS[major]:
        if name not in files:
            hdr = hdr or fmi_header_dir(major)
            files[name] = hdr / name
    if major == 3 and bd is not None:
        files[BUILD_DESCRIPTION] = bd
    return SourceFolder(root, major, md_path, ident, c_files, files)


def source_hash(folder: SourceFolder) -> str:
    """SHA-256 (hex, 16 characters) of the model description, the sources, the flags and the machine."""
    h = hashlib.sha256()
    for name, path in sorted(folder.files.items()):
        h.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(folder.model_description.read_bytes())
    h.update(" ".join((*CFLAGS, *LIBS, binary_dir(folder.fmi_major), machine_tag())).encode())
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


def _package(out: Path, folder: SourceFolder, compiler: list[str]) -> None:
    """Compile ``folder`` with ``compiler`` and write its .fmu to ``out``."""
    ident = folder.model_identifier
    with tempfile.TemporaryDirectory(prefix=f"{ident}-", dir=out.parent) as tmp:
        tmpdir = Path(tmp)
        srcdir = tmpdir / "sources"
        for name, path in folder.files.items():
            (srcdir / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, srcdir / name)
        so = compile_shared_library(srcdir, tmpdir / f"{ident}{fmpy.sharedLibraryExtension}", compiler,
                                    folder.c_files, what=f"{ident} ({folder.root})")
        with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.write(folder.model_description, "modelDescription.xml")
            zf.write(so, f"binaries/{binary_dir(folder.fmi_major)}/{so.name}")
            for name in sorted(folder.files):
                zf.write(srcdir / name, f"sources/{name}")


def build_from_sources(src_dir: str | os.PathLike, out: str | os.PathLike | None = None, *,
                       fmi_version: int | None = None, force: bool = False) -> Path:
    """Build (or take from the cache) the .fmu of an FMU source folder and return its path.

    Parameters
    ----------
    src_dir : path
        The source folder (module docstring).
    out : path, optional
        Also copy the .fmu there (atomically) and return that path; a directory gets
        ``<modelIdentifier>.fmu``.
    fmi_version : {2, 3}, optional
        Which of the folder's model descriptions to build (default: FMI 2.0, or the only one).
    force : bool
        Rebuild even when the cache holds this source hash.

    Raises
    ------
    InputError
        The folder is not an FMU source folder (:func:`read_source_folder`).
    BuildError
        Not Linux, no C compiler, missing FMI headers, or a compile error (the message says which).
    """
    if sys.platform != "linux":
        raise BuildError(f"building FMUs is supported on Linux only (this is {sys.platform})")
    folder = read_source_folder(src_dir, fmi_version)
    cached = cached_build(folder.model_identifier, source_hash(folder), ".fmu",
                          lambda out, cc: _package(out, folder, cc), what=f"the {folder.model_identifier} FMU",
                          force=force)
    if out is None:
        return cached
    out_path = Path(out).expanduser().resolve()
    if out_path.is_dir():
        out_path = out_path / f"{folder.model_identifier}.fmu"
    _atomic_copy(cached, out_path)
    return out_path


def fmu_file(path: str | os.PathLike) -> Path:
    """The .fmu that ``path`` names: a file is itself; an FMU source folder is built by
    :func:`build_from_sources` (through the cache, so only its first use compiles) from its FMI 3.0 model
    description, or its FMI 2.0 one when it has no other.

    Raises
    ------
    InputError
        A folder that is not an FMU source folder (:func:`read_source_folder`).
    BuildError
        As :func:`build_from_sources`.
    """
    p = Path(path)
    if not p.is_dir():
        return p
    versions = _model_descriptions(p)
    return build_from_sources(p, fmi_version=max(versions) if versions else None)


def build_fmu(out: str | os.PathLike | None = None, *, force: bool = False) -> Path:
    """Build (or take from the cache) the built-in StageServo .fmu from ``fmus/src`` and return its path.

    ``out`` and ``force`` as in :func:`build_from_sources`.
    """
    return build_from_sources(SRC_DIR, out, force=force)


def fmu_path() -> Path:
    """Path of the cached StageServo .fmu for the current sources, building it on first use."""
    return build_fmu()
