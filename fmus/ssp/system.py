"""``SystemStage``: an SSP system of FMUs (:mod:`microservo.fmus.ssp.read`) stepped by microservo's master
as one :class:`~microservo.fmus.interface.Stage`.

Every component (FMI 2.0 or 3.0 co-simulation, through fmpy) takes the same communication step h,
the stage rate the master asks for. At each communication point t (after initialization, after
each step, and when a new command is set):

1. every component's outputs are read;
2. in the order of direct dependence (:func:`microservo.fmus.ssp.read.check_system`), each component
   gets its connected inputs, ``end = gain * start + bias`` (the two ends' units), and the command of
   each axis converted to its units, then its outputs are read again (an output that depends
   directly on an input is current at t).

The inputs are then held over [t, t + h): a connection without direct dependence passes the value
at t, as a fixed-step master with zero-order hold does (a delay of up to one step h). Algebraic
loops are refused when the system is read. The positions and encoders of the axes are the
component outputs wired to the mapped system connectors, in SI.
"""
from __future__ import annotations

import math
import shutil
import tempfile
from collections import deque
from collections.abc import Sequence
from pathlib import Path

import fmpy
import numpy as np
from fmpy.fmi1 import FMICallException

from microservo.errors import FMUError, FMUParameterError
from microservo.fmus.axes import AXES, AXIS_INDEX
from microservo.fmus.interface import (
    MODE_POSITION,
    MODE_VELOCITY,
    ClosingStage,
    ParameterInfo,
    StageSamples,
    StageState,
    one_mode_command,
)
from microservo.fmus.mapped import LOG_LENGTH, _Fmi2, _Fmi3, release_fmu
from microservo.fmus.ssp.read import SystemPlan

N_AXES = len(AXES)


class _Unit:
    """One component: its FMU instance, the inputs it is given and the outputs read from it."""

    def __init__(self, plan, log):
        self.plan = plan
        self.name = plan.name
        self.unzipdir = tempfile.mkdtemp(prefix=f"microservo-ssp-{plan.name}-")
        backend = _Fmi3 if plan.info.fmi_major >= 3 else _Fmi2
        try:
            fmpy.extract(str(plan.fmu), unzipdir=self.unzipdir)
            self.backend = backend(plan.info, self.unzipdir, plan.name, log)
        except (OSError, AttributeError) as exc:
            shutil.rmtree(self.unzipdir, ignore_errors=True)
            raise FMUError(f"component {plan.name!r}: cannot load {plan.info.expected_binary}: {exc}") from None
        except BaseException:
            shutil.rmtree(self.unzipdir, ignore_errors=True)
            raise
        self.in_vr: list[int] = []
        self.out_vr: list[int] = []

    def buffers(self) -> None:
        b = self.backend
        self.vr_in = (b.vr_type * len(self.in_vr))(*self.in_vr)
        self.val_in = (b.value_type * len(self.in_vr))()
        self.in_np = np.ctypeslib.as_array(self.val_in) if self.in_vr else np.zeros(0)
        self.vr_out = (b.vr_type * len(self.out_vr))(*self.out_vr)
        self.val_out = (b.value_type * len(self.out_vr))()
        self.out_np = np.ctypeslib.as_array(self.val_out) if self.out_vr else np.zeros(0)


