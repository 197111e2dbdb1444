"""``StageFMU``: the StageServo FMU loaded through fmpy's ``FMU2Slave``, one vector call per direction.

Axis order everywhere: X, Y, Z, THETA (index 0..3).  SI units: m, m/s, rad, rad/s, A.

Example
-------
>>> from microservo.fmus.stage import StageFMU
>>> with StageFMU({"dT_amp": 2.0}) as stage:             # doctest: +SKIP
...     s = stage.step(1 / 30, v_cmd=[6.6e-3, 0, 0, 0])
...     s.x_true[0], s.ticks
"""
from __future__ import annotations

import ctypes
import difflib
import json
import os
import re
import shutil
import tempfile
import zipfile
import zlib
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from fmpy import calloc, free, read_model_description
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2Boolean,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    fmi2Integer,
    fmi2Real,
    fmi2Status,
    fmi2ValueReference,
)

from microservo.errors import FMUError, FMUParameterError
from microservo.fmus.axes import AXES
from microservo.fmus.build import fmu_path
from microservo.fmus.interface import MODE_VELOCITY, ClosingStage, ParameterInfo, StageSamples, StageState
from microservo.fmus.mapping import read_lenient, variable_unit
from microservo.native import fmi2_samples

N_AXES = len(AXES)
REAL_INPUTS = ("v_cmd", "x_target")
REAL_OUTPUTS = ("x_true", "x_enc", "v", "following_error", "current")


