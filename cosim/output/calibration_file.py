"""calibration.json: the image-to-stage map a calibration writes and the calibrated controller reads."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from microservo.cosim.output.files import write_json
from microservo.cosim.output.plots import plot_calibration
from microservo.errors import InputError

#: Format of calibration.json.
CALIBRATION_FORMAT = 1


def write_calibration(record: dict, out_dir) -> Path:
    """calibration.json and calibration.png into ``out_dir``; returns the JSON's path."""
    out = Path(out_dir)
    path = write_json(out / "calibration.json", {"format": CALIBRATION_FORMAT, **record})
    plot_calibration(record, out / "calibration.png")
    return path


def load_calibration(path, key: str = "controller.calibration") -> tuple[tuple, np.ndarray]:
    """``(dofs, A)`` of a calibration.json (A in px/m, (2, n)); InputError names ``key`` and what is wrong."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{key} = {str(p)!r}: not a readable calibration.json ({exc})") from None
    try:
        dofs = tuple(str(d) for d in data["dofs"])
        A = np.asarray(data["matrix_px_per_um"], dtype=float) * 1e6
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{key} = {str(p)!r}: lacks 'dofs' and 'matrix_px_per_um' "
                         "(write it with `microservo calibrate`)") from None
    if data.get("format") != CALIBRATION_FORMAT or A.shape != (2, len(dofs)) or not np.all(np.isfinite(A)):
        raise InputError(f"{key} = {str(p)!r}: format {data.get('format')!r}, matrix shape {A.shape}; allowed: "
                         f"format {CALIBRATION_FORMAT}, a finite 2 x {len(dofs)} matrix")
    if len(dofs) >= 2 and abs(np.linalg.det(A[:, :2])) < 1e-12 * float(np.abs(A).max()) ** 2:
        raise InputError(f"{key} = {str(p)!r}: the map is singular (the axes move the image along one line)")
    return dofs, A
