"""An SSP system as the stage ([stage] ssp): a hand-written SSP of the two example FMUs (the built-in
StageServo and PiezoXY, connected through a unit conversion) runs as the plant, its parameter set
changes the stage's friction exactly as stage.params does, and bad SSPs are refused with every
problem at once, each naming its element."""
from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from hypothesis import given, settings
from hypothesis import strategies as st
from test_fuzz import PROFILE, check, run_cli

from microservo.cosim import components
from microservo.cosim import scenario as sc_mod
from microservo.cosim.loop.master import run_scenario
from microservo.cosim.metrics import step_metrics
from microservo.errors import ScenarioError
from microservo.fmus.build import fmu_path
from microservo.fmus.ssp import schema
from microservo.fmus.ssp.system import SystemStage

SSD_NS = ('xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription" '
          'xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon"')
SSV_NS = ('xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues" '
          'xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon"')
#: A sticky stage: 60 N of Coulomb friction on X (StageServo's default is 5 N); settles the 100X step sooner.
FRICTION = 60.0


def connector(name, kind, unit=None):
    return f'<ssd:Connector name="{name}" kind="{kind}"><ssc:Real{f" unit={chr(34)}{unit}{chr(34)}" if unit else ""}/></ssd:Connector>'


def connection(start_el, start, end_el, end):
    s = f'startElement="{start_el}" ' if start_el else ""
    e = f'endElement="{end_el}" ' if end_el else ""
    return f'<ssd:Connection {s}startConnector="{start}" {e}endConnector="{end}"/>'


def ssd(*, stage_binding=True, piezo_connectors=None, extra_connections=(), stage_source="resources/stage.fmu",
        position_unit="m", drop=()):
    """The hand-made system: the StageServo moves X and Y; PiezoXY follows the stage's X (its set-point, in mm,
    is the stage's x.x_true in m) and reports it as the system's 'follower_x'."""
    sys_conns = [connector("x_cmd", "input", "m/s"), connector("y_cmd", "input", "m/s"),
                 connector("x_pos", "output", position_unit), connector("y_pos", "output", "m"),
                 connector("x_enc", "output", "m"), connector("y_enc", "output", "m"),
                 connector("follower_x", "output", "mm")]
    stage_conns = [connector("x.v_cmd", "input", "m/s"), connector("y.v_cmd", "input", "m/s"),
                   connector("x.x_true", "output", "m"), connector("y.x_true", "output", "m"),
                   connector("x.x_enc", "output", "m"), connector("y.x_enc", "output", "m")]
    piezo_conns = piezo_connectors or [connector("setpoint_x", "input", "mm"), connector("position_x", "output", "mm")]
    binding = ('<ssd:ParameterBindings><ssd:ParameterBinding source="resources/friction.ssv"/></ssd:ParameterBindings>'
               if stage_binding else "")
    conns = [connection("", "x_cmd", "stage", "x.v_cmd"), connection("", "y_cmd", "stage", "y.v_cmd"),
             connection("stage", "x.x_true", "", "x_pos"), connection("stage", "y.x_true", "", "y_pos"),
             connection("stage", "x.x_enc", "", "x_enc"), connection("stage", "y.x_enc", "", "y_enc"),
             connection("stage", "x.x_true", "piezo", "setpoint_x"),
             connection("piezo", "position_x", "", "follower_x"), *extra_connections]
    conns = [c for c in conns if not any(d in c for d in drop)]
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription {SSD_NS} version="1.0" name="StageWithFollower">
  <ssd:System name="StageWithFollower">
    <ssd:Connectors>{''.join(sys_conns)}</ssd:Connectors>
    <ssd:Elements>
      <ssd:Component name="stage" source="{stage_source}">
        <ssd:Connectors>{''.join(stage_conns)}</ssd:Connectors>{binding}
      </ssd:Component>
      <ssd:Component name="piezo" source="resources/PiezoXY.fmu">
        <ssd:Connectors>{''.join(piezo_conns)}</ssd:Connectors>
      </ssd:Component>
    </ssd:Elements>
    <ssd:Connections>{''.join(conns)}</ssd:Connections>
  </ssd:System>
  <ssd:Units>
    <ssc:Unit name="m"><ssc:BaseUnit m="1"/></ssc:Unit>
    <ssc:Unit name="mm"><ssc:BaseUnit m="1" factor="0.001"/></ssc:Unit>
    <ssc:Unit name="m/s"><ssc:BaseUnit m="1" s="-1"/></ssc:Unit>
    <ssc:Unit name="s"><ssc:BaseUnit s="1"/></ssc:Unit>
  </ssd:Units>
