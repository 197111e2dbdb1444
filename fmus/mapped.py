"""``MappedStage``: your own stage FMU (FMI 2.0 or 3.0 Co-Simulation) stepped through fmpy as a :class:`~microservo.fmus.interface.Stage`.

The scenario's [stage] table maps the axes onto the FMU's variables
(:mod:`microservo.fmus.mapping`); here the FMU runs with SI at its edge. Per call of
:meth:`MappedStage.step_samples` the mapped inputs are converted to the FMU's units and set
with one setReal (setFloat64); per communication point follow one doStep and one getReal
(getFloat64) of every position and encoder output, converted back to SI
(``SI = factor * value + offset``, the FMU's unit definitions).

An axis the FMU does not move reads 0; the encoder position is the encoder output where one
is mapped, else the position output; velocity, following error and current read NaN and
saturation False (a foreign FMU does not report them).

An FMU with ``canHandleVariableCommunicationStepSize="false"`` is stepped only at its
DefaultExperiment stepSize ``dt``: its communication points lie on the grid
``t_0 + k dt``, the outputs at a requested time are those of the last grid point at or
before it, and inputs set at time t act from that same grid point on.
"""
from __future__ import annotations

import ctypes
import math
import re
import shutil
import tempfile
from collections import deque
from collections.abc import Sequence
from pathlib import Path

import fmpy
import numpy as np
from fmpy import calloc, free
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    fmi2Real,
    fmi2ValueReference,
)
from fmpy.fmi3 import FMU3Slave, fmi3Boolean, fmi3Float64, fmi3ValueReference
from fmpy.logging import addLoggerProxy

from microservo.errors import FMUError, FMUParameterError, InputError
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
from microservo.fmus.mapping import FmuInfo, ParamSetting, StageMapping, resolve_mapping, si_symbol, unit_to_si

N_AXES = len(AXES)
#: Messages of the FMU kept for error reports.
LOG_LENGTH = 50
#: A requested time within this fraction of a fixed step of a grid point counts as on it.
GRID_TOLERANCE = 1e-9


class _Fmi2:
    """FMI 2.0 calls through fmpy's ``FMU2Slave``, with ctypes arrays built once."""

    real = "Real"

    def __init__(self, info: FmuInfo, unzipdir: str, instance_name: str, log):

        def logger(env, instance, status, category, message):
            log(int(status), (message or b"").decode("utf-8", "replace"))

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(ctypes.byref(cb))  # formats the FMU's printf-style messages before they reach Python
        self.callbacks = cb
        self.vr_type, self.value_type = fmi2ValueReference, fmi2Real
        self.fmu = FMU2Slave(guid=info.guid, modelIdentifier=info.model_identifier,
                             unzipDirectory=unzipdir, instanceName=instance_name)

    def instantiate(self) -> None:
        self.fmu.instantiate(callbacks=self.callbacks)

    def setup(self, start_time: float) -> None:
        self.fmu.setupExperiment(startTime=start_time)

    def enter_initialization(self, start_time: float) -> None:
        self.fmu.enterInitializationMode()

    def set_param(self, p: ParamSetting) -> None:
        setter = {"Real": self.fmu.setReal, "Integer": self.fmu.setInteger, "Boolean": self.fmu.setBoolean}[p.type]
        setter([p.value_reference], [p.value_fmu])

    def set_reals(self, vr, values, n: int) -> None:
        self.fmu.fmi2SetReal(self.fmu.component, vr, n, values)

    def get_reals(self, vr, values, n: int) -> None:
        self.fmu.fmi2GetReal(self.fmu.component, vr, n, values)

    def do_step(self, t: float, h: float) -> None:
        self.fmu.fmi2DoStep(self.fmu.component, t, h, 1)


