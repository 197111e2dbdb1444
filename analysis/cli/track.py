"""``microservo track FRAMES --features "x,y;x,y" --out tracks.csv``: run the SSD tracker on a recording.

FRAMES is a folder of images (frames in file-name order) or a multi-page TIFF. The features are given in pixels of
frame 0 as (column, row) with (0, 0) the centre of the top-left pixel, numbered
0, 1, ... in the order given. Each later frame is searched around the feature's
last position. The CSV has one row per frame and feature:

    frame, feature, x_px, y_px, residual, lost

``residual`` is the mean squared grey-level difference per template pixel
(grey levels^2 of the frames' own depth, of the pre-smoothed images; ``nan`` when the
feature could not be measured at all),
``lost`` is 0 or 1. Frame 0 holds the given positions with residual 0.
"""
from __future__ import annotations

import argparse
import re
from pathlib import Path

from microservo.errors import InputError

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_PAIR = re.compile(rf"^\s*({_NUMBER})\s*,\s*({_NUMBER})\s*$")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "track", help="track features through a recorded image sequence (SSD tracker) into a CSV",
        description="Track features through a recorded sequence (a folder of images in file-name order, "
                    "or a multi-page TIFF) with the SSD tracker; writes one CSV row per frame and feature.")
    p.add_argument("frames", metavar="FRAMES", help="folder of images or multi-page TIFF")
    p.add_argument("--features", required=True, metavar="X,Y;X,Y;...",
                   help="feature positions in frame 0, pixels (column,row), (0,0) = centre of the top-left pixel")
    p.add_argument("--out", required=True, metavar="CSV", help="output CSV (written atomically)")
    p.add_argument("--template-size", type=int, default=16, metavar="PX", help="template side, px (default 16)")
    p.add_argument("--search-radius", type=int, default=8, metavar="PX",
                   help="coarse SSD search radius around the last position, px (default 8)")
    p.add_argument("--pyramid-levels", type=int, default=1, metavar="N",
                   help="coarse-to-fine levels; the reach is radius * 2**(N-1) px (default 1)")
    p.add_argument("--lost-residual", type=float, default=400.0, metavar="GREY2",
                   help="mean squared grey-level difference above which a feature is lost, in 8-bit grey "
                        "levels (scaled to the frames' bit depth, as the file records it; default 400)")
    p.add_argument("--match", default="auto", metavar="auto|ssd|zncc",
                   help="template comparison: ssd; zncc: gain and offset compensated, for a lamp that drifts or "
                        "flickers between frames (a feature is then also lost when its fitted gain leaves 0.5..2 "
                        "or its correlation with the template falls under 0.8); auto (default): zncc where the "
                        "frames' lamp changes against frame 0, else ssd, and says which")
    p.add_argument("--warp", default="translation", metavar="translation|rigid|similarity",
                   help="template warp fitted: translation (default), rigid (and rotation) or similarity "
                        "(rotation and scale)")
    p.set_defaults(func=handle)


def parse_features(text: str) -> list[tuple[float, float]]:
    """Parse ``"x,y;x,y;..."`` (pixels) into (x, y) pairs; InputError names the bad item."""
    items = [t for t in text.split(";")]
    if items and not items[-1].strip():
        items = items[:-1]  # a trailing ';' is harmless
    if not items:
        raise InputError(f"--features {text!r}: no feature given; expected \"x,y;x,y;...\" in pixels")
    pts = []
    for i, item in enumerate(items):
        m = _PAIR.match(item)
        if not m:
            raise InputError(f"--features: item {i} {item.strip()!r} is not a pair of numbers 'x,y' "
                            f"(expected \"x,y;x,y;...\" in pixels)")
        pts.append((float(m.group(1)), float(m.group(2))))
    return pts




def grey_levels(frame, k: int):
    """A frame in grey levels: a float frame in [0, 1] (as a float TIFF often is) on the 8-bit scale;
    a frame with NaN or infinite pixels refused, naming it."""
    import numpy as np

    if frame.dtype.kind != "f":
        return frame
    if not np.all(np.isfinite(frame)):
        raise InputError(f"frame {k}: has NaN or infinite pixels; the tracker needs finite grey levels")
    if frame.size and 0.0 <= float(frame.min()) and float(frame.max()) <= 1.0:
        return (frame * np.float32(255.0)).astype(np.float32)
    return frame