class SystemStage(ClosingStage):
    """The SSP system as the stage (module docstring).

    Parameters
    ----------
    plan : SystemPlan
        The checked system (:func:`microservo.fmus.ssp.read.resolve_system`).
    start_time : float
        Start time, s.
    """

    has_thermal_growth = False

    def __init__(self, plan: SystemPlan, *, start_time: float = 0.0):
        self.plan = plan
        self.name = plan.name
        self.fmu_file = Path(plan.path)
        self.axes = plan.axes
        self.commands = (plan.command,)
        self.has_encoders = bool(plan.encoder_outputs)
        self.notes = plan.notes
        self.log: deque = deque(maxlen=LOG_LENGTH)
        self._mode = MODE_POSITION if plan.command == "position" else MODE_VELOCITY
        self._start = self._t = float(start_time)
        self._units: list[_Unit] = []
        self._initialized = False
        try:
            for cp in plan.components:
                self._units.append(_Unit(cp, self._logger(cp.name)))
            self._wire()
            for u in self._units:
                self._call(u, "instantiate", u.backend.instantiate)
            self._initialize()
        except BaseException:
            self.close()
            raise

    def _logger(self, name: str):
        def log(status: int, text: str) -> None:
            self.log.append((name, status, text))
        return log

    def _wire(self) -> None:
        """Which inputs each component gets and which outputs are read, as index arrays into its buffers."""
        index = {u.name: u for u in self._units}

        def slot(lst: list, vr: int) -> int:
            if vr not in lst:
                lst.append(vr)
            return lst.index(vr)

        self._links = []  # (end unit, end slot, start unit, start slot, gain, bias)
        for ln in self.plan.links:
            s, e = index[ln.start.component], index[ln.end.component]
            self._links.append((e, slot(e.in_vr, ln.end.value_reference), s, slot(s.out_vr, ln.start.value_reference),
                                ln.gain, ln.bias))
        self._cmd = []  # (unit, slot, axis index, factor, offset): the command goes in as (SI - offset) / factor
        for axis, feeds in self.plan.inputs.items():
            for port, factor, offset in feeds:
                u = index[port.component]
                self._cmd.append((u, slot(u.in_vr, port.value_reference), AXIS_INDEX[axis], factor, offset))
        self._outs = []  # (unit, slot, row: 0 position / 1 encoder, axis index, factor, offset)
        for row, table in ((0, self.plan.outputs), (1, self.plan.encoder_outputs)):
            for axis, port in table.items():
                u = index[port.component]
                self._outs.append((u, slot(u.out_vr, port.value_reference), row, AXIS_INDEX[axis], port.factor,
                                   port.offset))
        for u in self._units:
            u.buffers()
        self._command = np.zeros(N_AXES)
        for u, i, a, factor, offset in self._cmd:  # until commanded, the command is 0 (SI)
            u.in_np[i] = (0.0 - offset) / factor

    def _messages(self, name: str) -> str:
        msgs = [text for who, _, text in list(self.log) if who == name][-3:]
        return f"; the FMU says: {' | '.join(msgs)}" if msgs else ""

    def _call(self, u: _Unit, what: str, fn, *args):
        try:
            return fn(*args)
        except FMICallException as exc:
            text = self._messages(u.name)
            if what == "set parameter":
                p = args[0]
                raise FMUParameterError(f"stage.ssp: component {u.name!r} parameter {p.name} = {p.value_fmu!r}: "
                                        f"{u.plan.info.model_name} rejected it ({exc}){text}", parameter=p.name) from None
            raise FMUError(f"{self.name}: component {u.name!r}: {what} at t = {self._t:.9g} s failed: {exc}{text}") \
                from None
        except FMUError as exc:
            raise FMUError(f"{self.name}: component {u.name!r}: {exc}") from None
        except Exception as exc:
            if what == "instantiate":
                raise FMUError(f"{self.name}: component {u.name!r}: instantiation failed: {exc}"
                               f"{self._messages(u.name)}") from None
            raise

    def _initialize(self) -> None:
        self._t = self._start
        for u in self._units:
            b = u.backend
            self._call(u, "setup", b.setup, self._start)
            for p in u.plan.params:
                self._call(u, "set parameter", b.set_param, p)
            self._call(u, "initialize", b.enter_initialization, self._start)
            self._call(u, "initialize", b.fmu.exitInitializationMode)
        self._initialized = True
        self._propagate()

    # ------------------------------------------------------------------ the master's data flow

    def _read(self, u: _Unit) -> None:
        if u.out_vr:
            self._call(u, "get outputs", u.backend.get_reals, u.vr_out, u.val_out, len(u.out_vr))

    def _propagate(self) -> None:
        """Steps 1 and 2 of the module docstring at the current communication point."""
        for u in self._units:
            self._read(u)
        for u in self._units:  # in the order of direct dependence
            if not u.in_vr:
                continue
            for e, i, s, j, gain, bias in self._links:
                if e is u:
                    u.in_np[i] = gain * s.out_np[j] + bias
            self._call(u, "set inputs", u.backend.set_reals, u.vr_in, u.val_in, len(u.in_vr))
            self._read(u)

    def _state_rows(self, x_true: np.ndarray, x_enc: np.ndarray) -> None:
        for u, j, row, axis, factor, offset in self._outs:
            (x_true if row == 0 else x_enc)[axis] = factor * u.out_np[j] + offset
        if not self.has_encoders:
            x_enc[:] = x_true

    # ------------------------------------------------------------------ the Stage interface

    @property
    def time(self) -> float:
        """The current communication time, s."""
        return self._t

    def parameters(self) -> dict[str, ParameterInfo]:
        """The parameters the SSP's parameter sets give its components, named ``<component>.<parameter>``
        (values in SI where the FMU gives a unit)."""
        out = {}
        for cp in self.plan.components:
            for p in cp.params:
                out[f"{cp.name}.{p.name}"] = ParameterInfo(f"{cp.name}.{p.name}", p.value_reference, p.type, p.unit,
                                                           p.value_si, "")
        return out

    def _send(self, v_cmd, x_target, mode) -> None:
        cmd = one_mode_command(self.name, self.plan.command, self._mode, self.axes, v_cmd, x_target, mode)
        if cmd is None:
            return
        for u, i, a, factor, offset in self._cmd:
            u.in_np[i] = (cmd[a] - offset) / factor
        self._propagate()

    @staticmethod
    def _buffer(n: int) -> np.ndarray:
        buf = np.zeros((n, 5, N_AXES))
        buf[:, 2:] = np.nan
        return buf

    def state(self) -> StageState:
        """The outputs now, without stepping (``ticks``: 0)."""
        buf = self._buffer(1)
        self._state_rows(buf[0, 0], buf[0, 1])
        buf.flags.writeable = False
        sat = np.zeros(N_AXES, dtype=bool)
        sat.flags.writeable = False
        return StageState(self._t, buf[0, 0], buf[0, 1], buf[0, 2], buf[0, 3], buf[0, 4], sat, 0)

    def step_samples(self, h: float, n: int, v_cmd: Sequence[float] | np.ndarray | None = None,
                     x_target: Sequence[float] | np.ndarray | None = None,
                     mode: Sequence[int] | int | None = None) -> StageSamples:
        """``n`` communication steps of ``h`` s with the command held; the outputs after each (SI)."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise FMUParameterError(f"n = {n!r} is not allowed; an integer >= 1 is required", "n")
        if not (h >= 0.0 and math.isfinite(h)):
            raise FMUParameterError(f"h = {h!r} s is not allowed; a finite step >= 0 s is required", "h")
        if not self._units or not self._initialized:
            raise FMUError(f"{self.name}: the stage is closed")
        n = int(n)
        self._send(v_cmd, x_target, mode)
        buf = self._buffer(n)
        times = np.empty(n)
        for k in range(n):
            for u in self._units:
                self._call(u, "doStep", u.backend.do_step, self._t, h)
            self._t += h
            times[k] = self._t
            self._propagate()
            self._state_rows(buf[k, 0], buf[k, 1])
        buf.flags.writeable = False
        times.flags.writeable = False
        sat = np.zeros((n, N_AXES), dtype=bool)
        sat.flags.writeable = False
        b = buf.transpose(1, 0, 2)
        last = StageState(self._t, buf[-1, 0], buf[-1, 1], buf[-1, 2], buf[-1, 3], buf[-1, 4], sat[-1], 0)
        return StageSamples(times, b[0], b[1], b[2], b[3], b[4], sat, last)

    def step(self, h: float, v_cmd=None, x_target=None, mode=None) -> StageState:
        """One communication step of ``h`` s; the state after it."""
        return self.step_samples(h, 1, v_cmd, x_target, mode).last

    def reset(self) -> None:
        """Back to the start with the same parameters; the command 0."""
        self._initialized = False
        for u in self._units:
            self._call(u, "reset", u.backend.fmu.reset)
        for u, i, a, factor, offset in self._cmd:
            u.in_np[i] = (0.0 - offset) / factor
        self._initialize()

    def close(self) -> None:
        """Terminate and free every component, delete the extracted files (idempotent)."""
        units, self._units = self._units, []
        for u in units:
            release_fmu(u.backend.fmu, self._initialized)
            shutil.rmtree(u.unzipdir, ignore_errors=True)
        self._initialized = False

