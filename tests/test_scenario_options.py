"""The scenario schema's option lists (cosim/scenario.py) equal those of the modules that use them, and
loading the schema imports neither the camera nor the vision code."""
import subprocess
import sys

import pytest

from microservo.cosim import scenario
from microservo.cosim.microscope import camera
from microservo.cosim.vision import depth, focus, tracker

#: Modules whose option lists the schema repeats.
OWNERS = ("microservo.cosim.microscope.camera", "microservo.cosim.vision.tracker",
          "microservo.cosim.vision.depth", "microservo.cosim.vision.focus")


@pytest.mark.parametrize("ours, theirs", [
    (scenario.MATCHES, tracker.MATCHES),
    (scenario.WARPS, ("auto", *tracker.WARPS)),
    (scenario.PSFS, camera.PSFS),
    (scenario.METHODS, focus.METHODS),
    (scenario.INTERPOLATIONS, depth.INTERPOLATIONS),
    (scenario.DEFAULT_MIN_CONFIDENCE, depth.DEFAULT_MIN_CONFIDENCE),
], ids=["match", "warp", "psf", "focus measure", "interpolation", "min_confidence"])
def test_the_schema_lists_what_the_modules_accept(ours, theirs):
    assert ours == theirs


def test_the_defaults_are_among_the_options():
    d = scenario.load(None)
    assert d.features.match in scenario.MATCHES and d.features.warp in scenario.WARPS
    assert d.camera.psf in scenario.PSFS and d.focus.method in scenario.METHODS
    assert d.dfd.measure in scenario.METHODS and d.dfd.interpolation in scenario.INTERPOLATIONS
    assert d.dfd.min_confidence == scenario.DEFAULT_MIN_CONFIDENCE


def test_loading_the_schema_imports_no_camera_or_vision_module():
    code = ("import sys; import microservo.cosim.scenario as s; s.load(None); "
            f"print([m for m in {OWNERS!r} if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
