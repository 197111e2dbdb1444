"""Linear model of one StageServo axis (velocity command -> true position), from the FMU's parameters.

The numbers are the FMU's own: the start values of ``fmus/src/modelDescription.xml``
(the model description the built .fmu carries), overridden by name like a scenario's
``[stage] params``; nothing is copied here.

Model (load coordinate; SI: m, s, A, kg; rad for THETA)
-------------------------------------------------------
Rigid transmission of ratio ``r`` (lead screw ``pitch / 2 pi`` m/rad, or ``1 / gear_ratio``):
``M = m + J_rotor / r^2``, ``k_f = K_t / r``, ``b = b_viscous + b_motor / r^2``.

* set-point integrator (velocity mode): ``x_sp' = u`` (u: velocity command, m/s)
* PMAC-style PID with feed-forward on the following error ``e = x_sp - x``:
  ``i_cmd = k_p e + k_i int(e) - k_d v + k_vff u + k_aff u'``
* current-mode amplifier, first order at its bandwidth: ``i' = lam (i_cmd - i)``,
  ``lam = 2 pi f_current_loop``
* mechanics: ``M v' = k_f i - b v``, ``x' = v``; output the true position ``x``.

The acceleration feed-forward acts on ``u'``: for a held (piecewise-constant) command an
impulse at each change. It is realised without a derivative by the state
``w = i - lam k_aff u`` (the current minus its jump), so that
``w' = lam (k_p e + k_i int(e) - k_d v + k_vff u - w - lam k_aff u)`` and
``M v' = k_f (w + lam k_aff u) - b v``. States ``(x_sp, int(e), x, v, w)``.

Continuous PID, and why
-----------------------
The PID runs at ``pid_rate_hz`` (2.2 kHz) in the FMU; here it is approximated as
continuous. Its loop poles (about 25 Hz with the default tuning, ``microservo.fmus.tuning``) are two
decades below the PID rate, so the zero-order hold of the PID output costs a delay of
half a tick (0.23 ms, 2 deg of phase at 25 Hz); and 2200 / 30 = 73.3 ticks per frame is
not a whole number, so an exact discrete model at the PID rate would be periodically
time-varying at the frame rate. The continuous model is discretised once at the vision
period, ``control.c2d(sys, T, "zoh")``: the velocity command is held over a frame, as the
master does.

Timing of the PID grid (``input_delay_ticks``, default 1): a command set at a frame time
reaches the PID at its next tick, the PID's output is held for a tick (half a tick of lag)
and the FMU reports the state of the last tick at or before the frame time; with 73.3
ticks per frame these offsets average about one tick. The discrete model therefore holds
the command over ``[kT + tau, (k+1)T + tau]``, ``tau = input_delay_ticks / pid_rate_hz``,
built from two ``c2d`` pieces (the modified z-transform):
``x(k+1) = Phi x(k) + Gamma_1 u(k-1) + Gamma_0 u(k)`` with ``Phi = Phi(T-tau) Phi(tau)``,
``Gamma_0 = Gamma(T-tau)``, ``Gamma_1 = Phi(T-tau) Gamma(tau)``; one extra state holds
``u(k-1)``.

What the linear model leaves out: Coulomb friction, encoder quantisation (the PID sees
whole counts), the set-point's velocity clamp (``v_max``) and slew limit (``a_max``, a
command step of ``dv`` lags the set-point by ``dv^2 / (2 a_max)``), the amplifier's
current and voltage limits, the velocity measured by differencing counts, gravity on Z
(a constant the integrator holds) and thermal growth.
"""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass

import control
import numpy as np

from microservo.errors import InputError
from microservo.fmus.parameters import parameter_defaults

#: Parameter-name prefix of each stage dof in the model description (axis order X, Y, Z, THETA).
AXIS_PREFIX = {"x": "x", "y": "y", "z": "z", "theta": "theta"}


def model_description_parameters() -> dict[str, float]:
    """Start values of the FMU's parameters, from its shipped ``modelDescription.xml``."""
    return parameter_defaults()


def fmu_parameters(overrides: dict | None = None) -> dict[str, float]:
    """The FMU's parameters (model-description start values) with ``overrides`` applied.

    Raises
    ------
    InputError
        For an override whose name the FMU does not have, or a non-numeric value.
    """
    params = model_description_parameters()
    for name, value in (overrides or {}).items():
        if name not in params:
            near = difflib.get_close_matches(name, params, n=3)
            hint = f"; did you mean {', '.join(near)}?" if near else ""
            raise InputError(f"stage parameter {name!r}: the StageServo FMU has no such parameter{hint}")
        try:
            params[name] = float(value)
        except (TypeError, ValueError):
            raise InputError(f"stage parameter {name} = {value!r}: must be a number (SI units)") from None
    return params


@dataclass(frozen=True)
class AxisModel:
    """The rigid-axis constants and PID gains of one axis (load coordinate, SI units)."""

    axis: str
    M: float            # equivalent inertia at the load, kg (kg m^2)
    kf: float           # force per ampere, N/A (N m/A)
    b: float            # equivalent viscous coefficient, N s/m (N m s/rad)
    lam: float          # current-loop bandwidth, rad/s
    kp: float
    ki: float
    kd: float
    kvff: float
    kaff: float
    pid_rate_hz: float
    v_max: float        # set-point velocity clamp, m/s (rad/s)
    a_max: float        # set-point slew limit, m/s^2 (rad/s^2)
    count_size: float   # encoder count at the load, m (rad)


