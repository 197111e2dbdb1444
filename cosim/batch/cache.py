"""What a worker keeps between the runs of a sweep: stages loaded once and reset, scenes whose rasters are remembered.

* **Stages**: one per distinct stage (the scenario's ``[stage]`` and ``[thermal]`` sections and
  where its paths start: everything :func:`microservo.cosim.components.build_stage` reads),
  built once, handed out after ``reset()`` (back to t = 0, same parameters). A stage whose run
  raised is closed and dropped, so the next run of it starts from a new instance. At most
  :data:`MAX_STAGES` are kept (least recently used closed first).
* **Scenes**: one per distinct ``[scene]`` section, wrapped in :class:`RasterMemo`, which keeps
  the rasters the camera asks for (a raster is a pure function of the scene and the grid
  requested: the same arrays, bit for bit, as rasterizing again). Rasterizing the field of
  view is most of a short run's set-up; with the memo a worker pays it once per scene and
  objective. The arrays are read-only, so a part that tried to change one would fail loudly.
  Its :meth:`~RasterMemo.cache_key` is the scene's, or for a scene of files the ``[scene]``
  section and folder it was built from, so the cameras of its runs share the blurred levels of
  a window (:meth:`microservo.cosim.microscope.camera.Camera._level_store`) instead of blurring
  the raster again every run.
* **Set-up**: a :class:`~microservo.cosim.loop.setup_memo.SetupMemo` (noise banks, frame 0 and
  its features, laws; at most :data:`~microservo.cosim.loop.setup_memo.MAX_BYTES` of arrays).

The optics are not cached: building them is a table look-up, and the rasters they call for are.
"""
from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np

from microservo.cosim import components
from microservo.cosim.loop.setup_memo import SetupMemo
from microservo.cosim.microscope.scene import Scene
from microservo.cosim.scenario import Scenario

MAX_STAGES = 8
MAX_SCENES = 4
#: Rasters a :class:`RasterMemo` keeps, by count and by bytes (least recently used dropped first).
MAX_RASTERS, MAX_RASTER_BYTES = 64, 256 * 2**20


class RasterMemo(Scene):
    """``scene`` with :meth:`raster` remembered per requested grid (module docstring); other attributes are the scene's."""

    def __init__(self, scene: Scene, key: str | None = None):
        self.inner = scene
        self._key = key
        self.name = scene.name
        self.has_height = scene.has_height
        self._memo: OrderedDict = OrderedDict()
        self._bytes = 0
        self.hits = self.misses = 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def cache_key(self):
        """The scene's own key, or ("scenario scene", the key it was built under) for a scene that has none."""
        own = self.inner.cache_key()
        if own is not None or self._key is None:
            return own
        return ("scenario scene", self._key)

    def raster(self, pixel_m, origin_m, shape):
        key = (tuple(float(v) for v in pixel_m), tuple(float(v) for v in origin_m), tuple(int(v) for v in shape))
        hit = self._memo.get(key)
        if hit is not None:
            self._memo.move_to_end(key)
            self.hits += 1
            return hit
        self.misses += 1
        out = self.inner.raster(pixel_m, origin_m, shape)
        for a in out:
            if isinstance(a, np.ndarray):
                a.flags.writeable = False
        size = sum(a.nbytes for a in out if isinstance(a, np.ndarray))
        self._memo[key] = out
        self._bytes += size
        while len(self._memo) > 1 and (len(self._memo) > MAX_RASTERS or self._bytes > MAX_RASTER_BYTES):
            _, old = self._memo.popitem(last=False)
            self._bytes -= sum(a.nbytes for a in old if isinstance(a, np.ndarray))
        return out


def _key(scenario: Scenario, *sections: str) -> str:
    """``sections`` of ``scenario`` and the folder its paths start at, as one string (``repr`` of the sections'
    dataclasses of plain values: equal sections, equal keys)."""
    return repr((tuple(getattr(scenario, s) for s in sections), str(Path(scenario.base_dir).resolve())))


class WorkerCache:
    """The parts one worker keeps between runs (module docstring)."""

    def __init__(self):
        self._stages: OrderedDict = OrderedDict()
        self._scenes: OrderedDict = OrderedDict()
        self.stages_built = 0
        self.setup = SetupMemo()

    def stage(self, scenario: Scenario):
        """The scenario's stage at its start: a kept one after ``reset()``, or a new one."""
        key = _key(scenario, "stage", "thermal")
        stage = self._stages.pop(key, None)
        if stage is not None:
            try:
                stage.reset()
            except Exception:
                stage.close()
                stage = None
        if stage is None:
            stage = components.build_stage(scenario)
            self.stages_built += 1
        self._stages[key] = stage
        while len(self._stages) > MAX_STAGES:
            _, old = self._stages.popitem(last=False)
            old.close()
        return stage

    def drop_stage(self, scenario: Scenario) -> None:
        """Close and forget the scenario's stage (after a run of it raised)."""
        stage = self._stages.pop(_key(scenario, "stage", "thermal"), None)
        if stage is not None:
            stage.close()

    def scene(self, scenario: Scenario) -> RasterMemo:
        """The scenario's scene, built once per distinct ``[scene]``, its rasters remembered."""
        key = _key(scenario, "scene")
        scene = self._scenes.pop(key, None)
        if scene is None:
            scene = RasterMemo(components.build_scene(scenario), key)
        self._scenes[key] = scene
        while len(self._scenes) > MAX_SCENES:
            self._scenes.popitem(last=False)
        return scene

    def close(self) -> None:
        """Close every kept stage."""
        while self._stages:
            self._stages.popitem()[1].close()
        self._scenes.clear()
        self.setup.clear()
