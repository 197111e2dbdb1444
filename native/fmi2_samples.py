"""One vision period of an FMI 2.0 co-simulation FMU in one C call (``src/fmi2_samples.c``): its typed wrapper.

The kernel calls the FMU's own ``fmi2SetReal``, then ``n`` times ``fmi2DoStep``, ``fmi2GetReal`` and
``fmi2GetBoolean``, then ``fmi2GetInteger``, in the order and with the arguments of
:meth:`microservo.fmus.stage.StageFMU.step_samples`'s portable loop; the only arithmetic is the time grid
``t_{i+1} = t_i + h``. Its arguments are one :class:`SampleArgs` structure (named fields, mirrored by
``struct sample_args`` in C), filled once per FMU instance and number of points; a call sets the start
time and the step.
"""
from __future__ import annotations

import ctypes

from microservo.native import backend

__all__ = ["FAILED_CALL", "SampleArgs", "available", "run"]

#: The FMI function a failure code names (``fail[0]``).
FAILED_CALL = ("fmi2DoStep", "fmi2GetReal", "fmi2GetBoolean", "fmi2SetReal", "fmi2GetInteger")

_I64, _D, _P = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p


class SampleArgs(ctypes.Structure):
    """``struct sample_args``: the FMU's five functions and component, the counts, the time grid, and the
    addresses of the value references and of the buffers the outputs land in."""

    _fields_ = [(name, _P) for name in ("do_step", "get_real", "get_bool", "set_real", "get_int", "component")] + \
               [(name, _I64) for name in ("n", "n_real", "n_bool", "n_in")] + [("t0", _D), ("h", _D)] + \
               [(name, _P) for name in ("vr_real", "vr_bool", "real", "sat", "times", "fail", "vr_in", "in",
                                        "vr_int", "int_out")]


_FN = []


def _fn():
    if not _FN:
        _FN.append(backend.function("fmi2_samples", "fmi2_samples_args", ctypes.c_int, [ctypes.POINTER(SampleArgs)]))
    return _FN[0]


def available() -> bool:
    """Whether the compiled loop is this process's backend (:mod:`microservo.native.backend`)."""
    return _fn() is not None


def run(args_ref) -> int:
    """The loop on a filled :class:`SampleArgs` (``ctypes.byref`` of it): 0, or 1 when an FMI call failed
    (its ``fail`` buffer then holds the call's index in :data:`FAILED_CALL`, its status and the step)."""
    return _fn()(args_ref)
