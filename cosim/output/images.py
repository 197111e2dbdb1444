"""Reading and writing image sequences: a folder of images or a multi-page TIFF.

Public API
----------
read_frames(path) -> list[np.ndarray]
    Frames of a recorded sequence, 2-D grey arrays in their file's dtype.
read_image(path) -> np.ndarray
    One 2-D grey image (the first page of a TIFF).
write_image(path, image), write_frames(path, frames)
    PNG or TIFF, written atomically (temporary file in the same folder, then os.replace).
to_unit_float(image) -> np.ndarray
    float32 in [0, 1] by the dtype's full scale.

Frames of a folder are the folder's image files (.png, .tif, .tiff, .bmp, .jpg,
.jpeg, .pgm, .ppm) in file-name order, compared naturally (digit runs as numbers,
so ``f2.png`` precedes ``f10.png``; zero-padded names sort the same either way);
other files and hidden files are ignored. Colour images are converted to grey
(ITU-R BT.601 luma, OpenCV's weights). All frames must have one size and dtype.
"""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import tifffile

from microservo.cosim.output.files import atomic_write_with
from microservo.errors import InputError

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg", ".pgm", ".ppm")
_TIFF = (".tif", ".tiff")


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _to_grey(arr: np.ndarray, path: Path, bgr: bool) -> np.ndarray:
    if arr.ndim == 2:
        return arr
    if arr.ndim == 3 and arr.shape[2] in (3, 4):
        if arr.dtype not in (np.uint8, np.uint16, np.float32):
            arr = arr.astype(np.float32)
        code = {(3, True): cv2.COLOR_BGR2GRAY, (4, True): cv2.COLOR_BGRA2GRAY,
                (3, False): cv2.COLOR_RGB2GRAY, (4, False): cv2.COLOR_RGBA2GRAY}[(arr.shape[2], bgr)]
        return cv2.cvtColor(np.ascontiguousarray(arr), code)
    raise InputError(f"{path}: image of shape {arr.shape} is not allowed; it must be grey (H, W) or colour "
                       "(H, W, 3|4)")


def _read_tiff_pages(path: Path) -> list[np.ndarray]:
    try:
        with tifffile.TiffFile(path) as tif:
            pages = [p.asarray() for p in tif.pages]
    except Exception as exc:  # tifffile raises many types for a corrupt file
        raise InputError(f"{path}: cannot be read as a TIFF ({exc})") from None
    frames = []
    for page in pages:
        if page.ndim == 3 and page.shape[2] not in (3, 4):  # a stack stored in one page: (N, H, W)
            frames.extend(page[i] for i in range(page.shape[0]))
        else:
            frames.append(_to_grey(page, path, bgr=False))
    if not frames:
        raise InputError(f"{path}: the TIFF holds no pages")
    return frames


def _read_other(path: Path) -> np.ndarray:
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror})") from None
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise InputError(f"{path}: cannot be decoded as an image (corrupt or not a {path.suffix} file)")
    return _to_grey(img, path, bgr=True)


def read_image(path) -> np.ndarray:
    """One grey image (2-D, file dtype); for a TIFF its first page."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such image file")
    return _read_tiff_pages(p)[0] if p.suffix.lower() in _TIFF else _read_other(p)


def _check_same(frames: list[np.ndarray], names: list[str]) -> None:
    ref = frames[0]
    for f, n in zip(frames, names):
        if f.shape != ref.shape:
            raise InputError(f"{n}: frame size {f.shape[1]}×{f.shape[0]} px differs from {names[0]}'s "
                               f"{ref.shape[1]}×{ref.shape[0]} px; all frames must have one size")
        if f.dtype != ref.dtype:
            raise InputError(f"{n}: pixel type {f.dtype} differs from {names[0]}'s {ref.dtype}; "
                               "all frames must have one pixel type")


def read_frames(path) -> list[np.ndarray]:
    """Frames of a recorded sequence: a folder of images, a multi-page TIFF, or one image file.

    Parameters
    ----------
    path : str or Path
        A folder (its image files in natural file-name order), a ``.tif``/``.tiff``
        file (its pages in order), or a single image file (one frame).

    Returns
    -------
    list of ndarray
        2-D grey frames, all of one shape and dtype; frame 0 is the first.

    Raises
    ------
    InputError
        Missing path, a folder without image files, a file that cannot be decoded,
        or frames of mixed size or pixel type.
    """
    p = Path(path)
    if p.is_dir():
        files = sorted((f for f in p.iterdir() if f.is_file() and not f.name.startswith(".")
                        and f.suffix.lower() in IMAGE_SUFFIXES), key=lambda f: _natural_key(f.name))
        if not files:
            raise InputError(f"{p}: the folder holds no image files ({', '.join(IMAGE_SUFFIXES)})")
        frames, names = [], []
        for f in files:
            pages = _read_tiff_pages(f) if f.suffix.lower() in _TIFF else [_read_other(f)]
            frames.extend(pages)
            names.extend([f.name] if len(pages) == 1 else [f"{f.name} page {i}" for i in range(len(pages))])
    elif p.is_file():
        frames = _read_tiff_pages(p) if p.suffix.lower() in _TIFF else [_read_other(p)]
        names = [f"{p.name} page {i}" for i in range(len(frames))]
    else:
        raise InputError(f"{p}: no such file or folder; give a folder of images or a multi-page TIFF")
    _check_same(frames, names)
    return frames


def to_unit_float(image: np.ndarray) -> np.ndarray:
    """float32 in [0, 1]: integer images divided by their dtype's maximum; float images must be in [0, 1]."""
    a = np.asarray(image)
    if np.issubdtype(a.dtype, np.integer):
        return a.astype(np.float32) / np.float32(np.iinfo(a.dtype).max)
    a = a.astype(np.float32)
    if not np.all(np.isfinite(a)) or a.min() < 0 or a.max() > 1:
        raise InputError("float image values are not allowed outside [0, 1]; scale the image first")
    return a


