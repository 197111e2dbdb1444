"""Reading and writing image sequences: a folder of images or a multi-page TIFF.

Public API
----------
read_frames(path) -> list[np.ndarray]
    Frames of a recorded sequence, 2-D grey arrays in their file's dtype.
read_image(path) -> np.ndarray
    One 2-D grey image (the first page of a TIFF).
read_bit_depth(path) -> int
    The significant bits per pixel a file (or a folder's first image) records.
write_image(path, image, bit_depth=None), write_frames(path, frames, bit_depth=None)
    PNG or TIFF, written atomically (temporary file in the same folder, then os.replace).
to_unit_float(image, bit_depth=None) -> np.ndarray
    float32 in [0, 1] by the full scale (the dtype's, or 2^bit_depth - 1).

Bit depth. Frames of 10 to 16 bits are stored as 16-bit samples, their values
unchanged (0 .. 2^b - 1). A depth below the sample size is recorded in the file:
PNG's ``sBIT`` chunk (significant bits) and TIFF's ``MaxSampleValue`` tag
(2^b - 1), which :func:`read_bit_depth` reads back; other readers see an ordinary
16-bit image. 8- and 16-bit images get no extra record (the files are as before).

Frames of a folder are the folder's image files (.png, .tif, .tiff, .bmp, .jpg,
.jpeg, .pgm, .ppm) in file-name order, compared naturally (digit runs as numbers,
so ``f2.png`` precedes ``f10.png``; zero-padded names sort the same either way);
other files and hidden files are ignored. Colour images are converted to grey
(ITU-R BT.601 luma, OpenCV's weights). All frames must have one size and dtype.
"""
from __future__ import annotations

import math
import re
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import tifffile

from microservo.cosim.output.files import atomic_write_bytes, atomic_write_with
from microservo.errors import InputError

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg", ".pgm", ".ppm")
_TIFF = (".tif", ".tiff")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_TIFF_MAX_SAMPLE_VALUE = 281  # the baseline TIFF tag MaxSampleValue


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


def to_unit_float(image: np.ndarray, bit_depth: int | None = None) -> np.ndarray:
    """float32 in [0, 1]: integer images divided by ``2^bit_depth - 1`` (default: their dtype's
    maximum); float images must be in [0, 1]."""
    a = np.asarray(image)
    if np.issubdtype(a.dtype, np.integer):
        full = np.iinfo(a.dtype).max if bit_depth is None else 2 ** _check_depth(bit_depth, a, "image") - 1
        return a.astype(np.float32) / np.float32(full)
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


def _check_depth(bit_depth, a: np.ndarray, what: str) -> int:
    """``bit_depth`` checked against the image: an integer 1 .. the dtype's bits that holds its values."""
    bits = np.iinfo(a.dtype).bits
    if isinstance(bit_depth, bool) or not isinstance(bit_depth, (int, np.integer)) or not 1 <= bit_depth <= bits:
        raise InputError(f"bit_depth = {bit_depth!r} is not allowed for the {a.dtype} {what}; it must be an "
                         f"integer 1..{bits}")
    if a.size and int(a.max()) > 2 ** int(bit_depth) - 1:
        raise InputError(f"{what} has grey level {int(a.max())}, more than bit_depth = {bit_depth} holds "
                         f"(0..{2 ** int(bit_depth) - 1}); allowed: the image's own depth")
    return int(bit_depth)


def _png_with_sbit(buf: bytes, bits: int) -> bytes:
    """A grey PNG with an ``sBIT`` chunk (significant bits) inserted after its IHDR chunk."""
    end = 8 + 8 + 13 + 4  # signature, IHDR length + type, its 13 bytes of data, CRC
    body = b"sBIT" + bytes([bits])
    chunk = struct.pack(">I", 1) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    return buf[:end] + chunk + buf[end:]


def _tiff_tags(a: np.ndarray, bit_depth: int | None) -> list:
    depth = np.iinfo(a.dtype).bits if bit_depth is None else bit_depth
    return [] if depth == np.iinfo(a.dtype).bits else [(_TIFF_MAX_SAMPLE_VALUE, "H", 1, 2 ** depth - 1, True)]