</ssd:SystemStructureDescription>
"""


def ssv(value: str = f'<ssv:Real value="{FRICTION}" unit="N"/>', name="x.F_coulomb") -> str:
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<ssv:ParameterSet {SSV_NS} version="1.0" name="sticky">
  <ssv:Parameters><ssv:Parameter name="{name}">{value}</ssv:Parameter></ssv:Parameters>
  <ssv:Units><ssc:Unit name="N"><ssc:BaseUnit kg="1" m="1" s="-2"/></ssc:Unit></ssv:Units>
</ssv:ParameterSet>
"""


def archive(folder: Path, piezo_fmu: Path, ssd_text: str, ssv_text: str | None = None) -> Path:
    path = folder / "system.ssp"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("SystemStructure.ssd", ssd_text)
        z.write(fmu_path(), "resources/stage.fmu")
        z.write(piezo_fmu, "resources/PiezoXY.fmu")
        if ssv_text is not None:
            z.writestr("resources/friction.ssv", ssv_text)
    return path


STAGE_TABLE = """
[run]
duration_s = 1.0
[stage]
ssp = "system.ssp"
command = "velocity"
inputs = { x = "x_cmd", y = "y_cmd" }
outputs = { x = "x_pos", y = "y_pos" }
encoder_outputs = { x = "x_enc", y = "y_enc" }
"""


def scenario(folder: Path, table: str = STAGE_TABLE):
    (folder / "s.toml").write_text(table)
    return sc_mod.load(folder / "s.toml")


def settle(sc):
    run = run_scenario(sc)
    return run, step_metrics(run.vision.t_s, run.vision.error_px, run.step_vector_px, sc.controller.deadband_px)


def test_the_hand_made_ssp_is_valid_ssp_1_0():
    assert schema.problems(ssd()) == []
    assert schema.problems(ssv(), "ssv") == []


def test_its_friction_parameter_set_changes_settling_exactly_as_stage_params_does(tmp_path, piezo_fmu):
    plain, sticky = tmp_path / "plain", tmp_path / "sticky"
    plain.mkdir(), sticky.mkdir()
    archive(plain, piezo_fmu, ssd(stage_binding=False))
    archive(sticky, piezo_fmu, ssd(), ssv())
    runs = {}
    for name, sc in (("ssp", scenario(plain)), ("ssp+ssv", scenario(sticky)),
                     ("builtin", sc_mod.from_dict({"run": {"duration_s": 1.0}})),
                     ("builtin+params", sc_mod.from_dict({"run": {"duration_s": 1.0},
                                                          "stage": {"params": {"x.F_coulomb": FRICTION}}}))):
        runs[name] = settle(sc)
    ssp_change = runs["ssp+ssv"][1].settling_time_s - runs["ssp"][1].settling_time_s
    params_change = runs["builtin+params"][1].settling_time_s - runs["builtin"][1].settling_time_s
    assert params_change == pytest.approx(-1 / 30)  # 0.1 s -> 0.0667 s: the sticky stage overshoots less
    assert ssp_change == params_change
    # the positions themselves: the system's stage is the built-in one, stepped by the system's master
    for a, b in (("ssp", "builtin"), ("ssp+ssv", "builtin+params")):
        np.testing.assert_array_equal(runs[a][0].stage.x_true[:, :2], runs[b][0].stage.x_true[:, :2])


