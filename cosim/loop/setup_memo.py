"""What the runs of one process share of their set-up: a bounded memo of values that are pure functions of their keys.

A short run spends most of its CPU before its first frame: the camera's noise bank, frame 0
rendered and its features selected, the law built. In a sweep the same set-up recurs (every
point of a grid runs the same seeds: common random numbers), so a worker keeps it here and
:class:`microservo.cosim.loop.master.Master` takes it from here instead of making it again:

* ``"noise bank"``: :func:`microservo.cosim.microscope.camera.make_noise_bank` of (seed, width,
  height) (2.6 MB at 640 x 480);
* ``"start"``: frame 0 (read-only), the features selected in it and the tracker's state after
  selecting them (:meth:`~microservo.cosim.vision.tracker.SSDTracker.state`), keyed by
  everything that decides them (:func:`start_key`): the ``[optics]``, ``[camera]``, ``[scene]``,
  ``[features]`` and ``[step]`` sections, the folder the scene's files are in (as given: another
  spelling of the same folder only misses), ``run.seed``, the controller's dofs and map
  (``controller.dofs``, ``jacobian``, ``calibration``, ``map_*``: chosen features stay clear of where
  its first moves take the image) and the pose frame 0 is rendered at (about 0.3 MB);
* ``"law"``: the eq. 17 law and its gain at frame 0's Jacobian, keyed by the ``[controller]``
  section, the resolved Q, ``run.frame_rate_hz`` and that Jacobian's bytes (:func:`law_key`).

A value is a pure function of its key, so a run given it computes exactly what it would have
computed (its rows bit for bit the same as a run started alone). The keys are ``repr`` of the
sections (dataclasses of plain values: two equal sections give equal keys; at worst a
different spelling of an equal section misses). Arrays are stored read-only, so a part that
tried to change one fails loudly. At most :data:`MAX_ENTRIES` values and :data:`MAX_BYTES` of
their arrays are kept, the least recently used dropped first.
"""
from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import numpy as np

#: Bound of a memo: values, and bytes of their arrays (a 640 x 480 run's bank and frame 0: about 2.9 MB).
MAX_ENTRIES, MAX_BYTES = 256, 64 * 2**20


def _freeze(value) -> int:
    """Mark every array in ``value`` (nested tuples, lists, dicts) read-only; their bytes."""
    if isinstance(value, np.ndarray):
        value.flags.writeable = False
        return value.nbytes
    if isinstance(value, dict):
        return sum(_freeze(v) for v in value.values())
    if isinstance(value, (tuple, list)):
        return sum(_freeze(v) for v in value)
    return 0


class SetupMemo:
    """A bounded least-recently-used memo of set-up values (module docstring)."""

    def __init__(self, max_entries: int = MAX_ENTRIES, max_bytes: int = MAX_BYTES):
        self.max_entries, self.max_bytes = max_entries, max_bytes
        self._values: OrderedDict = OrderedDict()  # (kind, key) -> (value, bytes)
        self.bytes = 0
        self.hits: dict[str, int] = {}
        self.misses: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self._values)

    def get(self, kind: str, key, make: Callable[[], object]) -> tuple[object, bool]:
        """``(value, made)``: the value kept under ``(kind, key)`` (``made`` False), or ``make()``, kept
        (``made`` True). A ``make`` that raises keeps nothing."""
        k = (kind, key)
        got = self._values.get(k)
        if got is not None:
            self._values.move_to_end(k)
            self.hits[kind] = self.hits.get(kind, 0) + 1
            return got[0], False
        self.misses[kind] = self.misses.get(kind, 0) + 1
        value = make()
        size = _freeze(value)
        self._values[k] = (value, size)
        self.bytes += size
        while len(self._values) > 1 and (len(self._values) > self.max_entries or self.bytes > self.max_bytes):
            _, (_, old) = self._values.popitem(last=False)
            self.bytes -= old
        return value, True

    def clear(self) -> None:
        self._values.clear()
        self.bytes = 0


def start_key(scenario, pose0) -> str:
    """The key of a run's frame 0 and its features (module docstring)."""
    sc = scenario
    c = sc.controller
    controller_map = (tuple(c.dofs), c.jacobian, c.calibration, c.map_scale, c.map_rotation_deg, c.map_flip,
                      c.map_error)
    return repr((sc.optics, sc.camera, sc.scene, str(sc.base_dir), sc.features, sc.step,
                 sc.run.seed, controller_map, tuple(float(v) for v in pose0)))


def law_key(scenario, J0: np.ndarray) -> str:
    """The key of a run's law and gain (module docstring)."""
    q = np.asarray(scenario.q_value, dtype=float)
    return repr((scenario.controller, q.shape, q.tobytes(), scenario.run.frame_rate_hz, J0.shape,
                 np.ascontiguousarray(J0, dtype=float).tobytes()))