def write_image(path, image, bit_depth: int | None = None) -> Path:
    """Write one 2-D uint8/uint16 image as PNG or TIFF (by suffix), atomically. Returns the path.

    ``bit_depth`` (default: the dtype's 8 or 16) is recorded when it is below the dtype's
    (module docstring); the image's values must fit it.
    """
    p = Path(path)
    a = _check_image(image, "image")
    depth = None if bit_depth is None else _check_depth(bit_depth, a, "image")
    suffix = p.suffix.lower()
    if suffix in _TIFF:
        atomic_write_with(p, lambda tmp: tifffile.imwrite(tmp, a, extratags=_tiff_tags(a, depth)))
    elif suffix == ".png":
        ok, buf = cv2.imencode(".png", a)
        if not ok:
            raise InputError(f"{p}: PNG encoding failed")
        data = buf.tobytes()
        if depth is not None and depth < np.iinfo(a.dtype).bits:
            data = _png_with_sbit(data, depth)
        atomic_write_bytes(p, data)
    else:
        raise InputError(f"{p}: suffix {p.suffix!r} is not allowed; use .png, .tif or .tiff")
    return p


def write_frames(path, frames, prefix: str = "frame_", bit_depth: int | None = None) -> Path:
    """Write a sequence: a ``.tif``/``.tiff`` path gets one multi-page TIFF; any other path is a
    folder that gets ``<prefix>00000.png``, ``<prefix>00001.png``, ... Each file is written atomically.
    ``bit_depth`` is recorded as by :func:`write_image`."""
    p = Path(path)
    arrs = [_check_image(f, f"frame {i}") for i, f in enumerate(frames)]
    if not arrs:
        raise InputError("frames is empty; give at least one frame")
    _check_same(arrs, [f"frame {i}" for i in range(len(arrs))])
    depth = None if bit_depth is None else max(_check_depth(bit_depth, a, f"frame {i}") for i, a in enumerate(arrs))
    if p.suffix.lower() in _TIFF:
        def write(tmp):
            with tifffile.TiffWriter(tmp) as tw:
                for a in arrs:
                    tw.write(a, contiguous=False, extratags=_tiff_tags(a, depth))
        atomic_write_with(p, write)
    else:
        p.mkdir(parents=True, exist_ok=True)
        for i, a in enumerate(arrs):
            write_image(p / f"{prefix}{i:05d}.png", a, bit_depth=depth)
    return p


def _png_bit_depth(path: Path) -> int | None:
    """A PNG's significant bits: its ``sBIT`` chunk (grey: one byte), else its IHDR bit depth."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror})") from None
    if not data.startswith(_PNG_SIGNATURE) or len(data) < 33:
        return None
    ihdr_depth, pos = data[24], 8
    while pos + 8 <= len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        if kind == b"sBIT" and n >= 1:
            return int(max(data[pos + 8:pos + 8 + n]))
        if kind in (b"IDAT", b"IEND"):
            break
        pos += 12 + n
    return int(ihdr_depth)


def read_bit_depth(path) -> int:
    """Significant bits per pixel of an image file, a multi-page TIFF or a folder's first image.

    What the file records (module docstring): PNG ``sBIT``, TIFF ``MaxSampleValue``;
    otherwise the sample size (8 or 16; 32 for float images).
    """
    p = Path(path)
    if p.is_dir():
        files = sorted((f for f in p.iterdir() if f.is_file() and not f.name.startswith(".")
                        and f.suffix.lower() in IMAGE_SUFFIXES), key=lambda f: _natural_key(f.name))
        if not files:
            raise InputError(f"{p}: the folder holds no image files ({', '.join(IMAGE_SUFFIXES)})")
        p = files[0]
    if not p.is_file():
        raise InputError(f"{p}: no such image file")
    if p.suffix.lower() in _TIFF:
        try:
            with tifffile.TiffFile(p) as tif:
                page = tif.pages[0]
                tag = page.tags.get(_TIFF_MAX_SAMPLE_VALUE)
                if tag is not None:
                    return max(1, math.ceil(math.log2(int(np.max(tag.value)) + 1)))
                return int(page.bitspersample)
        except InputError:
            raise
        except Exception as exc:  # tifffile raises many types for a corrupt file
            raise InputError(f"{p}: cannot be read as a TIFF ({exc})") from None
    if p.suffix.lower() == ".png":
        depth = _png_bit_depth(p)
        if depth is not None:
            return depth
    dtype = read_image(p).dtype
    return int(np.iinfo(dtype).bits) if np.issubdtype(dtype, np.integer) else 32


def read_z_list_um(path) -> np.ndarray:
    """Numbers (µm) from a text file: one per line or separated by commas/whitespace; '#' comments."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputError(f"--z-list {path}: not a text file in UTF-8") from None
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