def axis_model(params: dict, axis: str) -> AxisModel:
    """Reduce one axis's FMU parameters to the constants of the linear model (see module docstring)."""
    if axis not in AXIS_PREFIX:
        raise InputError(f"axis = {axis!r}: must be one of {', '.join(AXIS_PREFIX)}")
    pre = AXIS_PREFIX[axis]

    def get(name):
        key = f"{pre}.{name}"
        if key not in params:
            raise InputError(f"stage parameter {key!r} missing from the FMU's parameters")
        return float(params[key])

    if axis == "theta":
        r = 1.0 / get("gear_ratio")
        load = get("inertia")
        count = 2.0 * math.pi * r / get("counts_per_rev")
    else:
        r = get("pitch") / (2.0 * math.pi)
        load = get("mass")
        count = 1e-3 / get("counts_per_mm")
    M = load + get("J_rotor") / r**2
    kf = get("Kt") / r
    b = get("b_viscous") + get("b_motor") / r**2
    for name, val in (("M", M), ("kf", kf)):
        if not (math.isfinite(val) and val > 0):
            raise InputError(f"axis {axis}: derived {name} = {val!r} must be > 0; check its parameters")
    return AxisModel(axis=axis, M=M, kf=kf, b=b, lam=2.0 * math.pi * get("f_current_loop"),
                     kp=get("kp"), ki=get("ki"), kd=get("kd"), kvff=get("kvff"), kaff=get("kaff"),
                     pid_rate_hz=float(params.get("pid_rate_hz", math.nan)), v_max=get("v_max"),
                     a_max=get("a_max"), count_size=count)


def continuous_stage(params: dict | None = None, axis: str = "x") -> control.StateSpace:
    """Continuous linear model of one axis: velocity command (m/s) -> true position (m).

    States ``(x_sp, int(e), x, v, w)``; see the module docstring for the equations.
    ``params`` defaults to :func:`fmu_parameters`.
    """
    a = axis_model(fmu_parameters() if params is None else params, axis)
    lam, M = a.lam, a.M
    A = np.array([
        [0.0, 0.0, 0.0, 0.0, 0.0],                                       # x_sp' = u
        [1.0, 0.0, -1.0, 0.0, 0.0],                                      # int(e)' = x_sp - x
        [0.0, 0.0, 0.0, 1.0, 0.0],                                       # x' = v
        [0.0, 0.0, 0.0, -a.b / M, a.kf / M],                             # v' = (kf w - b v)/M + ...
        [lam * a.kp, lam * a.ki, -lam * a.kp, -lam * a.kd, -lam],        # w' = lam (i_cmd - i) - lam kaff u'
    ])
    B = np.array([[1.0], [0.0], [0.0], [a.kf * lam * a.kaff / M], [lam * (a.kvff - lam * a.kaff)]])
    C = np.array([[0.0, 0.0, 1.0, 0.0, 0.0]])
    return control.ss(A, B, C, [[0.0]], inputs=[f"{axis}_v_cmd"], outputs=[f"{axis}_x_true"],
                      states=["x_sp", "int_e", "x", "v", "w"])


#: Default delay of the held command behind the frame time, in PID ticks (see module docstring).
INPUT_DELAY_TICKS = 1.0


def discrete_stage(T: float, axis: str = "x", params: dict | None = None,
                   input_delay_ticks: float = INPUT_DELAY_TICKS) -> control.StateSpace:
    """The axis model at the vision period ``T`` (s): velocity command held over each frame.

    ``input_delay_ticks = 0`` is exactly ``control.c2d(sys, T, "zoh")``; otherwise the
    hold is delayed by ``tau = input_delay_ticks / pid_rate_hz`` (< T), modified
    z-transform from two ``c2d`` pieces, one extra state (the previous command).
    Input m/s (rad/s), output m (rad), ``dt = T``.
    """
    T = float(T)
    if not (math.isfinite(T) and T > 0):
        raise InputError(f"T = {T!r} s: the vision period must be > 0")
    params = fmu_parameters() if params is None else params
    sys = continuous_stage(params, axis)
    tau = float(input_delay_ticks) / float(params["pid_rate_hz"])
    if not (math.isfinite(tau) and 0.0 <= tau < T):
        raise InputError(f"input_delay_ticks = {input_delay_ticks!r}: the delay must be >= 0 and shorter "
                              f"than one frame ({T * params['pid_rate_hz']:.1f} ticks)")
    if tau == 0.0:
        return control.c2d(sys, T, "zoh")
    first, rest = control.c2d(sys, tau, "zoh"), control.c2d(sys, T - tau, "zoh")
    n = sys.nstates
    A = np.block([[rest.A @ first.A, rest.A @ first.B], [np.zeros((1, n)), np.zeros((1, 1))]])
    B = np.vstack([rest.B, [[1.0]]])
    C = np.hstack([sys.C, [[0.0]]])
    return control.ss(A, B, C, [[0.0]], dt=T)


def discrete_stage_models(T: float, dofs=("x", "y"), overrides: dict | None = None,
                          input_delay_ticks: float = INPUT_DELAY_TICKS) -> list[control.StateSpace]:
    """One :func:`discrete_stage` per controlled dof, the FMU's parameters with ``overrides``."""
    params = fmu_parameters(overrides)
    return [discrete_stage(T, d, params, input_delay_ticks) for d in dofs]
