"""Scene rasters kept on disk, so that a new process (a repeated ``microservo run``, each worker of
``paper`` or a sweep) does not rasterize the same window of the same scene again.

Rasterizing the field of view is most of a short run's set-up (about 0.25 s for the default
100X window of 1664 x 1984 samples); reading it back costs about 20 ms. Only scenes with a
:meth:`microservo.cosim.microscope.scene.Scene.cache_key` (the procedural ones, whose raster is a
pure function of that key and the grid asked for) are kept, and only rasters of at least
:data:`MIN_SAMPLES` samples (a smaller one costs less to compute than a file).

An entry is two files in ``$MICROSERVO_CACHE_DIR/rasters`` (default ``~/.cache/microservo/rasters``):

* ``<key>.npy``: one float32 array ``(1, rows, columns)`` holding the reflectance, or
  ``(2, rows, columns)`` holding the reflectance and the height (metres);
* ``<key>.sha256``: the SHA-256 of the whole ``.npy`` file, written after it.

Both are written atomically (a temporary file moved into place). An entry is used only if its
``.npy`` file hashes to its ``.sha256``, parses, and has the shape and dtype asked for; anything
else (a missing, truncated or spoiled file) is a miss: the raster is computed again and the entry
rewritten. Entries of the same key written by two processes at once hold the same bytes (the
raster is deterministic), so any mix of the two files is consistent. The folder is kept under
:data:`MAX_BYTES`: after a write, the least recently used entries (file times, refreshed on a hit)
are removed.

The key is the SHA-256 of: the scene's class, its ``cache_key()`` and the grid (spacing, origin,
shape; floats by their exact ``repr``), microservo's sources
(:func:`microservo.cosim.code_version.code_hash`), and the versions of numpy and OpenCV and the
machine's architecture and CPU features OpenCV dispatches on (a raster is computed with their
float arithmetic), so that another scene, grid, code or library is another key.
"""
from __future__ import annotations

import functools
import hashlib
import io
import math
import os
import platform
from pathlib import Path

import cv2
import numpy as np

from microservo.cosim.code_version import code_hash
from microservo.cosim.output.files import atomic_write_bytes

#: Rasters smaller than this many samples are not written to disk.
MIN_SAMPLES = 1 << 16
#: The most bytes the folder holds after a write (least recently used entries removed first).
MAX_BYTES = 1 << 29


def cache_dir() -> Path:
    """``$MICROSERVO_CACHE_DIR/rasters`` or ``~/.cache/microservo/rasters``."""
    env = os.environ.get("MICROSERVO_CACHE_DIR")
    return (Path(env).expanduser() if env else Path.home() / ".cache" / "microservo") / "rasters"


@functools.cache
def _platform() -> str:
    """The libraries and the machine a raster's float arithmetic depends on (module docstring)."""
    features = "".join("1" if cv2.checkHardwareSupport(i) else "0" for i in range(1, 400))
    return f"numpy {np.__version__}; opencv {cv2.__version__}; {platform.machine()}; {features}"


def raster_key(scene_type: type, scene_key, pixel_m, origin_m, shape) -> str:
    """The cache key (64 hex digits) of the raster of a ``scene_type`` scene whose ``cache_key()`` is
    ``scene_key`` on the grid ``pixel_m``, ``origin_m``, ``shape`` (module docstring)."""
    grid = (tuple(float(v) for v in pixel_m), tuple(float(v) for v in origin_m), tuple(int(v) for v in shape))
    h = hashlib.sha256(code_hash().encode())
    h.update(f"\0{_platform()}\0{scene_type.__module__}.{scene_type.__qualname__}\0{scene_key!r}\0{grid!r}".encode())
    return h.hexdigest()


def load(key: str, shape) -> tuple[np.ndarray, np.ndarray | None] | None:
    """The raster kept under ``key``, ``(reflectance, height or None)``, float32 of ``shape``
    (rows, columns), or None when there is no valid entry (module docstring). The arrays are
    writable, as computed ones are."""
    path = cache_dir() / f"{key}.npy"
    try:
        want = (cache_dir() / f"{key}.sha256").read_text(encoding="ascii").strip()
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0
            layers, fortran, dtype = read_header(fh)
            offset = fh.tell()
            size = os.fstat(fh.fileno()).st_size
            fh.seek(0)
            data = bytearray(size)  # writable memory for the arrays, read once
            got = fh.readinto(data)
    except (OSError, ValueError, EOFError):
        return None
    if got != size or hashlib.sha256(data).hexdigest() != want:
        return None
    if dtype != np.float32 or fortran or len(layers) != 3 or layers[0] not in (1, 2) or \
            layers[1:] != tuple(int(v) for v in shape) or offset + 4 * math.prod(layers) != size:
        return None
    arr = np.frombuffer(data, np.float32, math.prod(layers), offset).reshape(layers)
    try:
        os.utime(path)  # recently used (module docstring)
    except OSError:
        pass
    return arr[0], (arr[1] if len(arr) == 2 else None)


def store(key: str, reflectance: np.ndarray, height: np.ndarray | None) -> None:
    """Keep a raster under ``key`` (float32 arrays of one shape); a folder that cannot be written is
    left alone (the next process computes the raster again)."""
    if reflectance.size < MIN_SAMPLES:
        return
    layers = [reflectance] if height is None else [reflectance, height]
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.stack(layers).astype(np.float32, copy=False), allow_pickle=False)
    data = buf.getvalue()
    folder = cache_dir()
    try:
        atomic_write_bytes(folder / f"{key}.npy", data)
        atomic_write_bytes(folder / f"{key}.sha256", (hashlib.sha256(data).hexdigest() + "\n").encode("ascii"))
        prune(folder, MAX_BYTES)
    except OSError:
        pass


def prune(folder: Path, max_bytes: int) -> None:
    """Remove the least recently used entries of ``folder`` until its ``.npy`` files hold at most ``max_bytes``."""
    entries = []
    for p in folder.glob("*.npy"):
        if p.name.startswith("."):
            continue  # another process's file being written
        try:
            st = p.stat()
        except OSError:
            continue
        entries.append((st.st_mtime, st.st_size, p))
    total = sum(size for _, size, _ in entries)
    for _, size, p in sorted(entries, key=lambda e: e[0]):
        if total <= max_bytes:
            break
        p.with_suffix(".sha256").unlink(missing_ok=True)
        p.unlink(missing_ok=True)
        total -= size
