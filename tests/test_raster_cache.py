"""The disk cache of scene rasters (cosim/microscope/raster_cache.py): a hit gives the computed arrays bit for
bit, a spoiled or truncated entry is computed again and rewritten, and the key changes with the scene, the grid
(the objective) and the code."""
import os

import numpy as np
import pytest

from microservo.cosim import components
from microservo.cosim import scenario as sc_mod
from microservo.cosim.microscope import raster_cache
from microservo.cosim.microscope import scene as scene_mod

GRID = ((1e-6, 1e-6), (-160e-6, 128e-6), (256, 320))  # 81920 samples: above MIN_SAMPLES


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MICROSERVO_CACHE_DIR", str(tmp_path))
    scene_mod._RASTERS.clear()
    yield tmp_path / "rasters"
    scene_mod._RASTERS.clear()


def computed(scene, grid=GRID):
    """The raster as the scene computes it, with neither cache."""
    refl, height = scene._raster(*grid)
    return np.clip(np.asarray(refl, np.float32), 0, 1), None if height is None else np.asarray(height, np.float32)


def entry(cache, scene, grid=GRID):
    key = raster_cache.raster_key(type(scene), scene.cache_key(), *grid)
    return cache / f"{key}.npy", cache / f"{key}.sha256"


@pytest.mark.parametrize("make", [lambda: scene_mod.electrostatic_column(seed=1),
                                  lambda: scene_mod.file_serration(seed=2)])
def test_a_hit_gives_the_computed_arrays_bit_for_bit(cache, make, monkeypatch):
    want = computed(make())
    first = make().raster(*GRID)                     # a miss: computed and written
    npy, sha = entry(cache, make())
    assert npy.is_file() and sha.is_file() and len(list(cache.iterdir())) == 2
    scene_mod._RASTERS.clear()                       # a new process
    monkeypatch.setattr(scene_mod.ElectrostaticColumn, "_raster", None)  # would fail if called
    monkeypatch.setattr(scene_mod.FileSerration, "_raster", None)
    second = make().raster(*GRID)                    # from disk
    for got in (first, second):
        assert np.array_equal(got[0], want[0]) and got[0].dtype == np.float32
        assert (got[1] is None) == (want[1] is None)
        if want[1] is not None:
            assert np.array_equal(got[1], want[1]) and want[1].max() > 0
    assert not np.shares_memory(second[0], next(iter(scene_mod._RASTERS.values()))[0])


def spoil_truncate(npy, sha):
    npy.write_bytes(npy.read_bytes()[:-1000])


def spoil_flip(npy, sha):
    data = bytearray(npy.read_bytes())
    data[len(data) // 2] ^= 0x10
    npy.write_bytes(bytes(data))


def spoil_both(npy, sha):  # a consistent hash of a file that is not an array
    import hashlib
    npy.write_bytes(b"not an array")
    sha.write_text(hashlib.sha256(b"not an array").hexdigest())


def spoil_shape(npy, sha):  # a valid array of another shape
    import hashlib
    import io
    buf = io.BytesIO()
    np.save(buf, np.zeros((1, 3, 4), np.float32))
    npy.write_bytes(buf.getvalue())
    sha.write_text(hashlib.sha256(buf.getvalue()).hexdigest())


def spoil_no_hash(npy, sha):
    sha.unlink()


def spoil_empty(npy, sha):
    npy.write_bytes(b"")


@pytest.mark.parametrize("spoil", [spoil_truncate, spoil_flip, spoil_both, spoil_shape, spoil_no_hash, spoil_empty])
def test_a_spoiled_entry_is_computed_again_and_rewritten(cache, spoil, monkeypatch):
    scene = scene_mod.electrostatic_column(seed=1)
    want = computed(scene)
    scene.raster(*GRID)
    npy, sha = entry(cache, scene)
    good = npy.read_bytes()
    spoil(npy, sha)
    scene_mod._RASTERS.clear()
    calls = []
    real = scene_mod.ElectrostaticColumn._raster
    monkeypatch.setattr(scene_mod.ElectrostaticColumn, "_raster", lambda s, *a: calls.append(1) or real(s, *a))
    got = scene_mod.electrostatic_column(seed=1).raster(*GRID)
    assert calls == [1] and np.array_equal(got[0], want[0]) and got[1] is None
    assert npy.read_bytes() == good and raster_cache.load(npy.stem, GRID[2]) is not None


def test_the_key_changes_with_the_scene_the_grid_and_the_code(monkeypatch):
    col = scene_mod.electrostatic_column(seed=0)
    base = raster_cache.raster_key(type(col), col.cache_key(), *GRID)
    assert base == raster_cache.raster_key(type(col), scene_mod.electrostatic_column(seed=0).cache_key(), *GRID)
    others = [raster_cache.raster_key(type(col), scene_mod.electrostatic_column(seed=1).cache_key(), *GRID),
              raster_cache.raster_key(type(col), scene_mod.ElectrostaticColumn(0, texture_contrast=0.5).cache_key(),
                                      *GRID),
              raster_cache.raster_key(scene_mod.FileSerration, col.cache_key(), *GRID),
              raster_cache.raster_key(type(col), col.cache_key(), (1e-6, 1e-6), (-160e-6, 128e-6), (256, 352)),
              raster_cache.raster_key(type(col), col.cache_key(), (1e-6, 1e-6), (-160e-6, 128.000001e-6), (256, 320))]
    # each objective's camera asks for its own grid (sample spacing): its own key
    grids = set()
    for obj in ("20X", "100X", "200X", "500X"):
        cam = components.build_camera(sc := sc_mod.load(None, [f"optics.objective={obj}"]),
                                      components.build_optics(sc), col)
        grids.add(raster_cache.raster_key(type(col), col.cache_key(), cam.raster_pixel_m, GRID[1], GRID[2]))
    monkeypatch.setattr(raster_cache, "code_hash", lambda: "another version")
    others.append(raster_cache.raster_key(type(col), col.cache_key(), *GRID))
    assert len(set(others)) == len(others) and base not in others and len(grids) == 4


def test_small_rasters_stay_off_disk_and_the_folder_is_bounded(cache, monkeypatch):
    scene_mod.electrostatic_column(seed=1).raster((1e-6, 1e-6), (0.0, 0.0), (64, 64))
    assert not cache.exists() or not list(cache.iterdir())
    one = 256 * 320 * 4 + 128  # bytes of one entry's .npy
    monkeypatch.setattr(raster_cache, "MAX_BYTES", 2 * one + 10)
    for seed in range(4):
        scene = scene_mod.electrostatic_column(seed=seed)
        scene.raster(*GRID)
        os.utime(entry(cache, scene)[0], (1e9 + seed, 1e9 + seed))  # the order of use, whatever the clock's grain
    kept = sorted(p.stem for p in cache.glob("*.npy"))
    newest = [entry(cache, scene_mod.electrostatic_column(seed=s))[0].stem for s in (2, 3)]
    assert kept == sorted(newest) and len(list(cache.glob("*.sha256"))) == 2


def test_an_unwritable_folder_only_costs_the_computation(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("MICROSERVO_CACHE_DIR", str(blocker))  # rasters/ cannot be made under a file
    scene_mod._RASTERS.clear()
    scene = scene_mod.electrostatic_column(seed=1)
    assert np.array_equal(scene.raster(*GRID)[0], computed(scene)[0])
    scene_mod._RASTERS.clear()
