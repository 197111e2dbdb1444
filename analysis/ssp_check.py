"""The stage cross-checked in a second co-simulation engine: the scenario's exported SSP system run
open-loop in libcosim with the command time series of a microservo run, beside microservo's own
stepping of the same FMU with the same commands.

The commands are the run's ``vision.command`` u(k), held over [kT, (k+1)T]. A velocity stage's
inputs get u(k); a position stage's get the set-point s(k) = s(k-1) + u(k) T, s(-1) the encoder
at the start (:class:`microservo.cosim.loop.drive.StageDrive`). Both engines step at the stage
rate h = T / run.stage_samples_per_frame and the outputs are compared at every step.

The difference is given per output in its unit (SI) and in PID ticks of motion,

    ticks = max_i |x_lc(t_i) - x_ms(t_i)| / (v_max * tick_s),

``v_max`` the stage's fastest motion in microservo's run (the largest step between successive samples of a
driven axis, over h; of the linear axes in m/s, and for THETA's outputs THETA's own in rad/s) and
``tick_s`` the built-in stage's PID period 1 / pid_rate_hz (for your own FMU, which has no PID of
microservo's, the stage sample period h). The check passes when every output is within
:data:`TOLERANCE_TICKS`.

libcosim (``libcosimpy``, FMI 1.0 and 2.0 only) reads the archive's components, parameter sets and
connections between components, but not the connections to the system's own connectors (it
requires both elements of a connection). It is given the archive less those connections and
drives the components' inputs itself, by the names the SSD wires to the system's connectors.
Its clock counts integer nanoseconds, so its step is h rounded up to the next nanosecond: its
communication points then fall on or just after microservo's (N steps: at most N ns after), never
just before a PID tick that microservo's reach.
"""
from __future__ import annotations

import math
import re
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fmpy import read_model_description

from microservo.cosim import components
from microservo.cosim.loop.drive import StageDrive
from microservo.cosim.loop.master import run_scenario, timed
from microservo.cosim.scenario import Scenario
from microservo.cosim.ssp_system import scenario_system
from microservo.errors import InputError, SetupError
from microservo.fmus.axes import AXIS_INDEX
from microservo.fmus.mapping import unit_to_si, variable_unit
from microservo.fmus.parameters import parameter_defaults

#: The largest difference allowed, PID ticks of motion.
TOLERANCE_TICKS = 1.0


@dataclass(frozen=True)
class OutputDifference:
    """One output's largest difference between the engines, in SI (m, rad), in the FMU's unit of the output
    (``unit``, None: SI) and in PID ticks of motion."""

    name: str
    diff_si: float
    ticks: float
    unit: str | None = None
    diff_unit: float = math.nan


@dataclass(frozen=True)
class CrossCheck:
    """What :func:`cross_check` found (module docstring)."""

    outputs: tuple
    tick_s: float
    v_max: float  # the linear axes' fastest motion (m/s), as printed; THETA's outputs use THETA's own (rad/s)
    step_ns: int
    n_steps: int
    replay_vs_run_m: float
    tolerance_ticks: float = TOLERANCE_TICKS

    @property
    def ok(self) -> bool:
        return all(o.ticks <= self.tolerance_ticks for o in self.outputs)


def _libcosim():
    try:
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
        from libcosimpy.CosimManipulator import CosimManipulator
        from libcosimpy.CosimObserver import CosimObserver
    except ImportError:
        raise SetupError("the cross-check runs libcosim: pip install 'microservo[ssp]'") from None
    log_output_level(CosimLogLevel.ERROR)
    return CosimExecution, CosimManipulator, CosimObserver


def libcosim_copy(ssp: Path, out: Path) -> Path:
    """``ssp`` with the connections to the system's own connectors left out (module docstring)."""
    with zipfile.ZipFile(ssp) as z:
        with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as o:
            for name in z.namelist():
                data = z.read(name)
                if name == "SystemStructure.ssd":
                    text = data.decode("utf-8")
                    text = re.sub(r"\s*<ssd:Connection (?![^>]*startElement=)[^>]*/>", "", text)
                    text = re.sub(r"\s*<ssd:Connection (?![^>]*endElement=)[^>]*/>", "", text)
                    text = re.sub(r"\s*<ssd:Connections>\s*</ssd:Connections>", "", text)
                    data = text.encode("utf-8")
                o.writestr(name, data)
    return out


def command_inputs(scenario: Scenario, commands: np.ndarray, start: np.ndarray, command: str) -> np.ndarray:
    """(K, n_dofs) stage input per frame: u(k) (velocity), or s(k) = s(k-1) + u(k) T from ``start`` (position)."""
    if command == "velocity":
        return commands.copy()
    T = 1.0 / scenario.run.frame_rate_hz
    return start[None, :] + np.cumsum(commands * T, axis=0)


def _check_out(path: Path) -> None:
    """``--ssp``: a file that can be written (its folder made if it is missing)."""
    if path.is_dir():
        raise InputError(f"--ssp {path}: is a folder; allowed: the path of the archive to write")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--ssp {path}: {exc.strerror or exc}; allowed: a file path in a folder you can write") from None
    if not path.parent.is_dir():
        raise InputError(f"--ssp {path}: {path.parent} is not a folder; allowed: a file path in a folder")


