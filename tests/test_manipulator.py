"""The part's positioner: the example ManipulatorXYZ FMU (examples/manipulator_xyz) against its closed forms,
the scenario's [manipulator] table and its errors, build_manipulator, and FMUs named by their source folder."""
from __future__ import annotations

import math
import re
import shutil
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

from microservo.cosim import components
from microservo.cosim import scenario as sc
from microservo.cosim.batch import files
from microservo.errors import FMUParameterError, InputError, ScenarioError
from microservo.fmus import build
from microservo.fmus.interface import MODE_POSITION
from microservo.fmus.mapped import MappedStage
from microservo.fmus.mapping import resolve_mapping
from microservo.native import build as native_build

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SOURCES = EXAMPLES / "manipulator_xyz"
AXES3 = ("x", "y", "z")
WIRING = {"inputs": {a: f"setpoint_{a}" for a in AXES3},
          "outputs": {a: f"position_{a}" for a in AXES3},
          "encoder_outputs": {a: f"encoder_{a}" for a in AXES3}}
PARAM_KINDS = ("omega_n_hz", "zeta", "slew_mm_s", "travel_mm", "encoder_resolution_nm", "drift_um", "drift_tau_s")
#: No drift, no quantization, no slew limit to speak of (1000 m/s), on every axis: the plain 2nd-order axes.
PLAIN = {f"{k}_{a}": v for a in AXES3 for k, v in (("drift_um", 0.0), ("encoder_resolution_nm", 0.0),
                                                     ("slew_mm_s", 1e3))}


@pytest.fixture(scope="module")
def fmus(tmp_path_factory) -> dict:
    """ManipulatorXYZ built for FMI 2.0 and FMI 3.0 from the example's sources."""
    out = tmp_path_factory.mktemp("manipulator")
    return {v: build.build_from_sources(SOURCES, out / f"ManipulatorXYZ{v}.fmu", fmi_version=v) for v in (2, 3)}


def manipulator(fmu: Path, **params) -> MappedStage:
    return MappedStage(resolve_mapping(fmu, "position", WIRING["inputs"], WIRING["outputs"],
                                       WIRING["encoder_outputs"], params, AXES3, key="manipulator"))


def step(fmu: Path, target_m, h=1e-3, n=200, **params):
    with manipulator(fmu, **params) as m:
        s = m.step_samples(h, n, x_target=[*target_m, 0.0], mode=MODE_POSITION)
        return s.t_s.copy(), s.x_true.copy(), s.x_enc.copy()


