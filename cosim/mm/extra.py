"""The optional Micro-Manager extra: pymmcore-plus imported once, pinned, and without a log file in the user's home.

``pip install 'microservo[mm]'`` installs the pins below. pymmcore-plus opens a log file
under ``~/.local/share/pymmcore-plus/logs`` when it is imported unless ``PYMM_LOG_FILE``
names another file (``0``/``no`` do not disable it in 0.18.1), so :func:`load` points it
at the null device first, unless the user chose a file. :func:`load` is the only place
that imports pymmcore-plus; without the extra it raises :class:`~microservo.errors.SetupError`
saying what to install.
"""
from __future__ import annotations

import importlib.metadata
import os
import sys
import warnings

from microservo.errors import SetupError

#: The distributions the extra pins, and their versions (the unicore API is experimental: exact pins).
PINS = {"pymmcore-plus": "0.18.1", "pymmcore": "12.5.1.75.0"}
#: What to install.
INSTALL = "pip install 'microservo[mm]' (pymmcore-plus[io]==0.18.1, pymmcore==12.5.1.75.0)"


def installed_versions() -> dict:
    """Installed version of each pinned distribution (None when it is not installed)."""
    out = {}
    for name in PINS:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def _quiet_log() -> None:
    if "pymmcore_plus" not in sys.modules:
        os.environ.setdefault("PYMM_LOG_FILE", os.devnull)


def available() -> bool:
    """True when the extra can be imported (imports it, without a log file in the user's home)."""
    _quiet_log()
    try:
        import pymmcore_plus  # noqa: F401
        import useq  # noqa: F401
    except ImportError:
        return False
    return True


def load(what: str = "Micro-Manager support"):
    """``(pymmcore_plus, unicore, useq)``: the package, its ``experimental.unicore`` and useq-schema.

    Raises SetupError naming the extra when they are missing; warns when the installed
    versions are not the pins (the work-arounds of this package target them).
    """
    _quiet_log()
    try:
        import pymmcore_plus
        import useq
        from pymmcore_plus.experimental import unicore
    except ImportError as exc:
        raise SetupError(f"{what} needs the Micro-Manager extra: {INSTALL}; missing: {exc.name or exc}") from None
    off = {k: v for k, v in installed_versions().items() if v != PINS[k]}
    if off:
        warnings.warn(f"microservo's Micro-Manager support is tested with {PINS}; installed: {off}", stacklevel=2)
    return pymmcore_plus, unicore, useq
