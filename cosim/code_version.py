"""The version of microservo's own code as a hash of its sources: the part of every on-disk cache key
(the run's preflight, scene rasters) that makes another version of the code a new key."""
from __future__ import annotations

import functools
import hashlib
from pathlib import Path

#: The package folders and file suffixes whose content is part of the hash.
SOURCE_PACKAGES = ("fmus", "controllers", "cosim", "analysis")
SOURCE_SUFFIXES = (".py", ".c", ".h", ".xml")
_PACKAGE = Path(__file__).resolve().parent.parent


@functools.cache
def code_hash() -> str:
    """SHA-256 of microservo's sources (the package's .py, and the FMU's C sources and model description)."""
    h = hashlib.sha256()
    files = list(_PACKAGE.glob("*.py"))
    for sub in SOURCE_PACKAGES:
        files += [p for p in (_PACKAGE / sub).rglob("*") if p.suffix in SOURCE_SUFFIXES and p.is_file()]
    for p in sorted(files):
        h.update(str(p.relative_to(_PACKAGE)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()
