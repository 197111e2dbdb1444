"""Building, packaging and validating the StageServo .fmu; the sources agree with each other."""
from __future__ import annotations

import ctypes
import math
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import microservo.fmus.build as build
from microservo.errors import BuildError, InputError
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
    so = build.compile_shared_library(tmp_path / "x" / "sources", tmp_path / "rebuilt.so", c_files=build.C_FILES)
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


# ----------------------------------------------------------------------------- your own sources


def test_the_piezo_sources_build_valid_fmi2_and_fmi3_fmus(piezo_fmu, piezo_fmu3):
    from fmpy.validation import validate_fmu

    for path, bindir, wrapper, extra in ((piezo_fmu, "linux64", "fmi2_cosim.c", "fmi2Functions.h"),
                                         (piezo_fmu3, "x86_64-linux", "fmi3_cosim.c", "buildDescription.xml")):
        assert validate_fmu(str(path)) == []
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
        assert f"binaries/{bindir}/PiezoXY.so" in names
        assert {f"sources/{n}" for n in ("piezo_model.c", "piezo_access.c", "piezo_config.h", wrapper, extra)} <= names
        assert not any(n.startswith("sources/fmi" + ("3" if bindir == "linux64" else "2")) for n in names)


def test_piezo_value_references_agree_with_its_config_header(piezo_sources):
    import xml.etree.ElementTree as ET

    header = (piezo_sources / "piezo_config.h").read_text()
    vr = {m.group(1).lower(): int(m.group(2)) for m in re.finditer(r"\bVR_([A-Z0-9_]+)\s*=\s*(\d+)", header)}
    guid = re.search(r'#define PZ_GUID "([^"]+)"', header).group(1)
    for name, tag, token in (("modelDescription.xml", "ScalarVariable", "guid"),
                             ("modelDescription3.xml", None, "instantiationToken")):
        root = ET.parse(piezo_sources / name).getroot()
        assert root.get(token) == guid
        md = {v.get("name"): int(v.get("valueReference")) for v in root.find("ModelVariables")
              if tag is None or v.tag == tag}
        assert md == {k: v for k, v in vr.items() if k != "time" or tag is None}


def test_a_source_folder_that_is_not_one(piezo_sources, tmp_path):
    with pytest.raises(InputError, match="no such folder"):
        build.read_source_folder(tmp_path / "missing")
    with pytest.raises(InputError, match="no model description"):
        build.read_source_folder(tmp_path)
    src = tmp_path / "piezo"
    shutil.copytree(piezo_sources, src)
    assert build.read_source_folder(src).c_files == ("piezo_model.c", "piezo_access.c", "fmi2_cosim.c")
    assert build.read_source_folder(src, 3).c_files == ("piezo_model.c", "piezo_access.c", "fmi3_cosim.c")
    (src / "modelDescription3.xml").unlink()
    with pytest.raises(InputError, match=r"no FMI 3.0 model description; the folder has FMI 2.0 \(modelDescription.xml\)"):
        build.read_source_folder(src, 3)
    (src / "piezo_access.c").unlink()
    with pytest.raises(InputError, match=r"modelDescription.xml lists source file\(s\) \['piezo_access.c'\]"):
        build.read_source_folder(src)
    md = (src / "modelDescription.xml").read_text()
    (src / "modelDescription.xml").write_text(md.replace("<CoSimulation", "<ModelExchange").replace(
        "</CoSimulation>", "</ModelExchange>"))
    with pytest.raises(InputError, match="has no <CoSimulation modelIdentifier=...>"):
        build.read_source_folder(src)


def test_an_extracted_source_fmu_builds_again(piezo_fmu, tmp_path, monkeypatch):
    from microservo.fmus.mapped import MappedStage

    monkeypatch.setenv("MICROSERVO_CACHE_DIR", str(tmp_path / "cache"))
    with zipfile.ZipFile(piezo_fmu) as zf:                 # modelDescription.xml with its sources/ beside it
        zf.extractall(tmp_path / "x", members=[n for n in zf.namelist() if not n.startswith("binaries/")])
    rebuilt = build.build_from_sources(tmp_path / "x", tmp_path / "rebuilt.fmu")
    mtime = next((tmp_path / "cache").glob("PiezoXY-*.fmu")).stat().st_mtime_ns
    assert build.build_from_sources(tmp_path / "x") == next((tmp_path / "cache").glob("PiezoXY-*.fmu"))
    assert next((tmp_path / "cache").glob("PiezoXY-*.fmu")).stat().st_mtime_ns == mtime     # cached
    io = ({"x": "setpoint_x"}, {"x": "position_x"})
    with MappedStage.open(rebuilt, "position", *io) as a, MappedStage.open(piezo_fmu, "position", *io) as b:
        target = [2e-5, 0.0, 0.0, 0.0]
        np.testing.assert_array_equal(a.step_samples(1e-3, 20, x_target=target).x_true,
                                      b.step_samples(1e-3, 20, x_target=target).x_true)
    src = tmp_path / "x" / "sources" / "piezo_model.c"
    src.write_text(src.read_text() + "\nthis is not C;\n")
    with pytest.raises(BuildError, match=r"compiling PiezoXY \(.*\) failed"):
        build.build_from_sources(tmp_path / "x")
    assert len(list((tmp_path / "cache").glob("PiezoXY-*.fmu"))) == 1 and not list((tmp_path / "cache").glob("*.tmp"))
