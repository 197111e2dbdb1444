"""What a non-editable install ships: the packages as setuptools builds them for a wheel
(build_py), used from outside the repository. Catches a resource file that the code loads
but pyproject's package-data does not ship (the FMU's C sources, the check baseline)."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROBE = r"""
import sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
import microservo.fmus as fmus
assert Path(fmus.__file__).is_relative_to(sys.argv[1]), fmus.__file__
from microservo.fmus.build import build_fmu
from microservo.fmus.parameters import parameter_defaults
from microservo.analysis.check import load_baseline
assert parameter_defaults()["pid_rate_hz"] == 2200.0
from microservo.analysis.check import default_baseline_path
assert load_baseline(default_baseline_path()).scenarios, "the default baseline ships"
fmu = build_fmu(Path(sys.argv[1]) / "StageServo.fmu")
print(fmu)
"""


def test_built_packages_carry_their_data_and_build_the_fmu(tmp_path):
    lib = tmp_path / "lib"
    proc = subprocess.run([sys.executable, "-c", "import setuptools; setuptools.setup()", "-q", "build_py",
                           "--build-lib", str(lib)], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    probe = subprocess.run([sys.executable, "-c", PROBE, str(lib)], cwd=tmp_path, capture_output=True, text=True,
                           env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "MICROSERVO_CACHE_DIR": str(tmp_path / "cache")})
    assert probe.returncode == 0, probe.stderr
    assert Path(probe.stdout.strip()).stat().st_size > 0
