"""The co-simulated microscope as a Micro-Manager core: moves through the stage FMU, frames of the scenario's camera,
pixel size and affine, events, an MDA without a shutter, a clean exit and no log in the user's home."""
import math
import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from microservo.cosim.mm.extra import available  # sets PYMM_LOG_FILE before pymmcore-plus loads

if not available():
    pytest.skip("needs the extra microservo[mm]", allow_module_level=True)

from microservo.cosim import components  # noqa: E402
from microservo.cosim import scenario as sc_mod  # noqa: E402
from microservo.cosim.mm.core import PIXEL_CONFIG, close_core, make_core, sim_core  # noqa: E402
from microservo.fmus.build import cache_dir  # noqa: E402

SETTLE_UM = 0.25  # move_and_settle's tolerance
T = 1 / 30
NOISELESS = ["camera.read_noise_grey=0", "camera.shot_noise=false"]


@pytest.fixture(scope="module")
def core():
    with sim_core(sc_mod.load(None)) as c:
        yield c


def test_xy_and_z_moves_are_the_stage_fmus_and_advance_simulated_time(core):
    scope = core.microscope
    t0 = scope.time_s()
    core.setXYPosition(12.5, -7.25)
    core.waitForDevice("XY")
    t1 = scope.time_s()
    assert core.deviceBusy("XY") is False
    assert core.getXYPosition() == pytest.approx((12.5, -7.25), abs=SETTLE_UM)
    x_true = scope.stage.state().x_true
    assert x_true[0] * 1e6 == pytest.approx(12.5, abs=SETTLE_UM) and x_true[1] * 1e6 == pytest.approx(-7.25, abs=SETTLE_UM)
    assert t1 - t0 >= 3e-3  # at least the settling polls of simulated time, all spent by the FMU
    core.setPosition(4.25)
    core.waitForSystem()
    assert core.getPosition() == pytest.approx(4.25, abs=SETTLE_UM)
    core.setRelativePosition(-1.5)
    assert core.getPosition("Z") == pytest.approx(2.75, abs=SETTLE_UM)
    core.setRelativeXYPosition(1.0, 2.0)
    assert core.getXYPosition() == pytest.approx((13.5, -5.25), abs=SETTLE_UM)
    assert core.getXYPosition() == pytest.approx(scope.xy_um())  # the encoders, as a real stage reports
    assert scope.time_s() > t1


def test_frames_are_the_scenario_camera_at_the_true_pose_with_their_slot_timestamps(core):
    scope = core.microscope
    sc = scope.scenario
    twin = components.build_camera(sc, scope.optics, scope.scene)
    core.snapImage()
    img = core.getImage()
    rec = scope.frames[-1]
    assert img.shape == (480, 640) and img.dtype == scope.dtype
    assert np.array_equal(img, twin.render(rec.pose, rec.index))
    assert float(core.getProperty("Camera", "SimTime-s")) == pytest.approx(rec.slot * T)
    assert int(core.getProperty("Camera", "SimFrame")) == rec.index
    assert rec.t_s >= scope.time_s() - T  # the next free-running frame after the moves
    # a move longer than a period skips frame slots: the next frame is the first slot after it ended
    core.setXYPosition(500.0, -5.25)
    t_end = scope.time_s()
    core.snapImage()
    nxt = scope.frames[-1]
    assert nxt.slot == math.ceil(t_end / T - 1e-9) and nxt.slot >= rec.slot + 2
    assert nxt.pose[0] * 1e6 == pytest.approx(500.0, abs=SETTLE_UM)
    assert (core.getImageWidth(), core.getImageHeight()) == (640, 480)
    assert core.getImageBitDepth() == scope.bit_depth


@pytest.mark.parametrize("objective, pixel_um", [("100X", 0.875), ("20X", 4.375)])
def test_pixel_size_and_affine_follow_the_objective(objective, pixel_um):
    with sim_core(sc_mod.load(None, [f"optics.objective={objective}"])) as core:
        assert core.getCurrentPixelSizeConfig() == PIXEL_CONFIG
        assert core.getPixelSizeUm() == pytest.approx(pixel_um)
        # the stage carries the sample: +X moves features to +column, +Y to -row (A = -J^-1)
        assert core.getPixelSizeAffine() == pytest.approx((-pixel_um, 0, 0, 0, pixel_um, 0), abs=1e-12)


@pytest.mark.parametrize("rotation_deg", [0, 90, 30])
def test_affine_convention_in_images(rotation_deg):
    """Moving the stage by A (dx, dy) shifts the image content by (-dx, -dy) pixels (Micro-Manager's convention)."""
    sc = sc_mod.load(None, NOISELESS + [f"camera.rotation_deg={rotation_deg}"])
    with sim_core(sc, start_jitter=False) as core:
        a, b, _, c, d, _ = core.getPixelSizeAffine()
        assert math.sqrt(abs(a * d - b * c)) == pytest.approx(core.getPixelSizeUm())
        core.snapImage()
        before = core.getImage().astype(np.float32)
        dx, dy = 7.0, -4.0
        core.setRelativeXYPosition(a * dx + b * dy, c * dx + d * dy)
        core.snapImage()
        after = core.getImage().astype(np.float32)
        (sx, sy), _ = cv2.phaseCorrelate(before, after)
        assert (sx, sy) == pytest.approx((-dx, -dy), abs=0.3)  # 0.3 px: the stage settles within 0.25 µm