def _extracted_ok(target: Path, stamp: str) -> bool:
    """The folder holds an extraction of the archive ``stamp`` names, every file whole (size and CRC-32
    as the archive listed them: a truncated shared library would crash the process that loads it)."""
    try:
        record = json.loads((target / ".extracted").read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(record, dict) or record.get("archive") != stamp:
        return False
    try:
        for name, (size, crc) in record["files"].items():
            path = target / name
            if path.stat().st_size != size or zlib.crc32(path.read_bytes()) != crc:
                return False
    except (OSError, KeyError, TypeError, ValueError):
        return False
    return True


def _extract_once(fmu: Path) -> Path:
    """Unzip ``fmu`` next to it into ``<stem>-<size>-<mtime>.d`` once (atomically, checked on every use); return it.

    Raises :class:`FMUError` when the archive is not a whole FMU (not a zip, no model description).
    """
    stamp = f"{fmu.stat().st_size}-{fmu.stat().st_mtime_ns}"
    # one folder per archive version, never replaced while whole: a process loading the library from
    # it is never pulled from under (another process may be extracting a newer archive beside it)
    target = fmu.with_name(f"{fmu.stem}-{stamp}.d")
    if _extracted_ok(target, stamp):
        return target
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        try:
            with zipfile.ZipFile(fmu) as zf:
                zf.extractall(tmp)
                files = {i.filename: [i.file_size, i.CRC] for i in zf.infolist() if not i.is_dir()}
        except zipfile.BadZipFile as exc:
            raise FMUError(f"{fmu}: not an FMU archive ({exc})") from None
        if "modelDescription.xml" not in files:
            raise FMUError(f"{fmu}: the archive has no modelDescription.xml")
        (tmp / ".extracted").write_text(json.dumps({"archive": stamp, "files": files}))
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old.", dir=target.parent))
            try:
                os.replace(target, old / "d")
            except OSError:
                pass
            shutil.rmtree(old, ignore_errors=True)
        try:
            os.replace(tmp, target)
        except OSError:  # another process won the race with a whole copy
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


class StageFMU(ClosingStage):
    """The four-axis probe-station stage (StageServo FMU), stepped by a co-simulation master.

    One implementation of :class:`microservo.fmus.interface.Stage`: every axis takes a velocity
    or a position target (``mode`` per axis), with encoders and thermal growth.

    Parameters
    ----------
    params : mapping of str to float, optional
        Parameter values by model-description name (``"x.mass"``, ``"pid_rate_hz"``, ...),
        in SI units (counts per mm / per motor revolution for the encoders).
    start_time : float
        Start time of the experiment, s.
    fmu : path, optional
        A built StageServo .fmu; default: :func:`microservo.fmus.build.fmu_path` (built on first use).

    Raises
    ------
    FMUParameterError
        Unknown parameter name (the message lists close matches) or a value the FMU
        rejects (the message is the FMU's, naming the parameter and its allowed range).
    """

    name = "StageServo"
    axes = AXES
    commands = ("velocity", "position")
    has_encoders = True
    has_thermal_growth = True

    def __init__(self, params: Mapping[str, float] | None = None, start_time: float = 0.0,
                 fmu: str | os.PathLike | None = None):

        if fmu is None:
            fmu = fmu_path()
        self._fmu_file = Path(fmu)
        unzip = _extract_once(self._fmu_file)
        # not validated against the FMI schema here (its first load is most of the call's ~25 ms): the description
        # is generated by fmus/gen_model_description.py, and fmpy's validation of the built FMU is a test
        self._md = read_model_description(str(unzip / "modelDescription.xml"), validate=False)
        self._vars = {v.name: v for v in self._md.modelVariables}
        self._params = dict(params or {})
        self._check_names(self._params)
        self._start_time = float(start_time)
        self._messages: list[tuple[int, str]] = []
        self._slave = FMU2Slave(guid=self._md.guid, unzipDirectory=str(unzip),
                                modelIdentifier=self._md.coSimulation.modelIdentifier, instanceName="stage")
        self._callbacks = self._make_callbacks()
        self._open = False
        self._prepare_calls()
        try:
            self._slave.instantiate(callbacks=self._callbacks)
        except Exception:
            self._slave.freeLibrary()
            raise
        self._open = True
        try:
            self._initialize()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ set-up

    def _make_callbacks(self):
        messages = self._messages

        def logger(env, instance, status, category, message):
            # the FMU doubles '%' so that its text survives a printf-style logger
            messages.append((int(status), message.decode("utf-8", "replace").replace("%%", "%")))

        cb = fmi2CallbackFunctions()
        self._logger_ref = fmi2CallbackLoggerTYPE(logger)
        self._alloc_ref = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._free_ref = fmi2CallbackFreeMemoryTYPE(free)
        cb.logger = self._logger_ref
        cb.allocateMemory = self._alloc_ref
        cb.freeMemory = self._free_ref
        return cb

    def _vr(self, name: str) -> int:
        return self._vars[name].valueReference

    def _prepare_calls(self) -> None:
        """Pre-build the ctypes arrays of the per-frame calls (one set, one doStep, one get each type)."""
        f = self._slave._functions
        self._c_set_real, self._c_get_real = f["fmi2SetReal"], f["fmi2GetReal"]
        self._c_set_int, self._c_get_int = f["fmi2SetInteger"], f["fmi2GetInteger"]
        self._c_get_bool, self._c_do_step = f["fmi2GetBoolean"], f["fmi2DoStep"]
        in_names = [f"{a}.{k}" for k in REAL_INPUTS for a in AXES]
        out_names = [f"{a}.{k}" for k in REAL_OUTPUTS for a in AXES]
        self._vr_in = (fmi2ValueReference * len(in_names))(*map(self._vr, in_names))
        self._vr_out = (fmi2ValueReference * len(out_names))(*map(self._vr, out_names))
        self._vr_mode = (fmi2ValueReference * N_AXES)(*(self._vr(f"{a}.mode") for a in AXES))
        self._vr_int_out = (fmi2ValueReference * 1)(self._vr("ticks"))
        self._vr_sat = (fmi2ValueReference * N_AXES)(*(self._vr(f"{a}.saturated") for a in AXES))
        self._in_np = np.zeros(len(in_names))
        self._in_buf = self._in_np.ctypes.data_as(ctypes.POINTER(fmi2Real))
        self._n_in, self._n_out = len(in_names), len(out_names)
        self._mode_buf = (fmi2Integer * N_AXES)()
        self._ticks_buf = (fmi2Integer * 1)()
        self._sat_buf = (fmi2Boolean * N_AXES)()
        self._samples_cache: dict = {}
        # step_samples' per-point calls through prototype-less pointers to the same functions, with
        # their arguments built once as ctypes objects: ctypes then converts nothing per call (half the
        # cost of a call through fmpy's prototypes; the C functions and what they compute are the same)
        raw = ctypes.CFUNCTYPE(fmi2Status)
        self._raw_do_step = raw(ctypes.cast(self._c_do_step, ctypes.c_void_p).value)
        self._raw_get_real = raw(ctypes.cast(self._c_get_real, ctypes.c_void_p).value)
        self._raw_get_bool = raw(ctypes.cast(self._c_get_bool, ctypes.c_void_p).value)
        self._arg_t, self._arg_h = ctypes.c_double(0.0), ctypes.c_double(0.0)
        self._arg_true = fmi2Boolean(1)
        self._arg_n_out, self._arg_n_axes = ctypes.c_size_t(len(out_names)), ctypes.c_size_t(N_AXES)
        # the same functions for the compiled loop (doStep, getReal, getBoolean, setReal, getInteger)
        self._fn_addresses = [ctypes.cast(c, ctypes.c_void_p).value for c in
                              (self._c_do_step, self._c_get_real, self._c_get_bool, self._c_set_real, self._c_get_int)]

    def _check_names(self, params: Mapping[str, float]) -> None:
        tunable = {n for n, v in self._vars.items() if v.causality == "parameter"}
        for name in params:
            if name not in tunable:
                close = difflib.get_close_matches(name, sorted(tunable), n=5, cutoff=0.5)
                hint = f"; close matches: {', '.join(close)}" if close else "; see StageFMU.parameters()"
                raise FMUParameterError(f"unknown parameter {name!r}{hint}", parameter=name)

    def _raise(self, call: str, status: int) -> None:
        errors = [m for s, m in self._messages if s >= 2]
        text = errors[-1] if errors else f"{call} returned status {status}"
        self._messages.clear()
        m = re.search(r"(?:parameter )?\b((?:x|y|z|theta)\.\w+|pid_rate_hz|alpha|dT_amp|tau_thermal|gravity|substeps)\b = ", text)
        if m:
            raise FMUParameterError(f"StageServo: {text}", parameter=m.group(1))
        raise FMUError(f"StageServo: {text}")

    def _check(self, call: str, status: int) -> None:
        if status > 1:
            self._raise(call, status)

    def _initialize(self) -> None:
        f, comp = self._slave._functions, self._slave.component
        self._messages.clear()
        self._check("fmi2SetupExperiment", f["fmi2SetupExperiment"](comp, 0, 0.0, self._start_time, 0, 0.0))
        self._check("fmi2EnterInitializationMode", f["fmi2EnterInitializationMode"](comp))
        for name, value in self._params.items():
            self._set_one(name, value)
        self._in_np[:] = 0.0
        self._mode = [MODE_VELOCITY] * N_AXES
        self._check("fmi2ExitInitializationMode", f["fmi2ExitInitializationMode"](comp))
        self._time = self._start_time

    def _set_one(self, name: str, value: float) -> None:
        var = self._vars[name]
        vr = (fmi2ValueReference * 1)(var.valueReference)
        if var.type == "Integer":
            if float(value) != int(value):
                raise FMUParameterError(f"parameter {name} = {value!r} is invalid: allowed an integer", parameter=name)
            status = self._c_set_int(self._slave.component, vr, 1, (fmi2Integer * 1)(int(value)))
        else:
            status = self._c_set_real(self._slave.component, vr, 1, (fmi2Real * 1)(float(value)))
        self._check("fmi2Set", status)

    # ------------------------------------------------------------------ public API

    @property
    def time(self) -> float:
        """Current communication time, s."""
        return self._time

    @property
    def fmu_file(self) -> Path:
        """The .fmu this instance was loaded from."""
        return self._fmu_file

    def parameters(self) -> dict[str, ParameterInfo]:
        """The model description's parameters (name -> info with unit, start value, description)."""
        out = {}
        for v in self._md.modelVariables:
            if v.causality != "parameter":
                continue
            start = int(v.start) if v.type == "Integer" else float(v.start)
            out[v.name] = ParameterInfo(v.name, v.valueReference, v.type, v.unit, start, v.description or "")
        return out

    def step(self, h: float, v_cmd: Sequence[float] | np.ndarray | None = None,
             x_target: Sequence[float] | np.ndarray | None = None,
             mode: Sequence[int] | int | None = None) -> StageState:
        """Hold the inputs over ``[t, t + h)``, advance the FMU by ``h`` seconds and read its outputs.

        Parameters
        ----------
        h : float
            Communication step, s (>= 0).
        v_cmd : sequence of 4 floats, optional
            Velocity commands X, Y, Z, THETA (m/s, rad/s) for axes in mode 0; None keeps the last.
        x_target : sequence of 4 floats, optional
            Position targets (m, rad) for axes in mode 1; None keeps the last.
        mode : int or sequence of 4 ints, optional
            0 = velocity (jog), 1 = position (trapezoidal move); None keeps the last.
            Sent (one setInteger) only when it changes.

        Returns
        -------
        StageState
            The outputs (one getReal, one getInteger, one getBoolean).
        """
        comp = self._slave.component
        self._send_inputs(comp, v_cmd, x_target, mode)
        status = self._c_do_step(comp, self._time, h, 1)
        if status > 1:
            self._raise("fmi2DoStep", status)
        self._time += h
        out = np.empty(self._n_out)
        self._c_get_real(comp, self._vr_out, self._n_out, out.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
        self._c_get_int(comp, self._vr_int_out, 1, self._ticks_buf)
        self._c_get_bool(comp, self._vr_sat, N_AXES, self._sat_buf)
        out.flags.writeable = False
        sat = np.array(self._sat_buf, dtype=bool)
        sat.flags.writeable = False
        return StageState(self._time, out[0:4], out[4:8], out[8:12], out[12:16], out[16:20], sat, int(self._ticks_buf[0]))

    def _send_inputs(self, comp, v_cmd, x_target, mode) -> None:
        """The mode (one setInteger, only when it changes) and the real inputs (one setReal)."""
        self._hold_inputs(comp, v_cmd, x_target, mode)
        status = self._c_set_real(comp, self._vr_in, self._n_in, self._in_buf)
        if status > 1:
            self._raise("fmi2SetReal", status)

    def _hold_inputs(self, comp, v_cmd, x_target, mode) -> None:
        """The mode (one setInteger, only when it changes) and the real inputs into their buffer."""
        if mode is not None:
            modes = [int(mode)] * N_AXES if np.isscalar(mode) else [int(m) for m in mode]
            if len(modes) != N_AXES:
                raise FMUParameterError(f"mode has {len(modes)} entries; allowed {N_AXES} (X, Y, Z, THETA)", "mode")
            if modes != self._mode:
                self._mode_buf[:] = modes
                self._check("fmi2SetInteger", self._c_set_int(comp, self._vr_mode, N_AXES, self._mode_buf))
                self._mode = modes
        if v_cmd is not None:
            self._in_np[:N_AXES] = v_cmd
        if x_target is not None:
            self._in_np[N_AXES:] = x_target

    def _sample_buffers(self, n: int):
        """ctypes buffers for ``n`` rows of outputs, their per-row arguments and the compiled loop's
        :class:`~microservo.native.fmi2_samples.SampleArgs` pointing at them (with the step's times and its
        failure record), built once per n."""
        bufs = self._samples_cache.get(n)
        if bufs is None:
            real = (fmi2Real * self._n_out * n)()
            sat = (fmi2Boolean * N_AXES * n)()
            real_np, sat_np = np.ctypeslib.as_array(real), np.ctypeslib.as_array(sat)
            times, fail = np.zeros(n), np.zeros(3, np.int64)
            a = fmi2_samples.SampleArgs()
            a.do_step, a.get_real, a.get_bool, a.set_real, a.get_int = self._fn_addresses
            a.n, a.n_real, a.n_bool, a.n_in = n, self._n_out, N_AXES, self._n_in
            a.vr_real, a.vr_bool = ctypes.addressof(self._vr_out), ctypes.addressof(self._vr_sat)
            a.real, a.sat, a.times, a.fail = real_np.ctypes.data, sat_np.ctypes.data, times.ctypes.data, fail.ctypes.data
            a.vr_in, a.vr_int = ctypes.addressof(self._vr_in), ctypes.addressof(self._vr_int_out)
            setattr(a, "in", self._in_np.ctypes.data)
            a.int_out = ctypes.addressof(self._ticks_buf)
            bufs = (real, sat, list(zip(list(real), list(sat))), real_np, sat_np, (a, ctypes.byref(a), times, fail))
            self._samples_cache[n] = bufs
        return bufs

    def step_samples(self, h: float, n: int, v_cmd: Sequence[float] | np.ndarray | None = None,
                     x_target: Sequence[float] | np.ndarray | None = None,
                     mode: Sequence[int] | int | None = None) -> StageSamples:
        """``n`` communication steps of ``h`` seconds with the inputs held, outputs read after each.

        The same FMU trajectory and outputs as ``n`` calls of :meth:`step` with these inputs
        (the FMU holds its inputs between steps, so they are set once; ``ticks`` is read at the
        last point only): a master that records the stage at ``n`` points per vision frame pays
        one doStep, one getReal and one getBoolean per point.

        Parameters
        ----------
        h : float
            Communication step, s (>= 0).
        n : int
            Number of steps (>= 1).
        v_cmd, x_target, mode
            As in :meth:`step`, applied over all ``n`` steps.

        Returns
        -------
        StageSamples
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise FMUParameterError(f"n = {n!r} is not allowed; an integer >= 1 is required", "n")
        n = int(n)
        comp = self._slave.component
        _, _, rows, real_np, sat_np, c_args = self._sample_buffers(n)
        if fmi2_samples.available():  # setReal, the steps and getInteger in one call
            self._hold_inputs(comp, v_cmd, x_target, mode)
            t_s = self._step_samples_compiled(comp, h, c_args)
            t = float(t_s[-1])
        else:
            self._send_inputs(comp, v_cmd, x_target, mode)
            t, t_s = self._step_samples_python(comp, h, rows)
            self._check("fmi2GetInteger", self._c_get_int(comp, self._vr_int_out, 1, self._ticks_buf))
        out = real_np.reshape(n, -1, N_AXES).copy()  # (n, 5, 4): x_true, x_enc, v, following error, current
        out.flags.writeable = False
        sat = sat_np != 0
        sat.flags.writeable = False
        o = out[-1]
        last = StageState._made(t, o[0], o[1], o[2], o[3], o[4], sat[-1], int(self._ticks_buf[0]))
        t_s.flags.writeable = False
        b = out.transpose(1, 0, 2)  # b[i] is out[:, i]: (n, 4) views of the one buffer
        return StageSamples._made(t_s, b[0], b[1], b[2], b[3], b[4], sat, last)

    def _step_samples_compiled(self, comp, h: float, c_args) -> np.ndarray:
        """The steps by the compiled loop (the same calls as :meth:`_step_samples_python`); their end times."""
        a, ref, times, fail = c_args
        a.component, a.t0, a.h = comp, self._time, h
        if fmi2_samples.run(ref) != 0:
            call, status, i = fail.tolist()
            done = 0 if call == 3 else i + (call > 0)  # the steps taken (a failed get follows its step)
            self._time = float(times[done - 1]) if done else self._time
            self._raise(fmi2_samples.FAILED_CALL[call], status)
        self._time = float(times[-1])
        return times.copy()

    def _step_samples_python(self, comp, h: float, rows) -> tuple[float, np.ndarray]:
        """The steps by ctypes calls, one doStep, one getReal and one getBoolean per point; (end time, times)."""
        do_step, get_real, get_bool = self._raw_do_step, self._raw_get_real, self._raw_get_bool
        c_comp = ctypes.c_void_p(comp)
        arg_t, arg_h, arg_true = self._arg_t, self._arg_h, self._arg_true
        vr_out, n_out, vr_sat, n_axes = self._vr_out, self._arg_n_out, self._vr_sat, self._arg_n_axes
        arg_h.value = h
        t = self._time
        times = []
        for real_row, sat_row in rows:
            arg_t.value = t
            status = do_step(c_comp, arg_t, arg_h, arg_true)
            if status > 1:
                self._time = t
                self._raise("fmi2DoStep", status)
            t += h
            times.append(t)
            status = get_real(c_comp, vr_out, n_out, real_row)
            if status <= 1:
                status = get_bool(c_comp, vr_sat, n_axes, sat_row)
                call = "fmi2GetBoolean"
            else:
                call = "fmi2GetReal"
            if status > 1:
                self._time = t
                self._raise(call, status)
        self._time = t
        return t, np.array(times)

    def state(self) -> StageState:
        """The outputs now, without stepping."""
        comp = self._slave.component
        out = np.empty(self._n_out)
        self._check("fmi2GetReal", self._c_get_real(comp, self._vr_out, self._n_out,
                                                    out.ctypes.data_as(ctypes.POINTER(fmi2Real))))
        self._c_get_int(comp, self._vr_int_out, 1, self._ticks_buf)
        self._c_get_bool(comp, self._vr_sat, N_AXES, self._sat_buf)
        out.flags.writeable = False
        return StageState(self._time, out[0:4], out[4:8], out[8:12], out[12:16], out[16:20],
                          np.array(self._sat_buf, dtype=bool), int(self._ticks_buf[0]))

    def reset(self) -> None:
        """Back to the start: fmi2Reset, then the same parameters and start time, inputs zero, mode 0."""
        self._messages.clear()
        self._check("fmi2Reset", self._slave._functions["fmi2Reset"](self._slave.component))
        self._initialize()

    def close(self) -> None:
        """Terminate and free the instance and unload the library (idempotent)."""
        if not self._open:
            return
        self._open = False
        s = self._slave
        s._functions["fmi2Terminate"](s.component)  # may fail after a rejected initialization: ignored
        s._functions["fmi2FreeInstance"](s.component)
        s.freeLibrary()



def variable_table(fmu: str | os.PathLike) -> list[dict[str, object]]:
    """All variables of a .fmu (the StageServo or your own, FMI 2.0 or 3.0): name, type, causality,
    variability, unit (the variable's own or its declared type's, as the FMU declares it), start,
    value reference, description. An FMU that fails fmpy's validation is read without it."""
    md, _ = read_lenient(fmu)
    rows = []
    for v in md.modelVariables:
        rows.append({"name": v.name, "type": v.type, "causality": v.causality, "variability": v.variability,
                     "unit": variable_unit(v) or "", "start": "" if v.start is None else v.start,
                     "vr": v.valueReference, "description": v.description or ""})
    return rows