def cross_check(scenario: Scenario, ssp_out: Path | None = None) -> CrossCheck:
    """Run the scenario, replay its commands open-loop in microservo and in libcosim, compare (module docstring).

    Raises
    ------
    InputError
        The scenario's commands take effect inside a frame ([timing]), which a per-frame time series
        cannot replay, or its stage cannot be exported (:func:`scenario_system`).
    """
    if timed(scenario.timing):
        raise InputError("timing: the commands of this scenario take effect inside frames (timing.readout_s, "
                         "compute_s or jitter); the cross-check replays one command per frame; set them to 0")
    system = scenario_system(scenario)
    comp = system.components[0]
    version = str(read_model_description(str(comp.fmu), validate=False).fmiVersion)
    if not version.startswith(("1.", "2.")):
        raise InputError(f"stage.fmu = {scenario.stage.fmu!r}: an FMI {version} FMU; libcosim (libcosimpy 0.0.6) "
                         "runs FMI 1.0 and 2.0 FMUs only, so cross-check the FMI 2.0 build of the same sources")
    CosimExecution, CosimManipulator, CosimObserver = _libcosim()
    if ssp_out is not None:  # before the run: a bad --ssp is said at once
        _check_out(Path(ssp_out))
    run = run_scenario(scenario)
    T = 1.0 / scenario.run.frame_rate_hz
    n = scenario.run.stage_samples_per_frame
    h = T / n
    dofs = list(scenario.controller.dofs)
    u = np.asarray(run.vision.command, dtype=float)
    # microservo's open-loop stepping of the same stage with the same commands
    stage = components.build_stage(scenario)
    try:
        drive = StageDrive(stage, dofs, scenario.stage.command)
        start = np.array([stage.state().x_enc[AXIS_INDEX[d]] for d in dofs])
        rows = [stage.state()]
        true, enc = [np.array(rows[0].x_true)], [np.array(rows[0].x_enc)]
        for k in range(len(u)):
            s = drive.step_frame(T, n, u[k])
            true.extend(np.array(s.x_true))
            enc.extend(np.array(s.x_enc))
    finally:
        stage.close()
    true, enc = np.array(true), np.array(enc)
    replay_vs_run = float(np.max(np.abs(true - run.stage.x_true))) if true.shape == run.stage.x_true.shape else math.inf
    inputs = command_inputs(scenario, u, start, system.command)
    md = read_model_description(str(comp.fmu), validate=False)
    vars_ = {v.name: v for v in md.modelVariables}

    def conv(name):
        factor, offset, _, _ = unit_to_si(md, vars_[name])
        return int(vars_[name].valueReference), factor, offset

    step_ns = math.ceil(h * 1e9)
    with tempfile.TemporaryDirectory(prefix="microservo-ssp-") as tmp:
        try:
            ssp = system.write(Path(ssp_out) if ssp_out else Path(tmp) / "system.ssp", stop_time=len(u) * T)
        except OSError as exc:
            raise InputError(f"--ssp {ssp_out}: {exc.strerror or exc}; allowed: a file path in a folder you can "
                             "write") from None
        lc = libcosim_copy(ssp, Path(tmp) / "libcosim.ssp")
        try:
            ex = CosimExecution.from_ssp_file(str(lc), step_size=step_ns)
        except AssertionError:
            from libcosimpy._internal import get_last_error_message
            raise SetupError(f"libcosim cannot load the exported system: {get_last_error_message()}") from None
        index = {i.name.decode(): i.index for i in ex.slave_infos()}[comp.name]
        manip, obs = CosimManipulator.create_override(), CosimObserver.create_last_value()
        ex.add_manipulator(manip)
        ex.add_observer(obs)
        ins = [conv(system.variables[d]["command"]) for d in dofs]
        outs = [(f"{d}.{kind}", d, conv(system.variables[d][kind])) for d in dofs for kind in ("position", "encoder")
                if kind in system.variables[d]]
        vr_out = [o[2][0] for o in outs]
        lc_rows = []

        def read():
            vals = obs.last_real_values(index, vr_out)
            lc_rows.append([f * v + o for v, (_, _, (_, f, o)) in zip(vals, outs, strict=True)])

        vr = [c[0] for c in ins]
        for k in range(len(u)):  # the override holds the input over the frame's n steps
            manip.slave_real_values(index, vr, [(inputs[k, i] - c[2]) / c[1] for i, c in enumerate(ins)])
            for _ in range(n):
                ex.step(1)
                read()
    lc_arr = np.array(lc_rows)
    ms = {"position": true[1:], "encoder": enc[1:]}
    if scenario.stage.fmu:
        tick_s = h
    else:
        tick_s = 1.0 / float(scenario.stage.params.get("pid_rate_hz", parameter_defaults()["pid_rate_hz"]))
    # the fastest motion in the run, of the linear axes (m/s) and of THETA (rad/s) apart: a tick of motion in
    # the output's own unit
    speed = {d: float(np.max(np.abs(np.diff(true[:, AXIS_INDEX[d]])), initial=0.0)) / h for d in dofs}
    fastest = {kind: max((v for d, v in speed.items() if (d == "theta") == (kind == "rad")), default=0.0)
               for kind in ("m", "rad")}
    v_max = fastest["m"] if any(d != "theta" for d in dofs) else fastest["rad"]
    results = []
    for j, (name, d, _) in enumerate(outs):
        x = ms[name.split(".", 1)[1]][:, AXIS_INDEX[d]]
        diff = float(np.max(np.abs(lc_arr[:, j] - x)))
        v = fastest["rad" if d == "theta" else "m"]
        ticks = diff / (v * tick_s) if v > 0 else (0.0 if diff == 0 else math.inf)
        factor = outs[j][2][1]
        unit = variable_unit(vars_[system.variables[d][name.split(".", 1)[1]]])
        results.append(OutputDifference(name, diff, ticks, unit, diff / factor))
    return CrossCheck(tuple(results), tick_s, v_max, step_ns, len(lc_rows), replay_vs_run)
