"""The stage as an SSP 1.0 archive: ``microservo ssp export`` of the default scenario and of the piezo
custom rig validates against the standard's schema, its connectors carry units, its parameter set
holds the scenario's parameters; ``microservo ssp check`` runs it in libcosim and agrees with
microservo's stepping within one PID tick, and exits 1 when the two engines disagree."""
from __future__ import annotations

import shutil
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import pytest

from microservo.analysis import ssp_check
from microservo.analysis.cli import main
from microservo.cosim import scenario as sc_mod
from microservo.cosim.ssp_system import scenario_system
from microservo.errors import InputError
from microservo.fmus.ssp import schema
from microservo.fmus.ssp.schema import NS

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def rig(tmp_path: Path, piezo_fmu: Path) -> Path:
    shutil.copyfile(piezo_fmu, tmp_path / "PiezoXY.fmu")
    shutil.copyfile(EXAMPLES / "custom_rig.toml", tmp_path / "custom_rig.toml")
    return tmp_path / "custom_rig.toml"


def read(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as z:
        return {n: z.read(n) for n in z.namelist()}


def connectors(ssd: bytes) -> dict[str, tuple[str, str | None]]:
    root = ET.fromstring(ssd)
    out = {}
    for c in root.find("ssd:System/ssd:Connectors", NS):
        real = c.find("ssc:Real", NS)
        out[c.get("name")] = (c.get("kind"), None if real is None else real.get("unit"))
    return out


def units(ssd: bytes) -> dict[str, dict]:
    root = ET.fromstring(ssd)
    return {u.get("name"): dict(u.find("ssc:BaseUnit", NS).attrib) for u in root.find("ssd:Units", NS)}


def test_the_default_scenario_exports_a_valid_archive_with_units(tmp_path, capsys):
    out = tmp_path / "system.ssp"
    (tmp_path / "s.toml").write_text("[stage.params]\nx.F_coulomb = 8.0\n")
    assert main(["ssp", "export", str(tmp_path / "s.toml"), "--out", str(out)]) == 0
    assert "SystemStructure.ssd: valid SSP 1.0" in capsys.readouterr().out
    files = read(out)
    assert sorted(files) == ["SystemStructure.ssd", "resources/stage.fmu", "resources/stage.ssv"]
    assert schema.problems(files["SystemStructure.ssd"]) == []
    assert schema.problems(files["resources/stage.ssv"], "ssv") == []
    assert connectors(files["SystemStructure.ssd"]) == {
        "x.command": ("input", "m/s"), "x.position": ("output", "m"), "x.encoder": ("output", "m"),
        "y.command": ("input", "m/s"), "y.position": ("output", "m"), "y.encoder": ("output", "m")}
    assert units(files["SystemStructure.ssd"]) == {"m/s": {"m": "1", "s": "-1"}, "m": {"m": "1"}}
    ssv = ET.fromstring(files["resources/stage.ssv"])
    assert [(p.get("name"), p.find("ssv:Real", NS).get("value")) for p in ssv.find("ssv:Parameters", NS)] == [
        ("x.F_coulomb", "8.0")]


def test_the_piezo_rig_exports_its_mapping_in_the_fmus_units(tmp_path, piezo_fmu):
    sc = sc_mod.load(rig(tmp_path, piezo_fmu))
    path = scenario_system(sc).write(tmp_path / "rig.ssp", stop_time=1.0)
    files = read(path)
    assert schema.problems(files["SystemStructure.ssd"]) == []
    assert schema.problems(files["resources/stage.ssv"], "ssv") == []
    assert connectors(files["SystemStructure.ssd"])["x.command"] == ("input", "mm")
    assert units(files["SystemStructure.ssd"])["mm"] == {"m": "1", "factor": "0.001"}
    ssv = ET.fromstring(files["resources/stage.ssv"])
    values = {p.get("name"): p[0].get("value") for p in ssv.find("ssv:Parameters", NS)}
    # custom_rig.toml: slew_mm_s = "20 mm/s", encoder_resolution_nm = "5 nm", written in the FMU's units
    assert values == {"omega_n_hz": "80.0", "zeta": "0.7", "slew_mm_s": "20.0", "encoder_resolution_nm": "5.0"}


def test_the_schema_finds_a_broken_document():
    text = ('<ssd:SystemStructureDescription xmlns:ssd="%s" version="1.0" name="s"><ssd:System name="s">'
            '<ssd:Elements><ssd:Component name="c"/></ssd:Elements></ssd:System>'
            '</ssd:SystemStructureDescription>' % NS["ssd"])
    found = schema.problems(text)
    assert len(found) == 1 and "source" in found[0]


@pytest.mark.parametrize("which", ["default", "rig"])
def test_libcosim_agrees_with_microservo_within_a_pid_tick(which, tmp_path, piezo_fmu):
    sc = sc_mod.from_dict({}) if which == "default" else sc_mod.load(rig(tmp_path, piezo_fmu))
    r = ssp_check.cross_check(sc)
    assert r.ok and r.replay_vs_run_m == 0.0
    assert [o.name for o in r.outputs] == ["x.position", "x.encoder", "y.position", "y.encoder"]
    assert max(o.ticks for o in r.outputs) <= 1.0
    position = max(o.diff_si for o in r.outputs if o.name.endswith("position"))
    assert 0 <= position < (1e-7 if which == "default" else 1e-9)


def test_ssp_check_exits_1_when_the_engines_disagree(monkeypatch, capsys):
    """libcosim is given a stage whose speed limit (0.5 mm/s) is below the run's commands (1.2 mm/s)."""
    real = ssp_check.scenario_system

    def stiffer(scenario):
        return real(sc_mod.from_dict({"stage": {"params": {"x.v_max": 0.0005}}}))

    monkeypatch.setattr(ssp_check, "scenario_system", stiffer)
    assert main(["ssp", "check"]) == 1
    assert "DIFFERS" in capsys.readouterr().out


def test_an_fmi3_stage_is_refused_by_the_cross_check_with_its_reason(tmp_path, piezo_fmu3):
    sc = sc_mod.load(rig(tmp_path, piezo_fmu3))
    with pytest.raises(InputError, match=r"stage.fmu = 'PiezoXY.fmu': an FMI 3.0 FMU; libcosim .* runs FMI 1.0 and "
                                         r"2.0 FMUs only"):
        ssp_check.cross_check(sc)
    assert schema.problems(read(scenario_system(sc).write(tmp_path / "s.ssp"))["SystemStructure.ssd"]) == []


def test_what_cannot_be_exported_is_refused_naming_the_key(tmp_path):
    with pytest.raises(InputError, match=r"^focus.enabled = true: the focus servo sends the built-in stage's Z position"):
        scenario_system(sc_mod.from_dict({"focus": {"enabled": True}}))
    assert main(["ssp", "export", "--set", "focus.enabled=true", "--out", str(tmp_path / "s.ssp")]) == 2
    assert not (tmp_path / "s.ssp").exists()