def _check_image(image, what: str) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim != 2 or a.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{what} of shape {a.shape} and dtype {a.dtype} is not allowed; it must be a 2-D "
                           "uint8 or uint16 image")
    return a


def write_image(path, image) -> Path:
    """Write one 2-D uint8/uint16 image as PNG or TIFF (by suffix), atomically. Returns the path."""
    p = Path(path)
    a = _check_image(image, "image")
    suffix = p.suffix.lower()
    if suffix in _TIFF:
        atomic_write_with(p, lambda tmp: tifffile.imwrite(tmp, a))
    elif suffix == ".png":
        ok, buf = cv2.imencode(".png", a)
        if not ok:
            raise InputError(f"{p}: PNG encoding failed")
        atomic_write_with(p, lambda tmp: buf.tofile(tmp))
    else:
        raise InputError(f"{p}: suffix {p.suffix!r} is not allowed; use .png, .tif or .tiff")
    return p


def write_frames(path, frames, prefix: str = "frame_") -> Path:
    """Write a sequence: a ``.tif``/``.tiff`` path gets one multi-page TIFF; any other path is a
    folder that gets ``<prefix>00000.png``, ``<prefix>00001.png``, ... Each file is written atomically."""
    p = Path(path)
    arrs = [_check_image(f, f"frame {i}") for i, f in enumerate(frames)]
    if not arrs:
        raise InputError("frames is empty; give at least one frame")
    _check_same(arrs, [f"frame {i}" for i in range(len(arrs))])
    if p.suffix.lower() in _TIFF:
        def write(tmp):
            with tifffile.TiffWriter(tmp) as tw:
                for a in arrs:
                    tw.write(a, contiguous=False)
        atomic_write_with(p, write)
    else:
        p.mkdir(parents=True, exist_ok=True)
        for i, a in enumerate(arrs):
            write_image(p / f"{prefix}{i:05d}.png", a)
    return p


def read_z_list_um(path) -> np.ndarray:
    """Numbers (µm) from a text file: one per line or separated by commas/whitespace; '#' comments."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise InputError(f"--z-list {path}: cannot be read ({exc.strerror or exc})") from None
    values = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].replace(",", " ")
        for tok in line.split():
            try:
                values.append(float(tok))
            except ValueError:
                raise InputError(f"--z-list {path}: line {n}: {tok!r} is not a number (z in µm)") from None
    if not values:
        raise InputError(f"--z-list {path}: holds no z values")
    return np.asarray(values, dtype=float)


def to_grey(frame: np.ndarray, k: int = 0) -> np.ndarray:
    """A grey (H, W) view of frame ``k``: RGB(A) converted, a single channel squeezed, grey as is."""
    f = np.asarray(frame)
    if f.ndim == 3 and f.shape[2] in (3, 4):
        code = cv2.COLOR_RGB2GRAY if f.shape[2] == 3 else cv2.COLOR_RGBA2GRAY
        f = cv2.cvtColor(f if f.dtype in (np.uint8, np.uint16, np.float32) else f.astype(np.float32), code)
    elif f.ndim == 3 and f.shape[2] == 1:
        f = f[:, :, 0]
    if f.ndim != 2:
        raise InputError(f"frame {k} has shape {f.shape}; grey or RGB images are required")
    return f