def test_the_follower_gets_the_stage_position_through_the_unit_conversion(tmp_path, piezo_fmu):
    archive(tmp_path, piezo_fmu, ssd(stage_binding=False))
    stage = components.build_stage(scenario(tmp_path))
    try:
        assert isinstance(stage, SystemStage) and stage.axes == ("x", "y")
        assert [c.name for c in stage.plan.components] == ["stage", "piezo"]
        (link,) = stage.plan.links
        assert (link.start.name, link.end.name, link.gain, link.bias) == ("x.x_true", "setpoint_x", 1000.0, 0.0)
        s = stage.step_samples(1 / 300, 300, v_cmd=[5e-5, 0, 0, 0])  # 50 µm/s for 1 s: 50 µm, inside the travel
        piezo = stage._units[1]
        vr = {v.name: v.valueReference for v in read_model_description(str(piezo_fmu)).modelVariables}
        follower_mm, setpoint_mm = piezo.backend.fmu.getReal([vr["position_x"], vr["setpoint_x"]])
        # the set-point is the stage's x at the last communication point, in mm
        assert setpoint_mm == pytest.approx(s.x_true[-1, 0] * 1e3, rel=1e-12)
        assert s.x_true[-1, 0] == pytest.approx(5e-5, rel=0.02)
        # the follower lags by about one step h (the held input) and its own dynamics: 50 µm/s x ~ 3 ms
        assert 0 < setpoint_mm - follower_mm < 5e-5 * 1e3 * 0.01
    finally:
        stage.close()