def handle(args: argparse.Namespace) -> int:
    import numpy as np

    from microservo.cosim.output.files import write_csv
    from microservo.cosim.output.images import read_bit_depth, read_frames, to_grey
    from microservo.cosim.output.terminal import format_table
    from microservo.cosim.vision.recording import track_sequence
    from microservo.cosim.vision.tracker import SSDTracker

    path = Path(args.frames)
    if not path.exists():
        raise InputError(f"FRAMES {str(path)!r} does not exist (a folder of images or a multi-page TIFF is required)")
    out_csv = Path(args.out)
    if not str(args.out).strip() or out_csv.is_dir():
        raise InputError(f"--out {str(args.out)!r}: give the name of the CSV file to write (not a folder)")
    points = parse_features(args.features)

    from microservo.cosim.vision.tracker import MATCHES, WARPS

    if args.match not in ("auto", *MATCHES):
        raise InputError(f"--match {args.match!r}: unknown; known: auto, {', '.join(MATCHES)}")
    match = "ssd" if args.match == "auto" else args.match
    if args.warp not in WARPS:
        raise InputError(f"--warp {args.warp!r}: unknown; known: {', '.join(WARPS)}")

    def tracker_for(bits: int) -> SSDTracker:
        return SSDTracker(template_size=args.template_size, search_radius_px=args.search_radius,
                          pyramid_levels=args.pyramid_levels, lost_residual=args.lost_residual,
                          max_features=max(len(points), 1), full_scale_grey=2 ** bits - 1,
                          match=match, warp=args.warp)

    tracker = tracker_for(8)  # the options checked before the frames are read
    try:
        raw = read_frames(path)
        bits = read_bit_depth(path) if len(raw) and raw[0].dtype.kind in "ui" else 8
    except InputError as exc:  # the reader's own input errors (empty folder, unreadable file)
        raise InputError(f"FRAMES {str(path)!r}: {exc}") from None
    if len(raw) == 0:
        raise InputError(f"FRAMES {str(path)!r} holds no frames")
    if bits != 8:
        tracker = tracker_for(bits)
    frames = [grey_levels(to_grey(f, k), k) for k, f in enumerate(raw)]
    shape = frames[0].shape
    for k, f in enumerate(frames):
        if f.shape != shape:
            raise InputError(f"frame {k} is {f.shape[1]}x{f.shape[0]} px but frame 0 is {shape[1]}x{shape[0]} px; "
                            "all frames must have one size")
    hgt, wid = shape
    for j, p in enumerate(points):
        if not (-0.5 <= p[0] <= wid - 0.5 and -0.5 <= p[1] <= hgt - 0.5):
            raise InputError(f"--features: feature {j} at ({p[0]:g}, {p[1]:g}) px is outside the "
                            f"{wid}x{hgt} frame (columns -0.5..{wid - 0.5:g}, rows -0.5..{hgt - 0.5:g})")
    if args.match == "auto":
        import sys

        from microservo.cosim.vision.recording import lamp_change

        change = lamp_change(frames, 2 ** bits - 1)
        if change is not None:
            k, gain, offset = change
            match = "zncc"
            tracker = tracker_for(bits)
            print(f"microservo: note: the lamp changes through the recording (frame {k}: gain {gain:.3f}, offset "
                  f"{offset:+.1f} grey levels against frame 0), which biases an SSD match: tracking with "
                  f"--match zncc (give --match ssd to keep SSD)", file=sys.stderr)
    tracker.select(frames[0], points=points)
    rows = track_sequence(frames, points, tracker)
    out = write_csv(args.out, ["frame", "feature", "x_px", "y_px", "residual", "lost"], rows)

    arr = np.array([r[2:] for r in rows], dtype=float).reshape(len(frames), len(points), 4)
    table = []
    for j, p in enumerate(points):
        later = arr[1:, j] if len(frames) > 1 else arr[:0, j]
        table.append([j, float(p[0]), float(p[1]), float(arr[-1, j, 0]), float(arr[-1, j, 1]),
                      float(np.nanmax(later[:, 2])) if len(later) and np.isfinite(later[:, 2]).any() else None,
                      int(later[:, 3].sum())])
    print(format_table(["feature", "x0_px", "y0_px", "x_last_px", "y_last_px", "max_residual", "frames_lost"], table))
    print(f"{len(frames)} frames, {len(points)} features -> {out}")
    return 0