def test_devices_emit_position_exposure_and_property_events(core):
    xy, z, exp, props = [], [], [], []
    core.events.XYStagePositionChanged.connect(lambda *a: xy.append(a))
    core.events.stagePositionChanged.connect(lambda *a: z.append(a))
    core.events.exposureChanged.connect(lambda *a: exp.append(a))
    core.events.propertyChanged.connect(lambda *a: props.append(a))
    core.setXYPosition(3.0, 4.0)
    core.setPosition(2.5)
    core.setExposure(25.0)
    assert xy == [("XY", *core.getXYPosition())] and xy[0][1:] == pytest.approx((3.0, 4.0), abs=SETTLE_UM)
    assert z == [("Z", core.getPosition())]
    assert exp == [("Camera", 25.0)] and ("Camera", "Exposure", "25.0") in props
    assert core.getExposure() == 25.0


def test_an_event_slot_may_call_back_into_the_core(core):
    seen = []
    slot = core.events.XYStagePositionChanged.connect(lambda *a: seen.append(core.getXYPosition()))
    t = threading.Thread(target=core.setXYPosition, args=(8.0, 9.0), daemon=True)
    t.start()
    t.join(10)
    core.events.XYStagePositionChanged.disconnect(slot)
    assert not t.is_alive(), "deadlock: the device lock is not re-entrant"
    assert seen[-1] == pytest.approx((8.0, 9.0), abs=SETTLE_UM)


def test_mda_z_stack_and_positions_without_a_shutter_write_ome_tiff(tmp_path):
    import tifffile
    import useq

    with sim_core(sc_mod.load(None), start_jitter=False) as core:
        assert core.getShutterDevice() == "" and core.getAutoShutter() is False
        frames = []
        core.mda.events.frameReady.connect(lambda img, ev, md: frames.append((img.copy(), ev, md)))
        # a relative z plan is relative to the position's z (not the current focus): give the position
        seq = useq.MDASequence(stage_positions=[useq.Position(x=20.0, y=-10.0, z=5.0)],
                               z_plan=useq.ZRangeAround(range=4, step=2))
        core.mda.run(seq, output=tmp_path / "stack.ome.tiff")
        assert [ev.z_pos for _, ev, _ in frames] == [3.0, 5.0, 7.0]
        for _, ev, md in frames:
            assert md["position"]["z"] == pytest.approx(ev.z_pos, abs=SETTLE_UM)
            assert (md["position"]["x"], md["position"]["y"]) == pytest.approx((20.0, -10.0), abs=SETTLE_UM)
        poses = [r.pose for r in core.microscope.frames]
        assert [p[2] * 1e6 for p in poses] == pytest.approx([3.0, 5.0, 7.0], abs=SETTLE_UM)
    data = tifffile.imread(tmp_path / "stack.ome.tiff")
    assert data.shape == (3, 480, 640)
    assert np.array_equal(data, np.stack([f for f, _, _ in frames]))
    with tifffile.TiffFile(tmp_path / "stack.ome.tiff") as tf:
        assert 'PhysicalSizeX="0.875"' in tf.ome_metadata


def test_a_python_shutter_can_be_loaded():
    with sim_core(sc_mod.load(None), shutter=True) as core:
        assert core.getShutterDevice() == "Shutter" and core.getAutoShutter() is True
        core.setShutterOpen(True)
        assert core.getShutterOpen() is True


def test_close_core_is_idempotent_and_closes_the_stage():
    core = make_core(sc_mod.load(None))
    scope = core.microscope
    close_core(core)
    close_core(core)
    with pytest.raises(Exception, match="closed"):
        scope.move_xy_um(1.0, 1.0)


def _session(code: str, home: Path) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter with an empty HOME and no PYMM_ settings (the built FMU reused)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYMM_")}
    env.update(HOME=str(home), XDG_DATA_HOME="", XDG_CONFIG_HOME="", XDG_CACHE_HOME="",
               MICROSERVO_CACHE_DIR=str(cache_dir()))
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True,
                          timeout=300)


SESSION = """
    import useq
    from microservo.cosim.mm.core import close_core, make_core
    core = make_core()
    core.setXYPosition(1.0, 2.0)
    core.snapImage(); img = core.getImage()
    core.mda.run(useq.MDASequence(z_plan={"range": 2, "step": 1}), output=r"%s")
    print("ok", img.shape)
"""


@pytest.mark.slow
@pytest.mark.parametrize("explicit_close", [True, False])
def test_clean_exit_and_no_log_file_in_home(tmp_path, explicit_close):
    home = tmp_path / "home"
    home.mkdir()
    code = SESSION % (tmp_path / "run.ome.tiff") + ("    close_core(core)\n" if explicit_close else "")
    proc = _session(code, home)
    assert proc.returncode == 0, proc.stderr
    assert "ok (480, 640)" in proc.stdout
    for bad in ("FATAL", "Traceback", "ERROR", "Aborted"):
        assert bad not in proc.stderr, proc.stderr
    assert list(home.rglob("*")) == []
    assert (tmp_path / "run.ome.tiff").exists()


def test_a_log_file_only_when_asked(tmp_path):
    home, log = tmp_path / "home", tmp_path / "logs" / "core.log"
    home.mkdir()
    proc = _session(f"""
        from microservo.cosim.mm.core import close_core, make_core
        core = make_core(log_file=r"{log}")
        core.snapImage()
        assert core.getPrimaryLogFile() == r"{log}", core.getPrimaryLogFile()
        close_core(core)
    """, home)
    assert proc.returncode == 0, proc.stderr
    assert log.exists() and log.stat().st_size > 0
    assert list(home.rglob("*")) == []