BAD = {
    "missing component": (dict(extra_connections=[connection("manipulator", "position", "piezo", "setpoint_y")]),
                          "connection 9 (manipulator.position -> piezo.setpoint_y): no component 'manipulator' in the "
                          "system"),
    "missing FMU": (dict(stage_source="resources/StageServo.fmu"),
                    "component 'stage' source 'resources/StageServo.fmu': no such file in the archive"),
    "connector of the wrong unit": (dict(position_unit="s"),
                                    "connection 3 (stage.x.x_true -> x_pos): its start is in 'm' (length) and its end "
                                    "in 's' (time); allowed: two ends of one quantity"),
    "component connector of the wrong unit": (
        dict(piezo_connectors=[connector("setpoint_x", "input", "m/s"), connector("position_x", "output", "mm")]),
        "connector 'piezo.setpoint_x' has unit 'm/s', but PiezoXY gives 'setpoint_x' in 'mm' (length)"),
    "algebraic loop": (dict(extra_connections=[connection("stage", "x.x_enc", "stage", "x.x_target")]),
                       "algebraic loop stage.x.x_enc -> stage.x.x_target -> stage.x.x_enc"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_ssp_gets_one_clear_message_naming_the_element(case, tmp_path, piezo_fmu):
    kwargs, message = BAD[case]
    archive(tmp_path, piezo_fmu, ssd(stage_binding=False, **kwargs))
    with pytest.raises(ScenarioError) as info:
        scenario(tmp_path)
    assert len(info.value.problems) == 1, info.value.problems
    assert message in info.value.problems[0]
    assert info.value.problems[0].startswith("stage.")


def test_a_parameter_of_the_wrong_type_names_it(tmp_path, piezo_fmu):
    archive(tmp_path, piezo_fmu, ssd(), ssv('<ssv:Integer value="60"/>'))
    with pytest.raises(ScenarioError) as info:
        scenario(tmp_path)
    assert info.value.problems == [
        "stage.ssp = 'system.ssp': component 'stage': parameter set 'resources/friction.ssv' parameter 'x.F_coulomb': "
        "is given as ssv:Integer, but StageServo's 'x.F_coulomb' is Real; allowed: <ssv:Real value=...>"]


def test_every_problem_is_listed_at_once(tmp_path, piezo_fmu):
    kwargs = dict(position_unit="s", extra_connections=[connection("manipulator", "position", "piezo", "setpoint_y")])
    archive(tmp_path, piezo_fmu, ssd(**kwargs), ssv('<ssv:Boolean value="true"/>'))
    with pytest.raises(ScenarioError) as info:
        scenario(tmp_path, STAGE_TABLE.replace('"y_cmd"', '"y_comand"'))
    problems = info.value.problems
    assert len(problems) == 4, problems
    assert ["ssv:Boolean" in problems[0], "connection 3 (stage.x.x_true -> x_pos)" in problems[1],
            "no component 'manipulator'" in problems[2],
            "stage.inputs.y = 'y_comand'" in problems[3] and "did you mean 'y_cmd'" in problems[3]] == [True] * 4


def test_stage_params_and_fmu_are_refused_beside_an_ssp(tmp_path, piezo_fmu):
    archive(tmp_path, piezo_fmu, ssd(stage_binding=False))
    shutil.copyfile(piezo_fmu, tmp_path / "PiezoXY.fmu")
    table = STAGE_TABLE.replace('ssp = "system.ssp"', 'ssp = "system.ssp"\nfmu = "PiezoXY.fmu"\nparams = { zeta = 1 }')
    with pytest.raises(ScenarioError) as info:
        scenario(tmp_path, table)
    first, second = info.value.problems[:2]
    assert first.startswith("stage.fmu = 'PiezoXY.fmu' and stage.ssp = 'system.ssp': name either")
    assert second.startswith("stage.params = {'zeta': 1}: with stage.ssp the parameters are the SSP's parameter sets")


def test_the_camera_can_see_a_component_fed_by_an_internal_connection_fmi2_and_fmi3_alike(tmp_path, piezo_fmu,
                                                                                           piezo_fmu3):
    """X seen through the follower: stage -> piezo (m -> mm) -> the camera, closed loop; the FMI 3.0 build of the
    follower gives the same run bit for bit."""
    table = STAGE_TABLE.replace('outputs = { x = "x_pos", y = "y_pos" }', 'outputs = { x = "follower_x", y = "y_pos" }')
    table = table.replace('encoder_outputs = { x = "x_enc", y = "y_enc" }\n', "")
    runs = []
    for name, fmu in (("fmi2", piezo_fmu), ("fmi3", piezo_fmu3)):
        (tmp_path / name).mkdir()
        archive(tmp_path / name, fmu, ssd(stage_binding=False))
        runs.append(settle(scenario(tmp_path / name, table)))
    (run2, m2), (run3, m3) = runs
    assert run2.status == "ok" and m2.settling_time_s is not None and m2.settling_time_s < 0.5
    np.testing.assert_array_equal(run2.stage.x_true, run3.stage.x_true)
    assert run2.stage.x_enc[-1, 0] == run2.stage.x_true[-1, 0]  # no encoder mapped: the encoder is the position


@pytest.mark.parametrize("which", ["builtin", "piezo rig"])
def test_an_exported_scenario_runs_as_the_plant_as_the_scenario_itself_does(which, tmp_path, piezo_fmu):
    from microservo.cosim.ssp_system import scenario_system

    if which == "builtin":
        base = sc_mod.from_dict({"run": {"duration_s": 1.0}, "stage": {"params": {"x.F_coulomb": FRICTION}}})
    else:  # position set-points in mm, parameters in the FMU's units
        shutil.copyfile(piezo_fmu, tmp_path / "PiezoXY.fmu")
        shutil.copyfile(Path(__file__).resolve().parents[1] / "examples" / "custom_rig.toml", tmp_path / "rig.toml")
        base = sc_mod.load(tmp_path / "rig.toml", ["run.duration_s=1.0"])
    system = scenario_system(base)
    system.write(tmp_path / "exported.ssp")
    t = system.stage_table()
    table = "[run]\nduration_s = 1.0\n[stage]\nssp = \"exported.ssp\"\n" + "".join(
        f"{k} = {{ {', '.join(f'{a} = {chr(34)}{v}{chr(34)}' for a, v in val.items())} }}\n" if isinstance(val, dict)
        else f'{k} = "{val}"\n' for k, val in t.items())
    body = (tmp_path / "rig.toml").read_text().split("[stage]")[0] if which != "builtin" else ""
    imported = scenario(tmp_path, body + table)
    a, b = run_scenario(base), run_scenario(imported)
    assert a.status == b.status == "ok"
    # the built-in stage bit for bit; the piezo to rounding (its own stage steps by differences of times)
    atol = 0.0 if which == "builtin" else 1e-18
    np.testing.assert_allclose(a.stage.x_true, b.stage.x_true, rtol=0, atol=atol)
    np.testing.assert_allclose(a.stage.x_enc, b.stage.x_enc, rtol=0, atol=atol)


MUTATIONS = st.tuples(st.integers(0, 10 ** 6), st.sampled_from(["drop element", "drop attribute", "set attribute",
                                                                 "duplicate element"]),
                      st.one_of(st.text(max_size=10), st.sampled_from(["", "stage", "piezo", "x.x_true", "m", "mm",
                                                                       "s", "1e400", "nan", "-1", "input", "output",
                                                                       "resources/friction.ssv", "true"])))


def mutate(text: str, ns: dict, cases) -> str:
    """``text`` with the elements and attributes ``cases`` pick dropped, duplicated or set (a value may make
    the document not XML at all: that is a case too)."""
    import copy
    import xml.etree.ElementTree as ET

    for prefix, uri in ns.items():
        ET.register_namespace(prefix, uri)
    root = ET.fromstring(text)
    for pick, action, value in cases:
        nodes = [(parent, child) for parent in root.iter() for child in parent]
        if not nodes:
            break
        parent, node = nodes[pick % len(nodes)]
        if action == "drop element":
            parent.remove(node)
        elif action == "duplicate element":
            parent.append(copy.deepcopy(node))
        elif node.attrib:
            name = sorted(node.attrib)[pick % len(node.attrib)]
            if action == "drop attribute":
                del node.attrib[name]
            else:
                node.set(name, value)
    return ET.tostring(root, encoding="unicode")


@pytest.mark.slow
@settings(settings.get_profile(PROFILE))
@given(ssd_cases=st.lists(MUTATIONS, min_size=1, max_size=3), ssv_cases=st.lists(MUTATIONS, max_size=2))
def test_fuzzed_ssps_are_refused_with_the_element_named_or_run(tmp_path_factory, piezo_fmu, ssd_cases, ssv_cases):
    d = tmp_path_factory.mktemp("ssp")
    ns_ssd = {"ssd": schema.NS["ssd"], "ssc": schema.NS["ssc"]}
    ns_ssv = {"ssv": schema.NS["ssv"], "ssc": schema.NS["ssc"]}
    archive(d, piezo_fmu, mutate(ssd(), ns_ssd, ssd_cases), mutate(ssv(), ns_ssv, ssv_cases))
    (d / "s.toml").write_text(STAGE_TABLE)
    rc, err = run_cli(["run", str(d / "s.toml"), "--out", str(d / "r"), "--set", "run.duration_s=0.1"])
    check(rc, err, ["stage."])


def test_the_worked_example_of_the_docs_builds_and_runs(tmp_path, piezo_fmu):
    """examples/stage_with_piezo as docs/ssp.md makes it: the two FMUs into resources/, zipped with the SSD."""
    import subprocess
    import sys

    src = Path(__file__).resolve().parents[1] / "examples" / "stage_with_piezo"
    work = tmp_path / "stage_with_piezo"
    shutil.copytree(src, work)
    shutil.copyfile(fmu_path(), work / "resources" / "StageServo.fmu")
    shutil.copyfile(piezo_fmu, work / "resources" / "PiezoXY.fmu")
    subprocess.run([sys.executable, "-m", "zipfile", "-c", "../StageWithPiezo.ssp", "SystemStructure.ssd",
                    "resources"], cwd=work, check=True)
    assert schema.problems((work / "SystemStructure.ssd").read_bytes()) == []
    assert schema.problems((work / "resources" / "sticky.ssv").read_bytes(), "ssv") == []
    sc = sc_mod.load(work / "stage_with_piezo.toml", ["run.duration_s=0.5"])
    stage = components.build_stage(sc)
    try:
        assert stage.parameters()["stage.x.F_coulomb"].start == 60.0
    finally:
        stage.close()
    run, m = settle(sc)
    assert run.status == "ok" and m.settling_time_s is not None


def test_libcosim_steps_the_internal_connection_as_microservo_does(tmp_path, piezo_fmu):
    """The hand-made system open-loop in both masters: 50 µm/s on X for 0.3 s; the follower (PiezoXY, fed by the
    stage's x.x_true through the m -> mm connection) agrees within 5 % of a PID tick of the stage's motion, once
    libcosim's missing unit conversion is made up for: both hold the connection's value over a step."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver

    from microservo.analysis.ssp_check import libcosim_copy

    ssp = archive(tmp_path, piezo_fmu, ssd(stage_binding=False))
    stage = components.build_stage(scenario(tmp_path))
    h, n, v = 1 / 300, 90, 5e-5
    vr_p = {x.name: x.valueReference for x in read_model_description(str(piezo_fmu)).modelVariables}
    vr_s = {x.name: x.valueReference for x in read_model_description(str(fmu_path())).modelVariables}
    piezo = stage._units[1]
    ours = []
    try:
        for _ in range(n):
            stage.step_samples(h, 1, v_cmd=[v, 0, 0, 0])
            ours.append(piezo.backend.fmu.getReal([vr_p["position_x"]])[0])
    finally:
        stage.close()
    log_output_level(CosimLogLevel.ERROR)
    ex = CosimExecution.from_ssp_file(str(libcosim_copy(ssp, tmp_path / "lc.ssp")), step_size=int(np.ceil(h * 1e9)))
    index = {i.name.decode(): i.index for i in ex.slave_infos()}
    manip, obs = CosimManipulator.create_override(), CosimObserver.create_last_value()
    ex.add_manipulator(manip)
    ex.add_observer(obs)
    manip.slave_real_values(index["stage"], [vr_s["x.v_cmd"]], [v])
    theirs = []
    for _ in range(n):
        ex.step(1)
        theirs.append(obs.last_real_values(index["piezo"], [vr_p["position_x"]])[0])
    ours, theirs = np.array(ours), np.array(theirs)
    assert ours[-1] == pytest.approx(v * n * h * 1e3, rel=0.05)  # mm: the follower is where the stage is
    # libcosim passes the value across the connection without converting its unit: the stage's metres arrive
    # as the piezo's millimetres, 1000 times too small (docs/ssp.md)
    assert theirs[-1] == pytest.approx(ours[-1] / 1000, rel=1e-3)
    tick_mm = v * 1e3 / 2200.0  # the stage's motion in one PID tick, mm
    assert np.max(np.abs(ours - 1000 * theirs)) < 0.05 * tick_mm


@pytest.mark.parametrize("suppress, factor", [(False, 1.0), (True, 1e-3)])
def test_suppressed_unit_conversion_leaves_an_output_in_the_system_connectors_unit(tmp_path, piezo_fmu, suppress,
                                                                                   factor):
    """The stage's x.x_true (m) into a system connector in mm: converted, it reads the same length in SI; with
    suppressUnitConversion the raw metres arrive as millimetres, so the system reads 1e-3 of it."""
    from microservo.fmus.ssp.read import check_system

    text = ssd(stage_binding=False, position_unit="mm")
    if suppress:
        text = text.replace('startConnector="x.x_true" endConnector="x_pos"',
                            'startConnector="x.x_true" endConnector="x_pos" suppressUnitConversion="true"')
        assert "suppressUnitConversion" in text
    path = archive(tmp_path, piezo_fmu, text)
    plan, problems = check_system(path, "velocity", {"x": "x_cmd", "y": "y_cmd"}, {"x": "x_pos", "y": "y_pos"},
                                  {"x": "x_enc", "y": "y_enc"}, ("x", "y"))
    assert not problems, problems
    assert plan.outputs["x"].factor == pytest.approx(factor) and plan.outputs["y"].factor == 1.0


def test_a_nameless_component_beside_a_broken_one_is_listed_not_a_crash(tmp_path, piezo_fmu):
    text = ssd(stage_binding=False, stage_source="resources/StageServo.fmu").replace(
        '<ssd:Component name="piezo" ', '<ssd:Component ')
    archive(tmp_path, piezo_fmu, text)
    with pytest.raises(ScenarioError) as info:
        scenario(tmp_path)
    text = "\n".join(info.value.problems)
    assert "component (source 'resources/PiezoXY.fmu') has no name" in text
    assert "component 'stage' source 'resources/StageServo.fmu': no such file in the archive" in text