class _Fmi3:
    """FMI 3.0 calls through fmpy's ``FMU3Slave``: no event mode, no early return."""

    real = "Float64"

    def __init__(self, info: FmuInfo, unzipdir: str, instance_name: str, log):

        def log_message(env, status, category, message):
            log(int(status), (message or b"").decode("utf-8", "replace"))

        self.log_message = log_message
        self.vr_type, self.value_type = fmi3ValueReference, fmi3Float64
        self.flags = [fmi3Boolean() for _ in range(3)]
        self.last_time = fmi3Float64()
        self.refs = [ctypes.byref(f) for f in self.flags] + [ctypes.byref(self.last_time)]
        self.fmu = FMU3Slave(guid=info.guid, modelIdentifier=info.model_identifier,
                             unzipDirectory=unzipdir, instanceName=instance_name)

    def instantiate(self) -> None:
        self.fmu.instantiate(logMessage=self.log_message)

    def setup(self, start_time: float) -> None:
        pass  # FMI 3 takes the start time with enterInitializationMode

    def enter_initialization(self, start_time: float) -> None:
        self.fmu.enterInitializationMode(startTime=start_time)

    def set_param(self, p: ParamSetting) -> None:
        setter = {"Float64": self.fmu.setFloat64, "Int32": self.fmu.setInt32, "Boolean": self.fmu.setBoolean}[p.type]
        setter([p.value_reference], [p.value_fmu])

    def set_reals(self, vr, values, n: int) -> None:
        self.fmu.fmi3SetFloat64(self.fmu.component, vr, n, values, n)

    def get_reals(self, vr, values, n: int) -> None:
        self.fmu.fmi3GetFloat64(self.fmu.component, vr, n, values, n)

    def do_step(self, t: float, h: float) -> None:
        event, terminate, early, last = self.refs
        self.fmu.fmi3DoStep(self.fmu.component, t, h, True, event, terminate, early, last)
        if self.flags[1].value:
            raise FMUError(f"fmi3DoStep at t = {t:.9g} s: the FMU asked to terminate the simulation")
        if self.flags[2].value:
            raise FMUError(f"fmi3DoStep at t = {t:.9g} s returned early at {self.last_time.value:.9g} s "
                           "(early return was not allowed)")


def release_fmu(fmu, initialized: bool) -> None:
    """Terminate (when ``initialized``) and free an fmpy FMU instance, or unload its library when no instance
    was made. A failed FMU may refuse either; it is released as far as it lets itself be."""
    try:
        if initialized:
            fmu.terminate()
    except Exception:
        pass
    try:
        if getattr(fmu, "component", None):
            fmu.freeInstance()
        else:
            fmu.freeLibrary()
    except Exception:
        pass


