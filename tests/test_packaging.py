"""What a wheel ships: exactly one top-level import package, ``microservo``, with every subpackage and the
data files the code loads (the FMU's C sources, the check baseline, the SSP schema), usable from outside the repository."""
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

PROBE = r"""
import sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
import microservo.fmus as fmus
assert Path(fmus.__file__).is_relative_to(sys.argv[1]), fmus.__file__
from microservo.analysis.check import default_baseline_path, load_baseline
from microservo.fmus.build import build_fmu
from microservo.fmus.parameters import parameter_defaults
assert parameter_defaults()["pid_rate_hz"] == 2200.0
from microservo.analysis.check import read_curves
base = load_baseline(default_baseline_path())
assert base.scenarios, "the default baseline ships"
assert len(read_curves(base, "paper_100x")[0]) == base.scenarios["paper_100x"]["curves"]["samples"]
from microservo.fmus.ssp import schema
assert schema.SCHEMA_DIR.is_relative_to(sys.argv[1]), schema.SCHEMA_DIR
assert schema.problems("<ssd:SystemStructureDescription xmlns:ssd='%s'/>" % schema.NS["ssd"]), "the XSD ships and loads"
print(build_fmu(Path(sys.argv[1]) / "StageServo.fmu"))
"""


def build_wheel(tmp_path: Path) -> Path:
    """Build the wheel offline from a copy of the repository's files (setuptools' PEP 517 backend)."""
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split()
    src = tmp_path / "src"
    for f in files:
        if (ROOT / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            (src / f).write_bytes((ROOT / f).read_bytes())
    dist = tmp_path / "dist"
    dist.mkdir()
    code = f"from setuptools import build_meta; print(build_meta.build_wheel({str(dist)!r}))"
    proc = subprocess.run([sys.executable, "-c", code], cwd=src, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return dist / proc.stdout.strip().splitlines()[-1]


@pytest.mark.slow
def test_the_wheel_installs_one_top_level_package_with_its_data(tmp_path):
    wheel = build_wheel(tmp_path)
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"microservo", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info"}, tops
    top_level = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("top_level.txt"))).decode()
    assert top_level.split() == ["microservo"]
    # every package folder of the repository is in the wheel (pyproject's package list is complete)
    for init in sorted(ROOT.glob("*/**/__init__.py")):
        rel = init.relative_to(ROOT)
        if rel.parts[0] in ("native", "fmus", "controllers", "cosim", "analysis", "testing"):
            assert f"microservo/{rel.as_posix()}" in names, rel
    for data in ("microservo/fmus/src/model.c", "microservo/fmus/src/modelDescription.xml",
                 "microservo/native/src/lk_translation.c",
                 "microservo/analysis/data/baseline.toml", "microservo/analysis/data/baseline.curves/paper_100x.csv",
                 "microservo/testing/plugin.py", "microservo/errors.py",
                 "microservo/fmus/ssp/schema/SystemStructureDescription.xsd",
                 "microservo/fmus/ssp/schema/SystemStructureCommon.xsd",
                 "microservo/fmus/ssp/schema/SystemStructureParameterValues.xsd",
                 "microservo/fmus/ssp/schema/LICENSE.txt"):
        assert data in names, data
    entry_points = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "[pytest11]\nmicroservo = microservo.testing.plugin" in entry_points  # the microservo_run fixture
    kernels = sorted((ROOT / "native" / "src").glob("*.c"))
    assert len(kernels) >= 7  # every C kernel the package builds at run time ships with it
    for k in kernels:
        assert f"microservo/{k.relative_to(ROOT).as_posix()}" in names, k
    assert not any(n.startswith(("microservo/tests/", "microservo/bench/")) for n in names)

    lib = tmp_path / "lib"
    zipfile.ZipFile(wheel).extractall(lib)
    probe = subprocess.run([sys.executable, "-c", PROBE, str(lib)], cwd=tmp_path, capture_output=True, text=True,
                           env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path),
                                "MICROSERVO_CACHE_DIR": str(tmp_path / "cache")})
    assert probe.returncode == 0, probe.stderr
    assert Path(probe.stdout.strip()).stat().st_size > 0


def test_editable_install_imports_the_subpackages_from_anywhere(tmp_path):
    proc = subprocess.run([sys.executable, "-c", "import microservo.cosim, microservo.analysis.cli, sys; "
                           "print(microservo.cosim.__name__)"], cwd=tmp_path, capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "microservo.cosim", proc.stderr