def second_order_step(t, wn, zeta):
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2) from rest (zeta <= 1)."""
    if zeta == 1.0:
        return 1.0 - (1.0 + wn * t) * np.exp(-wn * t)
    wd = wn * math.sqrt(1.0 - zeta * zeta)
    return 1.0 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta * wn / wd * np.sin(wd * t))


# ----------------------------------------------------------------------------- the FMU as a file


def test_both_fmi_versions_build_and_validate(fmus):
    from fmpy.validation import validate_fmu

    for version, bindir, wrapper in ((2, "linux64", "fmi2_cosim.c"), (3, "x86_64-linux", "fmi3_cosim.c")):
        path = fmus[version]
        assert validate_fmu(str(path)) == []
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            # the files shared with examples/piezo_stage travel as files of their own in sources/
            assert zf.read("sources/piezo_model.c") == (EXAMPLES / "piezo_stage" / "piezo_model.c").read_bytes()
            md = ET.fromstring(zf.read("modelDescription.xml"))
        assert md.get("fmiVersion").startswith(str(version))
        assert f"binaries/{bindir}/ManipulatorXYZ.so" in names
        assert {f"sources/{n}" for n in ("manipulator_model.c", "manipulator_access.c", "manipulator_config.h",
                                         "piezo_config.h", "fmu_model.h", "fmu_api.h", wrapper)} <= names


def test_value_references_and_identity_agree_with_the_config_header():
    header = (SOURCES / "manipulator_config.h").read_text()
    base = {m.group(1).lower(): int(m.group(2)) for m in re.finditer(r"\bMX_VR_([A-Z_]+)\s*=\s*(\d+)", header)}
    kinds = [m.group(1).lower() for m in re.finditer(r"\bMX_([A-Z_]+)\s*=\s*\d+,", header.split("MxParam;")[0]
                                                     .split("typedef enum {")[-1])]
    assert tuple(kinds) == PARAM_KINDS
    want = {"time": base["time"], "ticks": base["ticks"]}
    for i, a in enumerate(AXES3):
        for name in ("setpoint", "position", "encoder", "drift", "at_limit"):
            want[f"{name}_{a}"] = base[name] + i
        for p, kind in enumerate(PARAM_KINDS):
            want[f"{kind}_{a}"] = base["params"] + 10 * p + i
    guid = re.search(r'#define MX_GUID "([^"]+)"', header).group(1)
    for name, token in (("modelDescription.xml", "guid"), ("modelDescription3.xml", "instantiationToken")):
        root = ET.parse(SOURCES / name).getroot()
        assert root.get(token) == guid
        md = {v.get("name"): int(v.get("valueReference")) for v in root.find("ModelVariables")}
        assert md == {k: v for k, v in want.items() if k != "time" or name.endswith("3.xml")}


# ----------------------------------------------------------------------------- dynamics against closed forms


def test_each_axis_steps_as_its_own_second_order_loop(fmus):
    """Axes with their own (wn, zeta) follow the closed-form step response to 1e-5 of the step."""
    params = {**PLAIN, "omega_n_hz_x": 40.0, "zeta_x": 0.8, "omega_n_hz_y": 55.0, "zeta_y": 0.5,
              "omega_n_hz_z": 25.0, "zeta_z": 1.0}
    target = np.array([10e-6, -20e-6, 5e-6])
    t, x, enc = step(fmus[3], target, **params)
    for i, a in enumerate(AXES3):
        ref = target[i] * second_order_step(t, 2 * math.pi * params[f"omega_n_hz_{a}"], params[f"zeta_{a}"])
        np.testing.assert_allclose(x[:, i], ref, rtol=0, atol=1e-5 * abs(target[i]), err_msg=a)
    np.testing.assert_array_equal(enc[:, :3], x[:, :3])  # no quantization, no drift: the encoder is the position
    # the axes differ: the 25 Hz, zeta 1 z axis is the slowest to 90 %
    t90 = [t[np.argmax(x[:, i] / target[i] >= 0.9)] for i in range(3)]
    assert t90[2] > t90[0] > t90[1]


def test_fmi2_and_fmi3_give_the_same_trajectory(fmus):
    target = (12e-6, 7e-6, -3e-6)
    _, x2, e2 = step(fmus[2], target, n=120)
    _, x3, e3 = step(fmus[3], target, n=120)
    np.testing.assert_array_equal(x2, x3)
    np.testing.assert_array_equal(e2, e3)


def test_the_slew_limit_bounds_the_speed_and_the_ramp_lags_by_2_zeta_over_wn(fmus):
    slew_mm_s, wn_hz, zeta = 0.5, 40.0, 0.8
    params = {**PLAIN, "slew_mm_s_x": f"{slew_mm_s} mm/s"}
    t, x, _ = step(fmus[3], (50e-6, 0.0, 0.0), h=1e-3, n=150, **params)
    v = np.diff(x[:, 0]) / np.diff(t)
    slew = slew_mm_s * 1e-3
    # the set-point moves at the slew rate; the axis's velocity follows it as a step response, overshooting by
    # exp(-pi zeta / sqrt(1 - zeta^2)) (1.5 %) at most
    assert v.max() <= slew * (1 + math.exp(-math.pi * zeta / math.sqrt(1 - zeta * zeta)))
    assert v.max() > slew  # it does reach the limit
    _, x_free, _ = step(fmus[3], (50e-6, 0.0, 0.0), h=1e-3, n=150, **PLAIN)
    assert np.diff(x_free[:, 0]).max() / 1e-3 > 10 * slew  # without the limit the same step is far faster
    wn = 2 * math.pi * wn_hz
    # on the ramp (r = slew t until 0.1 s), once the transient has decayed (zeta wn t > 16)
    on_ramp = (t > 16 / (zeta * wn)) & (t < 0.099)
    np.testing.assert_allclose(x[on_ramp, 0], slew * (t[on_ramp] - 2 * zeta / wn), rtol=0, atol=1e-12)
    assert x[-1, 0] == pytest.approx(50e-6, abs=1e-10)  # and then settles on the set-point


def test_a_hard_stop_holds_the_axis_at_its_travel(fmus):
    travel = 8e-6
    params = {**PLAIN, "travel_mm_z": travel, "zeta_z": 0.3}  # a number is SI: metres
    t, x, _ = step(fmus[3], (0.0, 0.0, 20e-6), h=5e-4, n=400, **params)
    z = x[:, 2]
    assert z.max() == pytest.approx(travel, rel=1e-12)
    assert z.max() <= travel * (1 + 1e-12)
    # the unconstrained response to the clamped set-point overshoots by about 37 %: the stop cut it off
    free = travel * second_order_step(t, 2 * math.pi * 25.0, 0.3)
    assert free.max() > 1.3 * travel
    assert np.sum(np.isclose(z, travel, rtol=1e-12, atol=0)) > 10  # it rests on the stop
    assert z[-1] == pytest.approx(travel, rel=1e-9)


def test_drift_follows_its_closed_form_in_the_position_but_not_the_encoder(fmus):
    d_um = {"x": 2.0, "y": -0.7, "z": 0.3}
    tau = {"x": 1.5, "y": 4.0, "z": 0.5}
    params = {**PLAIN}
    for a in AXES3:
        params[f"drift_um_{a}"] = f"{d_um[a]} um"
        params[f"drift_tau_s_{a}"] = tau[a]
    t, x, enc = step(fmus[2], (0.0, 0.0, 0.0), h=0.01, n=500, **params)
    for i, a in enumerate(AXES3):
        ref = d_um[a] * 1e-6 * -np.expm1(-t / tau[a])
        np.testing.assert_allclose(x[:, i], ref, rtol=1e-9, atol=1e-18, err_msg=a)
    np.testing.assert_array_equal(enc[:, :3], 0.0)  # the encoders do not see it: only vision does


def test_the_encoder_reads_whole_counts_of_its_resolution(fmus):
    q = 50e-9
    params = {**PLAIN, "encoder_resolution_nm_y": q}
    _, x, enc = step(fmus[3], (0.0, 1.234e-6, 0.0), h=2e-4, n=300, **params)
    counts = enc[:, 1] / q
    np.testing.assert_allclose(counts, np.round(counts), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.round(counts), np.floor(x[:, 1] / q + 0.5))
    assert np.abs(enc[:, 1] - x[:, 1]).max() <= q / 2 * (1 + 1e-9)
    assert len(np.unique(np.round(counts))) > 5  # it counts through the move
    assert np.round(counts[-1]) == 25  # 1.234 um = 24.68 counts


# ----------------------------------------------------------------------------- the scenario's [manipulator]


def scenario(fmu, **over) -> sc.Scenario:
    table = {"fmu": str(fmu), **WIRING, **over}
    return sc.from_dict({"manipulator": table})


def test_by_default_there_is_no_manipulator():
    s = sc.from_dict({})
    assert s.manipulator.fmu == ""
    with pytest.raises(InputError, match=r"^manipulator\.fmu = '': the scenario has no manipulator"):
        components.build_manipulator(s)
    assert ("manipulator", "fmu") in sc.FILE_KEYS


def test_the_manipulator_table_has_the_stage_tables_own_fmu_keys():
    own = ("fmu", "command", "inputs", "outputs", "encoder_outputs", "params", "travel_um", "max_speed_mm_s")
    names = [f.name for f in sc.dataclasses.fields(sc.ManipulatorSection)]
    assert tuple(names) == own
    assert set(own) <= {f.name for f in sc.dataclasses.fields(sc.StageSection)}
    assert "## [manipulator]" in sc.describe_markdown()


def test_build_manipulator_maps_x_y_and_z(fmus):
    s = scenario(fmus[3], params={"drift_um_x": 0.0, "drift_um_y": 0.0, "drift_um_z": 0.0})
    with components.build_manipulator(s) as m:
        assert (m.name, m.axes, m.commands, m.has_encoders) == ("ManipulatorXYZ", AXES3, ("position",), True)
        m.step_samples(1e-3, 300, x_target=[20e-6, -10e-6, 4e-6, 0.0], mode=MODE_POSITION)
        st = m.state()
        np.testing.assert_allclose(st.x_true[:3], [20e-6, -10e-6, 4e-6], atol=2e-9)  # one 2 nm count
        np.testing.assert_allclose(st.x_enc[:3], [20e-6, -10e-6, 4e-6], atol=1e-9 + 1e-15)
        assert st.x_true[3] == 0.0


def test_the_example_drift_is_on_by_default_and_seen_only_in_the_true_position(fmus):
    with components.build_manipulator(scenario(fmus[3])) as m:
        m.step_samples(0.05, 100, x_target=[0.0, 0.0, 0.0, 0.0], mode=MODE_POSITION)  # 5 s
        st = m.state()
    drift = np.array([1.5e-6, -1.0e-6, 0.4e-6]) * -math.expm1(-5.0 / 10.0)
    np.testing.assert_allclose(st.x_true[:3], drift, rtol=1e-9)
    np.testing.assert_array_equal(st.x_enc[:3], 0.0)


@pytest.mark.parametrize("over, problem", [
    ({"inputs": {"x": "setpoint_x", "y": "setpoint_y"}},
     "manipulator.inputs.z: the servo drives axis 'z' (driven axes: x, y, z) but no FMU input is mapped to it"),
    ({"outputs": {"x": "position_x", "y": "position_y", "z": "posiiton_z"}},
     "manipulator.outputs.z = 'posiiton_z': ManipulatorXYZ has no variable of that name (did you mean 'position_z'"),
    ({"encoder_outputs": {"x": "setpoint_x"}},
     "manipulator.encoder_outputs.x = 'setpoint_x': is an input of ManipulatorXYZ, not an output"),
    ({"params": {"omega_n_hz_w": 30.0}},
     "manipulator.params.omega_n_hz_w = 30.0: ManipulatorXYZ has no variable 'omega_n_hz_w' (did you mean"),
    ({"params": {"zeta_z": -1.0}}, "manipulator.params.zeta_z = -1.0: is -1 in the FMU, outside the range of 'zeta_z'"),
    ({"command": "torque"}, "manipulator.command = 'torque': must be one of"),
    ({"inputs": {"w": "setpoint_x"}}, "manipulator.inputs = {'w': 'setpoint_x'}: keys must be axis names"),
])
def test_manipulator_errors_name_the_key(fmus, over, problem):
    with pytest.raises(ScenarioError) as err:
        scenario(fmus[2], **over)
    assert any(p.startswith(problem) for p in err.value.problems), err.value.problems


def test_manipulator_keys_without_an_fmu_and_a_missing_fmu(tmp_path):
    with pytest.raises(ScenarioError) as err:
        sc.from_dict({"manipulator": {"inputs": {"x": "setpoint_x"}, "travel_um": 50.0}})
    assert err.value.problems == [
        "manipulator.inputs = {'x': 'setpoint_x'}: only with a manipulator.fmu (empty: no manipulator)",
        "manipulator.travel_um = 50.0: only with a manipulator.fmu (empty: no manipulator)"]
    with pytest.raises(ScenarioError) as err:
        sc.from_dict({"manipulator": {"fmu": "gone.fmu"}}, base_dir=tmp_path)
    assert err.value.problems == [f"manipulator.fmu = 'gone.fmu': no such file or folder ({tmp_path / 'gone.fmu'})"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ScenarioError) as err:
        sc.from_dict({"manipulator": {"fmu": "empty"}}, base_dir=tmp_path)
    assert err.value.problems[0].startswith("manipulator.fmu = 'empty': ")
    assert "no model description" in err.value.problems[0]


def test_a_parameter_the_fmu_rejects_names_the_manipulator_key(fmus):
    s = scenario(fmus[3], params={"travel_mm_z": 0.0})
    with pytest.raises(FMUParameterError, match=r"^manipulator\.params\.travel_mm_z = 0\.0: ManipulatorXYZ rejected "
                                                r"it .*parameter travel_mm_z = 0 is invalid"):
        components.build_manipulator(s)


# ----------------------------------------------------------------------------- an FMU named by its source folder


def test_a_source_folder_is_built_once_then_taken_from_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MICROSERVO_CACHE_DIR", str(tmp_path / "cache"))
    src = tmp_path / "rig" / "manipulator_xyz"
    shutil.copytree(SOURCES, src)  # the links to the piezo's shared files become files of the copy
    toml = tmp_path / "rig" / "assembly.toml"
    toml.write_text('[manipulator]\nfmu = "manipulator_xyz"\n'
                    'inputs = { x = "setpoint_x", y = "setpoint_y", z = "setpoint_z" }\n'
                    'outputs = { x = "position_x", y = "position_y", z = "position_z" }\n')
    before = len(native_build.BUILT)
    s = sc.load(toml)
    assert len(native_build.BUILT) == before + 1  # compiled on first use, while the scenario is checked
    first = native_build.BUILT[-1]
    assert first.parent == tmp_path / "cache" and first.name.startswith("ManipulatorXYZ-")
    with zipfile.ZipFile(first) as zf:  # the FMI 3.0 model description of the folder
        assert ET.fromstring(zf.read("modelDescription.xml")).get("fmiVersion") == "3.0"
    with components.build_manipulator(s) as m:  # a cache hit
        assert m.fmu_file == first
    assert build.fmu_file(src) == first
    assert len(native_build.BUILT) == before + 1
    # the key travels with a sweep as the build, and the scenario written out names the folder absolutely
    hashes: dict = {}
    got = files.task_files(s.to_dict(), str(toml.parent), hashes)
    assert got == {"manipulator.fmu": [native_build.sha256_file(first), ".fmu"]}
    assert files.wanted_files(hashes) == {(native_build.sha256_file(first), ".fmu"): first}
    assert f'fmu = "{src.resolve()}"' in sc.dumps(s)
    # a changed source is a new build
    (src / "manipulator_model.c").write_text((src / "manipulator_model.c").read_text() + "\n/* changed */\n")
    assert build.fmu_file(src) != first
    assert len(native_build.BUILT) == before + 2


def test_the_stage_fmu_may_name_a_source_folder_too(tmp_path):
    toml = tmp_path / "piezo.toml"
    toml.write_text(f'[stage]\nfmu = "{EXAMPLES / "piezo_stage"}"\ncommand = "position"\n'
                    'inputs = { x = "setpoint_x", y = "setpoint_y" }\n'
                    'outputs = { x = "position_x", y = "position_y" }\n')
    s = sc.load(toml)
    with components.build_stage(s) as stage:
        assert (stage.name, stage.axes) == ("PiezoXY", ("x", "y"))
        assert stage.fmu_file == build.fmu_file(EXAMPLES / "piezo_stage")
        stage.step_samples(1e-3, 100, x_target=[5e-6, 0.0, 0.0, 0.0], mode=MODE_POSITION)
        assert stage.state().x_true[0] == pytest.approx(5e-6, abs=2e-9)
    # `microservo check` keys a user's scenario by its stage FMU's bytes: those of the folder's build
    from microservo.analysis.check import fmu_hash

    assert fmu_hash(s) == native_build.sha256_file(build.fmu_file(EXAMPLES / "piezo_stage"))


def test_a_sweep_varies_a_manipulator_parameter(tmp_path):
    from microservo.cosim.batch import keys, spec

    assert keys.parse_key("manipulator.params") == ("must name one FMU parameter: manipulator.params.<name>, e.g. "
                                                   "manipulator.params.drift_um_x")
    (tmp_path / "s.toml").write_text(f"""