class MappedStage(ClosingStage):
    """Your own stage FMU behind the :class:`~microservo.fmus.interface.Stage` interface (module docstring).

    Parameters
    ----------
    mapping : StageMapping
        The checked [stage] table (:func:`microservo.fmus.mapping.resolve_mapping`); its
        parameters are set before initialization.
    start_time : float
        Start time of the experiment, s.
    instance_name : str
        The FMU instance's name (in its log messages).

    Attributes
    ----------
    name : str
        The FMU's model name.
    fmu_file : pathlib.Path
    axes : tuple of str
        The mapped axes (an input and a position output each).
    commands : tuple of str
        ``(mapping.command,)``: every axis takes velocities, or every axis position set-points.
    has_encoders : bool
        Encoder outputs are mapped.
    has_thermal_growth : bool
        False: thermal growth is the built-in stage's.
    notes : tuple of str
        What the mapping found worth saying once (:mod:`microservo.fmus.mapping`).
    log : collections.deque
        The FMU's last log messages, ``(sequence number, status, text)``.

    Raises
    ------
    FMUParameterError
        The FMU rejected a parameter (the message names ``<key>.params.<name>``, ``key`` the mapping's table,
        and quotes the FMU).
    FMUError
        The FMU could not be loaded, instantiated or initialized (with its last log messages).
    """

    has_thermal_growth = False

    def __init__(self, mapping: StageMapping, *, start_time: float = 0.0, instance_name: str = "stage"):
        info = mapping.info
        self.mapping = mapping
        self.name = info.model_name
        self.fmu_file = Path(info.path)
        self.axes = mapping.axes
        self.commands = (mapping.command,)
        self.has_encoders = bool(mapping.encoder_outputs)
        self.notes = mapping.notes
        self.log: deque = deque(maxlen=LOG_LENGTH)
        self._logged = 0
        self._start = self._t = float(start_time)
        self._fixed = mapping.fixed_step_s
        self._mode = MODE_POSITION if mapping.command == "position" else MODE_VELOCITY
        self._backend = None
        self._initialized = False
        self._unzipdir = None  # close() may run before it exists
        self._unzipdir = tempfile.mkdtemp(prefix=f"microservo-{info.model_identifier}-")
        try:
            fmpy.extract(info.path, unzipdir=self._unzipdir)
            backend = _Fmi3 if info.fmi_major >= 3 else _Fmi2
            try:
                self._backend = backend(info, self._unzipdir, instance_name, self._log_message)
            except (OSError, AttributeError) as exc:  # not loadable here, a missing FMI function
                raise FMUError(f"{self.name}: cannot load {info.expected_binary} from {self.fmu_file}: {exc}") from None
            self._prepare()
            self._call("instantiate", self._backend.instantiate)
            self._initialize()
        except BaseException:
            self.close()
            raise

    @classmethod
    def open(cls, path, command: str, inputs, outputs, encoder_outputs=None, params=None, driven_axes=(),
             **kwargs) -> "MappedStage":
        """:func:`~microservo.fmus.mapping.resolve_mapping` of these arguments, then the stage (``kwargs``
        to the constructor)."""
        return cls(resolve_mapping(path, command, inputs, outputs, encoder_outputs, params, driven_axes), **kwargs)

    # ------------------------------------------------------------------ set-up

    def _prepare(self) -> None:
        """Index and conversion arrays, and the ctypes buffers of the one set and the one get."""
        m, b = self.mapping, self._backend
        ins = list(m.inputs.values())
        outs = list(m.outputs.values()) + list(m.encoder_outputs.values())
        self._in_idx = np.array([AXIS_INDEX[c.axis] for c in ins], dtype=int)
        self._in_axes = tuple(c.axis for c in ins)
        self._in_factor = np.array([c.factor for c in ins])
        self._in_offset = np.array([c.offset for c in ins])
        self._pos_idx = np.array([AXIS_INDEX[c.axis] for c in m.outputs.values()], dtype=int)
        enc = m.encoder_outputs if m.encoder_outputs else m.outputs
        self._enc_idx = np.array([AXIS_INDEX[a] for a in enc], dtype=int)
        self._n_pos = len(m.outputs)
        self._out_factor = np.array([c.factor for c in outs])
        self._out_offset = np.array([c.offset for c in outs])
        self._n_in, self._n_out = len(ins), len(outs)
        self._vr_in = (b.vr_type * self._n_in)(*(c.value_reference for c in ins))
        self._val_in = (b.value_type * self._n_in)()
        self._vr_out = (b.vr_type * self._n_out)(*(c.value_reference for c in outs))
        self._val_out = (b.value_type * self._n_out)()
        self._out_np = np.ctypeslib.as_array(self._val_out)
        self._in_np = np.ctypeslib.as_array(self._val_in)

    def _log_message(self, status: int, text: str) -> None:
        self._logged += 1
        self.log.append((self._logged, status, text))

    def _messages(self, since: int, n: int = 3) -> str:
        """The FMU's messages logged after number ``since`` (else its last ``n``), for an error report."""
        entries = list(self.log)
        msgs = [text for seq, _, text in entries if seq > since][-n:] or [text for _, _, text in entries[-n:]]
        return f"; the FMU says: {' | '.join(msgs)}" if msgs else ""

    def _call(self, what: str, fn, *args, param: ParamSetting | None = None):
        """Run one FMI call; a failed one raises FMUError, or FMUParameterError for the parameter ``param``
        being set or a parameter the FMU's message names while it initializes."""
        since = self._logged
        try:
            return fn(*args)
        except FMICallException as exc:
            text = self._messages(since)
            if param is None and what == "initialize":
                param = next((p for n, p in self.mapping.params.items() if re.search(rf"\b{re.escape(n)}\b", text)),
                             None)
            if param is not None:
                raise FMUParameterError(f"{self.mapping.key}.params.{param.name} = {param.value_si!r}: {self.name} rejected it "
                                        f"({exc}){text}", parameter=param.name) from None
            raise FMUError(f"{self.name}: {what} at t = {self._t:.9g} s failed: {exc}{text}") from None
        except FMUError:
            raise
        except Exception as exc:  # fmpy raises a plain Exception when instantiation returns NULL
            if what == "instantiate":
                raise FMUError(f"{self.name}: instantiation failed: {exc}{self._messages(since)}") from None
            raise

    def _initialize(self) -> None:
        b = self._backend
        self._t, self._k, self._steps = self._start, 0, 0
        self._fmu_t = self._start
        self._call("setup", b.setup, self._start)
        for p in self.mapping.params.values():
            self._call("set_param", b.set_param, p, param=p)
        self._call("initialize", b.enter_initialization, self._start)
        self._call("initialize", b.fmu.exitInitializationMode)
        self._initialized = True  # until commanded, the inputs keep their start values

    # ------------------------------------------------------------------ the Stage interface

    @property
    def time(self) -> float:
        """The current communication time, s (a requested time; a fixed-step FMU's own lies on its grid)."""
        return self._t

    def parameters(self) -> dict[str, ParameterInfo]:
        """The FMU's parameters: name -> info with the start value in SI and the SI unit (the FMU's
        own unit where microservo cannot convert it)."""
        md = self.mapping.model_description
        out = {}
        for v in md.modelVariables:
            if v.causality != "parameter":
                continue
            start, unit = v.start, None
            if v.type in ("Real", "Float64", "Float32"):
                start = float(start) if start not in (None, "") else math.nan
                try:
                    factor, offset, unit, dims = unit_to_si(md, v)
                    start = factor * start + offset
                    unit = si_symbol(dims, unit) if unit is not None else None
                except InputError:
                    unit = v.unit
            elif v.type == "Boolean":
                start = str(start).lower() in ("true", "1")
            elif start not in (None, ""):
                start = int(start)
            out[v.name] = ParameterInfo(v.name, int(v.valueReference), v.type, unit, start, v.description or "")
        return out

    def _send(self, v_cmd, x_target, mode) -> None:
        """The mapped axes' commands, converted to the FMU's units, in one set (skipped when None)."""
        cmd = one_mode_command(self.name, self.mapping.command, self._mode, self._in_axes, v_cmd, x_target, mode)
        if cmd is None:
            return
        self._in_np[:] = (cmd[self._in_idx] - self._in_offset) / self._in_factor
        self._call("set inputs", self._backend.set_reals, self._vr_in, self._val_in, self._n_in)

    def _advance_to(self, t: float) -> None:
        """Step the FMU to the requested time ``t`` (a fixed-step FMU: to its last grid point at or before ``t``)."""
        b = self._backend
        if self._fixed is None:
            h = t - self._fmu_t
            self._call("doStep", b.do_step, self._fmu_t, h)
            self._fmu_t = t
            self._steps += 1
            return
        dt = self._fixed
        k_target = math.floor((t - self._start) / dt + GRID_TOLERANCE)
        while self._k < k_target:
            self._call("doStep", b.do_step, self._start + self._k * dt, dt)
            self._k += 1
            self._steps += 1
        self._fmu_t = self._start + self._k * dt

    def _read(self, x_true: np.ndarray, x_enc: np.ndarray) -> None:
        """One get of every position and encoder output into rows ``x_true``, ``x_enc`` (SI)."""
        self._call("get outputs", self._backend.get_reals, self._vr_out, self._val_out, self._n_out)
        si = self._out_factor * self._out_np + self._out_offset
        x_true[self._pos_idx] = si[:self._n_pos]
        x_enc[self._enc_idx] = si[self._n_pos:] if self.has_encoders else si[:self._n_pos]

    @staticmethod
    def _buffer(n: int) -> np.ndarray:
        """(n, 5, 4): x_true, x_enc (0 on unmapped axes), v, following error, current (NaN)."""
        buf = np.zeros((n, 5, N_AXES))
        buf[:, 2:] = np.nan
        return buf

    def _state(self, row: np.ndarray, sat: np.ndarray) -> StageState:
        return StageState(self._t, row[0], row[1], row[2], row[3], row[4], sat, self._steps)

    def state(self) -> StageState:
        """The outputs now, without stepping (``ticks``: the doSteps since initialization)."""
        buf = self._buffer(1)
        self._read(buf[0, 0], buf[0, 1])
        buf.flags.writeable = False
        sat = np.zeros(N_AXES, dtype=bool)
        sat.flags.writeable = False
        return self._state(buf[0], sat)

    def step_samples(self, h: float, n: int, v_cmd: Sequence[float] | np.ndarray | None = None,
                     x_target: Sequence[float] | np.ndarray | None = None,
                     mode: Sequence[int] | int | None = None) -> StageSamples:
        """``n`` communication steps of ``h`` s with the inputs held; the outputs after each (SI).

        Parameters
        ----------
        h : float
            Communication step, s (>= 0).
        n : int
            Number of steps (>= 1).
        v_cmd : sequence of 4 floats, optional
            Velocity commands X, Y, Z, THETA (m/s, rad/s), used by a ``velocity`` stage; None keeps the last.
        x_target : sequence of 4 floats, optional
            Position set-points (m, rad), used by a ``position`` stage; None keeps the last.
        mode : int or sequence of 4 ints, optional
            Must be the stage's command (:data:`~microservo.fmus.interface.MODE_POSITION` or
            ``MODE_VELOCITY``) on the mapped axes; None accepts it.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise FMUParameterError(f"n = {n!r} is not allowed; an integer >= 1 is required", "n")
        if not (h >= 0.0 and math.isfinite(h)):
            raise FMUParameterError(f"h = {h!r} s is not allowed; a finite step >= 0 s is required", "h")
        if self._backend is None:
            raise FMUError(f"{self.name}: the stage is closed")
        n = int(n)
        self._send(v_cmd, x_target, mode)
        buf = self._buffer(n)
        times = np.empty(n)
        t = self._t
        for i in range(n):
            t += h
            self._advance_to(t)
            self._t = t
            times[i] = t
            self._read(buf[i, 0], buf[i, 1])
        buf.flags.writeable = False
        times.flags.writeable = False
        sat = np.zeros((n, N_AXES), dtype=bool)
        sat.flags.writeable = False
        b = buf.transpose(1, 0, 2)
        return StageSamples(times, b[0], b[1], b[2], b[3], b[4], sat, self._state(buf[-1], sat[-1]))

    def step(self, h: float, v_cmd=None, x_target=None, mode=None) -> StageState:
        """One communication step of ``h`` s (:meth:`step_samples` with ``n = 1``); the state after it."""
        return self.step_samples(h, 1, v_cmd, x_target, mode).last

    def reset(self) -> None:
        """Back to the start time with the same parameters, the inputs at the FMU's start values."""
        self._initialized = False
        fmu = self._backend.fmu
        self._call("reset", fmu.reset)
        self._initialize()

    def close(self) -> None:
        """Terminate and free the instance, unload the library, delete the extracted files (idempotent)."""
        b, self._backend = self._backend, None
        if b is not None:
            release_fmu(b.fmu, self._initialized)
        if self._unzipdir:
            shutil.rmtree(self._unzipdir, ignore_errors=True)
            self._unzipdir = None

