"""fmus/mapping.py: a foreign stage FMU read and checked against a [stage] table; units to SI; every
problem at once, each naming its key, the value and what the FMU allows."""
from __future__ import annotations

import math
import re
import zipfile

import pytest
from fmpy import read_model_description

from microservo.errors import InputError, ScenarioError
from microservo.fmus import mapping as mp

XY_IN = {"x": "setpoint_x", "y": "setpoint_y"}
XY_OUT = {"x": "position_x", "y": "position_y"}
XY_ENC = {"x": "encoder_x", "y": "encoder_y"}
X_SETPOINT = 'description="X position set-point">\n      <Real unit="mm" start="0.0" />'
Y_ENCODER = 'description="Y encoder reading (quantized)">\n      <Real unit="mm" />'


def patched(src, dst, replacements=(), drop=(), add=None):
    """A copy of the FMU ``src`` with (old, new) replacements in modelDescription.xml (each must occur
    once), without the entries starting with a prefix in ``drop``, plus ``add`` {name: bytes}."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            if any(item.filename.startswith(p) for p in drop):
                continue
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                text = data.decode()
                for old, new in replacements:
                    assert text.count(old) == 1, old
                    text = text.replace(old, new)
                data = text.encode()
            zout.writestr(item, data)
        for name, data in (add or {}).items():
            zout.writestr(name, data)
    return dst


def problems(path, command="position", inputs=XY_IN, outputs=XY_OUT, encoder_outputs=None, params=None,
             driven=("x", "y")) -> list[str]:
    return mp.mapping_problems(path, command, inputs, outputs, encoder_outputs or {}, params or {}, list(driven))


def only(path, **kw) -> str:
    found = problems(path, **kw)
    assert len(found) == 1, found
    return found[0]


# ----------------------------------------------------------------------------- a good mapping, units


def test_piezo_mapping_passes_with_its_mm_converted_to_metres(piezo_fmu):
    m = mp.resolve_mapping(piezo_fmu, "position", XY_IN, XY_OUT, XY_ENC,
                           {"omega_n_hz": 80.0, "zeta": 0.5, "slew_mm_s": "20 mm/s", "encoder_resolution_nm": "2 nm"},
                           ["x", "y"])
    assert m.axes == ("x", "y") and m.command == "position" and m.fixed_step_s is None
    x = m.inputs["x"]
    assert (x.name, x.value_reference, x.unit, x.factor, x.offset) == ("setpoint_x", 1, "mm", 0.001, 0.0)
    assert x.to_fmu(1e-5) == pytest.approx(0.01, rel=1e-15)          # 10 µm is 0.01 mm at the FMU's edge
    assert m.outputs["y"].to_si(0.01) == pytest.approx(1e-5, rel=1e-15)  # declared type Position: mm
    assert m.params["slew_mm_s"].value_fmu == pytest.approx(20.0) and m.params["slew_mm_s"].value_si == pytest.approx(0.02)
    assert m.params["encoder_resolution_nm"].value_fmu == pytest.approx(2.0)
    assert m.params["omega_n_hz"].value_fmu == 80.0 and m.notes == ()


def test_a_number_is_si_and_the_conversion_is_noted_once(piezo_fmu):
    m = mp.resolve_mapping(piezo_fmu, "position", XY_IN, XY_OUT, params={"slew_mm_s": 0.02, "travel_mm": "50 um"})
    assert m.params["slew_mm_s"].value_fmu == pytest.approx(20.0)
    assert m.params["travel_mm"].value_fmu == pytest.approx(0.05)
    assert m.notes == ("stage.params.slew_mm_s = 0.02 is taken as SI: 0.02 m/s = 20 mm/s in the FMU "
                       "(write '20 mm/s' to give it in mm/s)",)


def test_unit_to_si_from_definitions_declared_types_and_no_unit(piezo_fmu, piezo_fmu3):
    for path in (piezo_fmu, piezo_fmu3):
        md = read_model_description(str(path))
        assert mp.unit_to_si(md, "position_x") == (0.001, 0.0, "mm", mp.LENGTH)    # via its declared type
        assert mp.unit_to_si(md, "encoder_resolution_nm")[0] == pytest.approx(1e-9)
        assert mp.unit_to_si(md, "slew_mm_s")[3] == mp.LINEAR_VELOCITY
        assert mp.unit_to_si(md, "omega_n_hz") == (1.0, 0.0, "Hz", mp.FREQUENCY)
        assert mp.unit_to_si(md, "zeta") == (1.0, 0.0, None, None)                  # no unit: SI


def test_unit_offsets_and_units_known_by_name(piezo_fmu, tmp_path):
    path = patched(piezo_fmu, tmp_path / "u.fmu", [
        ('<Unit name="s">\n      <BaseUnit s="1" />\n    </Unit>',
         '<Unit name="s">\n      <BaseUnit s="1" />\n    </Unit>\n    <Unit name="degC">\n'
         '      <BaseUnit K="1" offset="273.15" />\n    </Unit>'),
        (X_SETPOINT, X_SETPOINT.replace('unit="mm"', 'unit="degC"'))])
    md = read_model_description(str(path), validate=False)
    assert mp.unit_to_si(md, "setpoint_x") == (1.0, 273.15, "degC", mp._dims(K=1))
    v = next(x for x in md.modelVariables if x.name == "setpoint_y")
    for name, factor in [("um", 1e-6), ("µm", 1e-6), ("μm", 1e-6), ("mrad", 1e-3), ("deg", math.pi / 180)]:
        v.unit, notes = name, []
        assert mp.unit_to_si(md, v, notes=notes)[0] == pytest.approx(factor)
        assert notes == [f"setpoint_y: the FMU does not define unit {name!r}; recognised by its name as "
                         f"{factor:g} x SI {'length' if 'm' in name and name != 'mrad' else 'angle'}"]
    v.unit = "furlong"
    with pytest.raises(InputError, match="'setpoint_y' has unit 'furlong': the FMU does not define it"):
        mp.unit_to_si(md, v)


def test_a_variable_without_unit_is_taken_as_si_and_said_once(piezo_fmu, tmp_path):
    path = patched(piezo_fmu, tmp_path / "nounit.fmu", [(X_SETPOINT, X_SETPOINT.replace('unit="mm" ', ""))])
    m = mp.resolve_mapping(path, "position", XY_IN, XY_OUT)
    assert m.inputs["x"].factor == 1.0 and m.inputs["y"].factor == 0.001
    assert [n for n in m.notes if "no unit" in n] == [
        "stage.inputs.x = 'setpoint_x': the FMU gives it no unit; taken as SI (m)"]


def test_a_unit_defined_against_its_name_is_taken_as_defined_and_noted(piezo_fmu, tmp_path):
    path = patched(piezo_fmu, tmp_path / "mm1.fmu", [('<BaseUnit m="1" factor="0.001" />', '<BaseUnit m="1" />')])
    m = mp.resolve_mapping(path, "position", XY_IN, XY_OUT)
    assert m.inputs["x"].factor == 1.0
    assert any("the FMU defines unit 'mm' as 1 x SI length, not the usual 0.001 x SI length" in n for n in m.notes)


# ----------------------------------------------------------------------------- one message per kind of mistake


def test_a_variable_that_does_not_exist_gets_close_names(piezo_fmu):
    assert only(piezo_fmu, inputs={"x": "setpont_x", "y": "setpoint_y"}) == (
        "stage.inputs.x = 'setpont_x': PiezoXY has no variable of that name (did you mean 'setpoint_x' or "
        "'setpoint_y'?); allowed: PiezoXY's Real inputs setpoint_x, setpoint_y")


def test_wrong_causality(piezo_fmu):
    found = problems(piezo_fmu, inputs={"x": "position_x", "y": "setpoint_y"},
                     outputs={"x": "setpoint_x", "y": "position_y"})
    assert found == [
        "stage.inputs.x = 'position_x': is an output of PiezoXY, not an input (did you mean 'setpoint_x'?); "
        "allowed: PiezoXY's Real inputs "
        "setpoint_x, setpoint_y",
        "stage.outputs.x = 'setpoint_x': is an input of PiezoXY, not an output (did you mean 'position_x'?); "
        "allowed: PiezoXY's Real outputs position_x, position_y, encoder_x, encoder_y"]


@pytest.mark.parametrize("name, fmi2_type, fmi3_type", [("ticks", "Integer", "Int32"), ("at_limit_x", "Boolean", "Boolean")])
def test_wrong_type(piezo_fmu, piezo_fmu3, name, fmi2_type, fmi3_type):
    assert only(piezo_fmu, encoder_outputs={"x": name}) == (
        f"stage.encoder_outputs.x = {name!r}: is {'an' if fmi2_type == 'Integer' else 'a'} {fmi2_type} output; a "
        "stage output must be a scalar Real; allowed: PiezoXY's Real outputs position_x, position_y, encoder_x, "
        "encoder_y")
    assert f"is {'an' if fmi3_type == 'Int32' else 'a'} {fmi3_type} output; a stage output must be a scalar Float64; " \
           "allowed: PiezoXY's Float64 outputs position_x" in only(piezo_fmu3, encoder_outputs={"x": name})


def test_a_driven_axis_needs_an_input_and_a_position_output(piezo_fmu):
    found = problems(piezo_fmu, inputs={"x": "setpoint_x"}, outputs={"x": "position_x"})
    assert found == [
        "stage.inputs.y: the servo drives axis 'y' (driven axes: x, y) but no FMU input is mapped to it; allowed: "
        "PiezoXY's Real inputs setpoint_x, setpoint_y",
        "stage.outputs.y: the servo drives axis 'y' (driven axes: x, y) but no FMU output reports its position; "
        "allowed: PiezoXY's Real outputs position_x, position_y, encoder_x, encoder_y"]


def test_half_mapped_axis_and_one_input_for_two_axes(piezo_fmu):
    found = problems(piezo_fmu, inputs={"x": "setpoint_x", "y": "setpoint_x", "z": "setpoint_y"},
                     outputs=XY_OUT)
    assert found == [
        "stage.outputs.z: axis 'z' has an input ('setpoint_y') but no position output; map both or neither; "
        "allowed: PiezoXY's Real outputs position_x, position_y, encoder_x, encoder_y",
        "stage.inputs.y = 'setpoint_x': is already the input of axis 'x'; allowed: one input per axis"]


def test_incompatible_unit_refused_naming_the_variable(piezo_fmu, tmp_path):
    path = patched(piezo_fmu, tmp_path / "s.fmu", [(Y_ENCODER, Y_ENCODER.replace('unit="mm"', 'unit="s"'))])
    assert only(path, encoder_outputs={"y": "encoder_y"}) == (
        "stage.encoder_outputs.y = 'encoder_y': has unit 's' (time); an encoder position of axis y must be a "
        "length (units such as m, mm, um, nm)")


def test_an_unknown_unit_is_refused_and_fmpys_complaint_is_a_note(piezo_fmu, tmp_path):
    path = patched(piezo_fmu, tmp_path / "fur.fmu", [(X_SETPOINT, X_SETPOINT.replace('unit="mm"', 'unit="furlong"'))])
    assert only(path) == ("stage.inputs.x = 'setpoint_x': 'setpoint_x' has unit 'furlong': the FMU does not define it "
                          "in its UnitDefinitions, and microservo does not know it (known: m, cm, mm, um, µm, μm, "
                          "micron, nm, rad, mrad, urad, µrad, μrad, deg, s, ms, Hz, 1, and the lengths and angles per "
                          "second)")
    m = mp.resolve_mapping(path, "position", {"y": "setpoint_y"}, {"y": "position_y"}, driven_axes=["y"])
    assert any(n.startswith("stage.fmu: fmpy's validation of PiezoXY:") and "furlong" in n for n in m.notes)


def test_velocity_commands_need_velocity_units(piezo_fmu):
    found = problems(piezo_fmu, command="velocity")
    assert found[0] == ("stage.inputs.x = 'setpoint_x': has unit 'mm' (length); a velocity command of axis x must "
                        "be a linear velocity (units such as m/s, mm/s, um/s)")
    assert len(found) == 2


def test_parameter_problems(piezo_fmu):
    found = problems(piezo_fmu, params={"zeta": -1.0, "omega_n_rad_s": 300.0, "position_x": 1.0, "slew_mm_z": 5,
                                        "travel_mm": "0.2 s", "omega_n_hz": "fast", "encoder_resolution_nm": True})
    by_key = {p.split(" = ")[0]: p for p in found}
    assert len(found) == 7
    assert problems(piezo_fmu, params={"zeta": "0.5 mm"}) == [
        "stage.params.zeta = '0.5 mm': 'zeta' has no unit in the FMU; allowed: a plain number"]
    assert by_key["stage.params.zeta"] == ("stage.params.zeta = -1.0: is -1 in the FMU, outside the range of 'zeta'; "
                                           "allowed: 0 .. 100")
    assert "'omega_n_rad_s' is a calculatedParameter, not a parameter that can be set (did you mean 'omega_n_hz'?)" \
        in by_key["stage.params.omega_n_rad_s"]
    assert "'position_x' is an output, not a parameter" in by_key["stage.params.position_x"]
    assert by_key["stage.params.slew_mm_z"] == (
        "stage.params.slew_mm_z = 5: PiezoXY has no variable 'slew_mm_z' (did you mean 'slew_mm_s'?); allowed: "
        "PiezoXY's parameters omega_n_hz, zeta, slew_mm_s, travel_mm, encoder_resolution_nm")
    assert "'s' is time, but 'travel_mm' is in 'mm' (length)" in by_key["stage.params.travel_mm"]
    assert by_key["stage.params.omega_n_hz"] == ("stage.params.omega_n_hz = 'fast': not a number with a unit; "
                                                 "allowed: a number (SI) or a string such as '60.0 Hz'")
    assert "allowed: a number (SI)" in by_key["stage.params.encoder_resolution_nm"]


def test_an_fmu_for_another_platform(piezo_fmu, tmp_path):
    fake = patched(piezo_fmu, tmp_path / "win.fmu", drop=("binaries/", "sources/"),
                   add={"binaries/win64/PiezoXY.dll": b"MZ not a library"})
    text = only(fake)
    assert text == (f"stage.fmu = {str(fake)!r}: PiezoXY has no binary for this platform: it needs "
                    "binaries/linux64/PiezoXY.so (FMI 2.0), the FMU has binaries/win64; allowed: an FMU exported "
                    "for linux64.")


def test_an_fmi2_fmu_with_only_an_fmi3_platform_folder_offers_its_sources(piezo_fmu, tmp_path):
    # fmpy.supported_platforms says 'linux64' for binaries/x86_64-linux, but FMU2Slave loads binaries/linux64
    with zipfile.ZipFile(piezo_fmu) as zf:
        so = zf.read("binaries/linux64/PiezoXY.so")
    fake = patched(piezo_fmu, tmp_path / "tuple.fmu", drop=("binaries/",), add={"binaries/x86_64-linux/PiezoXY.so": so})
    text = only(fake)
    assert "it needs binaries/linux64/PiezoXY.so (FMI 2.0), the FMU has binaries/x86_64-linux" in text
    assert "It ships its C sources: unzip it and build it here with `microservo fmu build --sources DIR" in text


def test_a_model_exchange_only_fmu(piezo_fmu, tmp_path):
    with zipfile.ZipFile(piezo_fmu) as zf:
        md = zf.read("modelDescription.xml").decode()
    start, end = md.index("<CoSimulation"), md.index("</CoSimulation>") + len("</CoSimulation>")
    fake = patched(piezo_fmu, tmp_path / "me.fmu", [(md[start:end], '<ModelExchange modelIdentifier="PiezoXY" />')])
    assert only(fake) == (f"stage.fmu = {str(fake)!r}: PiezoXY is a model-exchange-only FMU (no <CoSimulation>); "
                          "allowed: an FMU that supports co-simulation (export it for co-simulation, e.g. 'FMI for "
                          "Co-Simulation' in the exporting tool)")


@pytest.mark.parametrize("content, reason", [
    (b"garbage", "not a zip archive"),
    ({"foo.txt": b"x"}, "the archive has no modelDescription.xml"),
    ({"modelDescription.xml": b"<fmiModelDescription fmiVersion="}, "its modelDescription.xml cannot be read"),
    (None, "no such file"),
])
def test_an_unreadable_or_corrupt_file(tmp_path, content, reason):
    path = tmp_path / "bad.fmu"
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        with zipfile.ZipFile(path, "w") as zf:
            for k, v in content.items():
                zf.writestr(k, v)
    text = only(path)
    assert text.startswith(f"stage.fmu = {str(path)!r}: not a readable FMU ({reason}")
    assert text.endswith("allowed: an FMI 2.0 or 3.0 co-simulation .fmu (a zip with modelDescription.xml and a "
                         "binary for this platform)")


def test_a_fixed_step_fmu_without_a_usable_step(piezo_fixed_fmu, tmp_path):
    m = mp.resolve_mapping(piezo_fixed_fmu, "position", XY_IN, XY_OUT)
    assert m.fixed_step_s == 0.001
    assert m.notes == ("stage.fmu: PiezoXY cannot vary its communication step; it is stepped at its "
                       "DefaultExperiment stepSize 0.001 s, and each sample reads the last step at or before it",)
    for step, shown in (("", "none"), (' stepSize="0"', "0.0")):
        path = patched(piezo_fixed_fmu, tmp_path / "nostep.fmu", [(' stepSize="0.001"', step)])
        assert only(path) == (f"stage.fmu = {str(path)!r}: PiezoXY cannot vary its communication step "
                              "(canHandleVariableCommunicationStepSize=\"false\") and its DefaultExperiment gives no "
                              f"usable stepSize ({shown}); allowed: a fixed-step FMU that declares stepSize > 0 s")


def test_every_problem_at_once(piezo_fmu):
    with pytest.raises(ScenarioError) as info:
        mp.resolve_mapping(piezo_fmu, "position", {"x": "setpont_x"}, {"x": "setpoint_x", "y": "ticks"},
                           params={"zeta": 200}, driven_axes=["x", "y"])
    keys = [re.split(r"[ :]", p)[0] for p in info.value.problems]
    assert keys == ["stage.inputs.x", "stage.outputs.x", "stage.outputs.y", "stage.inputs.y", "stage.params.zeta"]
    assert str(info.value).startswith(f"stage.fmu {str(piezo_fmu)!r}: 5 problem(s):\n  stage.inputs.x = 'setpont_x'")


def test_inspect_fmu(piezo_fmu, piezo_fmu3, piezo_fixed_fmu, tmp_path):
    a = mp.inspect_fmu(piezo_fmu)
    assert (a.fmi_version, a.model_name, a.model_identifier, a.co_simulation, a.model_exchange) == \
        ("2.0", "PiezoXY", "PiezoXY", True, False)
    assert a.binary_dirs == ("linux64",) and a.has_binary and a.has_sources and a.variable_step is True
    b = mp.inspect_fmu(piezo_fmu3)
    assert b.fmi_major == 3 and b.expected_binary == "binaries/x86_64-linux/PiezoXY.so" and b.has_binary
    assert mp.inspect_fmu(piezo_fixed_fmu).variable_step is False
    with pytest.raises(InputError, match="not a readable FMU"):
        mp.inspect_fmu(tmp_path / "missing.fmu")