[run]
duration_s = 0.2

[manipulator]
fmu = "{SOURCES}"
inputs = {{ x = "setpoint_x", y = "setpoint_y", z = "setpoint_z" }}
outputs = {{ x = "position_x", y = "position_y", z = "position_z" }}
params = {{ drift_tau_s_x = 4.0 }}

[sweep.grid]
"manipulator.params.drift_um_x" = ["0.5 um", 2e-6]  # a number is SI: metres
""")
    sw = spec.load(tmp_path / "s.toml")
    assert sw.parameter_columns == ["manipulator.params.drift_um_x"]
    scs = [sc.from_dict(t.scenario, base_dir=t.base_dir) for t in sw.runs]
    assert [s.manipulator.params for s in scs] == [{"drift_tau_s_x": 4.0, "drift_um_x": "0.5 um"},
                                                   {"drift_tau_s_x": 4.0, "drift_um_x": 2e-6}]
    assert len({t.id for t in sw.runs}) == 2
    with components.build_manipulator(scs[1]) as m:  # the value reaches the FMU
        m.step_samples(0.01, 100, x_target=[0.0, 0.0, 0.0, 0.0], mode=MODE_POSITION)
        assert m.state().x_true[0] == pytest.approx(2e-6 * -math.expm1(-1.0 / 4.0), rel=1e-9)
    assert keys.numeric_kind(keys.parse_key("manipulator.params.drift_um_x")) == "float"
