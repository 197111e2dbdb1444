"""Building, packaging and validating the StageServo .fmu; the sources agree with each other."""
from __future__ import annotations

import ctypes
import math
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import microservo.fmus.build as build
from microservo.errors import BuildError
from microservo.fmus import gen_model_description as gen
from microservo.fmus.tuning import bandwidth_hz_of_triple_pole, pole_placement_gains, rigid_axis, screw_ratio

SRC = Path(build.__file__).resolve().parent / "src"


@pytest.fixture(scope="module")
def fmu() -> Path:
    return build.fmu_path()


def test_generated_files_are_up_to_date():
    xml, header = gen.build((SRC / "config.h").read_text())
    assert (SRC / "modelDescription.xml").read_text() == xml
    assert (SRC / "defaults.h").read_text() == header


def test_value_references_contiguous_and_as_in_config(fmu):
    from fmpy import read_model_description

    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    cfg, _, _ = gen.parse_config((SRC / "config.h").read_text())
    axes = ("x", "y", "z", "theta")
    ins = [vr[f"{a}.{k}"] for k in ("v_cmd", "x_target") for a in axes]
    outs = [vr[f"{a}.{k}"] for k in ("x_true", "x_enc", "v", "following_error", "current") for a in axes]
    assert ins == list(range(cfg["VR_V_CMD"], cfg["VR_V_CMD"] + 8))
    assert outs == list(range(cfg["VR_X_TRUE"], cfg["VR_X_TRUE"] + 20))
    assert len(set(vr.values())) == len(vr)            # unique across all types


def test_default_gains_are_the_documented_pole_placement():
    # X and Y share X's tuning; triple pole at 2 pi 25 rad/s; defaults rounded to 4 digits
    ax = rigid_axis(8.0, screw_ratio(1e-3), 2e-5, 0.05, 50.0, 1e-6)
    g = pole_placement_gains(ax, 2 * math.pi * 25)
    d = gen.default_axis_values()
    for k in ("kp", "ki", "kd", "kvff", "kaff"):
        assert d["x"][k] == pytest.approx(g[k], rel=5e-4) and d["y"][k] == d["x"][k]
    # closed-loop polynomial M s^3 + (b + kf kd) s^2 + kf kp s + kf ki has the triple root
    poly = [ax.mass_eq, ax.viscous_eq + ax.force_per_amp * g["kd"], ax.force_per_amp * g["kp"], ax.force_per_amp * g["ki"]]
    roots = np.roots(poly)
    # a triple root is ill-conditioned: rounding spreads it by ~eps^(1/3) relative, 1e-4 covers it
    np.testing.assert_allclose(roots.real, -2 * math.pi * 25, rtol=1e-4)
    assert 38.0 < bandwidth_hz_of_triple_pole(2 * math.pi * 25) < 44.0   # "around 40 Hz"


def test_fmpy_validate_reports_no_problems(fmu):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu)) == []
    out = subprocess.run([sys.executable, "-m", "fmpy", "validate", str(fmu)], capture_output=True, text=True)
    assert out.returncode == 0 and "No problems found" in out.stdout


def test_simulate_fmu_runs_it(fmu):
    import fmpy

    res = fmpy.simulate_fmu(str(fmu), stop_time=0.3, output_interval=1 / 30,
                            start_values={"dT_amp": 1.0, "tau_thermal": 0.1},
                            output=["x.x_true", "x.x_enc", "ticks"])
    assert res["time"][-1] == pytest.approx(0.3)
    # the 0.3 s end point lies on the tick grid: 660 ticks
    assert res["ticks"][-1] == 660
    # x_true = alpha L dT (1 - exp(-t/tau)) with the stage at rest
    assert res["x.x_true"][-1] == pytest.approx(11.5e-6 * 0.15 * (1 - math.exp(-3.0)), rel=1e-9)


def test_fmu_contains_sources_and_rebuilds_from_them(fmu, tmp_path):
    with zipfile.ZipFile(fmu) as zf:
        names = set(zf.namelist())
        zf.extractall(tmp_path / "x")
    need = {"modelDescription.xml", "binaries/linux64/StageServo.so"}
    need |= {f"sources/{n}" for n in (*build.OUR_SOURCES, *build.FMI_HEADERS[2])}
    assert need <= names
    # the model description names the files to compile
    md = (tmp_path / "x" / "modelDescription.xml").read_text()
    assert re.findall(r'<File name="([^"]+)"', md) == list(build.C_FILES)
    so = build.compile_shared_library(tmp_path / "x" / "sources", tmp_path / "rebuilt.so")
    lib = ctypes.CDLL(str(so))
    lib.fmi2GetVersion.restype = ctypes.c_char_p
    assert lib.fmi2GetVersion() == b"2.0"
    # and the rebuilt binary steps like the packaged one
    from microservo.fmus.stage import StageFMU

    (tmp_path / "x" / "binaries" / "linux64" / "StageServo.so").write_bytes(so.read_bytes())
    rebuilt = tmp_path / "rebuilt.fmu"
    with zipfile.ZipFile(rebuilt, "w") as zf:
        for p in (tmp_path / "x").rglob("*"):
            if p.is_file():
                zf.write(p, p.relative_to(tmp_path / "x").as_posix())
    with StageFMU(fmu=rebuilt) as a, StageFMU(fmu=fmu) as b:
        sa = a.step(0.1, v_cmd=[5e-3, 0, 0, 0])
        sb = b.step(0.1, v_cmd=[5e-3, 0, 0, 0])
        np.testing.assert_array_equal(sa.x_true, sb.x_true)


def test_cache_by_source_hash(tmp_path, monkeypatch):
    monkeypatch.setenv("MICROSERVO_CACHE_DIR", str(tmp_path / "cache"))
    p1 = build.build_fmu()
    assert p1.parent == tmp_path / "cache" and p1.name.startswith("StageServo-")
    mtime = p1.stat().st_mtime_ns
    assert build.build_fmu() == p1 and p1.stat().st_mtime_ns == mtime     # cached, not rebuilt
    out = build.build_fmu(tmp_path / "out" / "stage.fmu")
    assert out.read_bytes() == p1.read_bytes()
    assert not list((tmp_path / "cache").glob("*.tmp"))                    # no temporaries left


def test_missing_compiler_error_says_how_to_install(monkeypatch):
    monkeypatch.setattr(build.shutil, "which", lambda name: None)
    with pytest.raises(BuildError, match="apt-get install gcc"):
        build.find_compiler()


def test_cli_build_and_info(fmu, capsys):
    from microservo.analysis.cli import main

    assert main(["fmu", "build"]) == 0
    assert capsys.readouterr().out.strip() == str(fmu)
    assert main(["fmu", "info", "--causality", "parameter"]) == 0
    text = capsys.readouterr().out
    assert re.search(r"^x\.mass\s+parameter\s+Real\s+kg\s+8\.0", text, flags=re.M)
    assert main(["fmu", "info", "--fmu", "/nonexistent.fmu"]) == 2
