"""A scenario's stage as an SSP system: its positioner FMU, the parameters the scenario sets on it,
and one system connector per command input and per position and encoder output.

Connector names are ``<axis>.command`` (the input the controller drives: a velocity command,
or a position set-point with ``stage.command = "position"``), ``<axis>.position`` (the output
the camera sees) and ``<axis>.encoder`` (the output the controller starts from), for every
axis the servo drives (``controller.dofs``). The built-in StageServo is exported with its
velocity inputs ``<axis>.v_cmd`` and its outputs ``<axis>.x_true``, ``<axis>.x_enc``; your own
FMU with the variables of its [stage] mapping.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fmpy import read_model_description

from microservo.cosim.components import stage_params
from microservo.cosim.scenario import Scenario
from microservo.errors import InputError
from microservo.fmus.build import fmu_file, fmu_path
from microservo.fmus.mapping import ParamSetting, resolve_mapping
from microservo.fmus.ssp.export import Component, Port, write_ssp

#: The element name of the stage in the SSD.
STAGE_ELEMENT = "stage"


@dataclass(frozen=True)
class ScenarioSystem:
    """What :func:`scenario_system` returns: the components, the system's ports, the command kind
    ("velocity" / "position"), the driven axes, and per axis the component variables of its command,
    position and encoder."""

    name: str
    components: tuple
    ports: tuple
    command: str
    axes: tuple
    variables: dict

    def write(self, path, stop_time: float | None = None) -> Path:
        """The SSP archive at ``path`` (:func:`microservo.fmus.ssp.export.write_ssp`)."""
        return write_ssp(path, self.name, self.components, self.ports, stop_time=stop_time)

    def stage_table(self) -> dict:
        """The [stage] keys that run the exported archive as the plant (``ssp`` to be filled in)."""
        return {"command": self.command,
                "inputs": {a: f"{a}.command" for a in self.axes},
                "outputs": {a: f"{a}.position" for a in self.axes},
                "encoder_outputs": {a: f"{a}.encoder" for a in self.axes if "encoder" in self.variables[a]}}


def _builtin_params(fmu: Path, params: dict) -> tuple[ParamSetting, ...]:
    md = read_model_description(str(fmu), validate=False)
    vars_ = {v.name: v for v in md.modelVariables}
    out = []
    for name, value in params.items():
        v = vars_[name]
        value = int(value) if v.type == "Integer" else float(value)
        out.append(ParamSetting(name, int(v.valueReference), v.type, value, value, v.unit))
    return tuple(out)


def scenario_system(scenario: Scenario) -> ScenarioSystem:
    """The scenario's stage as an SSP system (module docstring).

    Raises
    ------
    InputError
        The scenario's stage is itself an SSP, or the built-in stage would need position targets on
        Z (``focus.enabled``), which its exported velocity inputs cannot take.
    """
    st = scenario.stage
    driven = list(scenario.controller.dofs) + (["z"] if scenario.focus.enabled else [])
    if getattr(st, "ssp", ""):
        raise InputError(f"stage.ssp = {st.ssp!r}: the stage is already an SSP system; export a scenario whose "
                         "stage is the built-in StageServo or an FMU (stage.fmu)")
    if not st.fmu:
        if scenario.focus.enabled:
            raise InputError("focus.enabled = true: the focus servo sends the built-in stage's Z position targets, "
                             "and its exported system takes velocity commands; export with focus.enabled = false")
        fmu = Path(fmu_path())
        variables = {a: {"command": f"{a}.v_cmd", "position": f"{a}.x_true", "encoder": f"{a}.x_enc"} for a in driven}
        component = Component(STAGE_ELEMENT, fmu, _builtin_params(fmu, stage_params(scenario)))
        command = "velocity"
    else:
        m = resolve_mapping(fmu_file(Path(scenario.base_dir) / st.fmu), st.command, st.inputs, st.outputs, st.encoder_outputs,
                            st.params, driven, key="stage")
        variables = {}
        for a in m.axes:
            variables[a] = {"command": m.inputs[a].name, "position": m.outputs[a].name}
            if a in m.encoder_outputs:
                variables[a]["encoder"] = m.encoder_outputs[a].name
        component = Component(STAGE_ELEMENT, Path(m.info.path), tuple(m.params.values()))
        command = m.command
        driven = list(m.axes)
    ports = []
    for a in driven:
        v = variables[a]
        ports.append(Port(f"{a}.command", "input", STAGE_ELEMENT, v["command"]))
        ports.append(Port(f"{a}.position", "output", STAGE_ELEMENT, v["position"]))
        if "encoder" in v:
            ports.append(Port(f"{a}.encoder", "output", STAGE_ELEMENT, v["encoder"]))
    name = "StageServo" if not st.fmu else Path(st.fmu).stem
    return ScenarioSystem(name, (component,), tuple(ports), command, tuple(driven), variables)
