"""fmus/mapped.py: the PiezoXY FMU as a Stage: SI at the edge, the closed-form 2nd-order step, FMI 3 = FMI 2,
a fixed-step FMU on its grid, parameters, reset, and the FMU's own errors."""
from __future__ import annotations

import math
import os
import zipfile

import numpy as np
import pytest
from scipy.linalg import expm

from microservo.errors import FMUError, FMUParameterError
from microservo.fmus.interface import MODE_POSITION, MODE_VELOCITY, Stage
from microservo.fmus.mapped import MappedStage

W = 2 * math.pi * 60.0   # PiezoXY's default omega_n, rad/s
Z = 0.7                  # its default zeta
XY = ("x", "y")


def open_piezo(path, params=None, axes=XY, encoders=True, command="position") -> MappedStage:
    return MappedStage.open(path, command, {a: f"setpoint_{a}" for a in axes}, {a: f"position_{a}" for a in axes},
                            {a: f"encoder_{a}" for a in axes} if encoders else None, params or {}, axes)


def target(x=0.0, y=0.0) -> np.ndarray:
    return np.array([x, y, 0.0, 0.0])


def closed_form_step(t, d):
    """Unit-step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), times d."""
    wd = W * math.sqrt(1 - Z * Z)
    return d * (1 - np.exp(-Z * W * t) * (np.cos(wd * t) + Z / math.sqrt(1 - Z * Z) * np.sin(wd * t)))


def test_it_is_a_stage_with_its_mapped_axes(piezo_fmu):
    with open_piezo(piezo_fmu) as st:
        assert isinstance(st, Stage)
        assert (st.name, st.axes, st.commands, st.has_encoders, st.has_thermal_growth) == \
            ("PiezoXY", ("x", "y"), ("position",), True, False)
        assert st.fmu_file == piezo_fmu and st.notes == () and st.time == 0.0
        s = st.step_samples(1 / 300, 10, x_target=target(1e-5, -2e-5), mode=MODE_POSITION)
        assert s.t_s == pytest.approx(np.arange(1, 11) / 300, abs=1e-15) and st.time == s.t_s[-1]
        assert s.x_true.shape == (10, 4) and np.all(s.x_true[:, 2:] == 0.0)       # z, theta: not moved
        assert np.all(np.isnan(s.v)) and np.all(np.isnan(s.current)) and np.all(np.isnan(s.following_error))
        assert not s.saturated.any() and s.last.ticks == 10                        # ticks: the doSteps
        np.testing.assert_array_equal(s.last.x_true, s.x_true[-1])
        np.testing.assert_array_equal(st.state().x_true, s.x_true[-1])
    with open_piezo(piezo_fmu, encoders=False) as st:
        s = st.step_samples(1e-3, 5, x_target=target(1e-5))
        assert not st.has_encoders
        np.testing.assert_array_equal(s.x_enc, s.x_true)                          # no encoder: the position


def test_si_at_the_edge_the_fmu_in_mm(piezo_fmu):
    with open_piezo(piezo_fmu, {"encoder_resolution_nm": 0.0}) as st:
        st.step_samples(1.0, 1, x_target=target(1e-5))                               # 10 µm, held for 1 s
        fmu = st._backend.fmu
        setpoint_mm, position_mm = fmu.getReal([1, 11])
        assert setpoint_mm == pytest.approx(0.01, rel=1e-15)                         # arrived as 0.01 mm
        assert position_mm == pytest.approx(0.01, abs=1e-15)
        assert st.state().x_true[0] == pytest.approx(1e-5, abs=1e-18)                # and back as 1e-5 m
        assert st.state().x_enc[0] == pytest.approx(1e-5, abs=1e-18)


def test_step_response_is_the_closed_form_second_order(piezo_fmu):
    # slew 1e12 mm/s: the 10 µm set-point ramps in 1e-14 s, a delay far below the 1e-17 m bound
    with open_piezo(piezo_fmu, {"slew_mm_s": "1e12 mm/s", "encoder_resolution_nm": 0.0}) as st:
        s = st.step_samples(1e-4, 1000, x_target=target(1e-5))
    err = np.abs(s.x_true[:, 0] - closed_form_step(s.t_s, 1e-5))
    assert err.max() < 1e-17
    overshoot = s.x_true[:, 0].max() / 1e-5 - 1
    assert overshoot == pytest.approx(math.exp(-Z * math.pi / math.sqrt(1 - Z * Z)), abs=2e-4)   # 4.6 %


def test_slew_limited_move_is_the_exact_solution_and_the_encoder_counts_nm(piezo_fmu):
    d, slew = 5e-5, 0.02                   # 50 µm at the default 20 mm/s: a 2.5 ms ramp, then held
    with open_piezo(piezo_fmu, {"encoder_resolution_nm": "5 nm"}) as st:
        s = st.step_samples(1e-4, 500, x_target=target(d))
    a = np.zeros((4, 4))                   # state [x, v, r, r']
    a[0, 1], a[1, 0], a[1, 1], a[1, 2], a[2, 3] = 1.0, -W * W, -2 * Z * W, W * W, 1.0
    t_reach = d / slew
    at_reach = expm(a * t_reach) @ [0.0, 0.0, 0.0, slew]
    at_reach[2:] = d, 0.0
    exact = [(expm(a * t) @ [0.0, 0.0, 0.0, slew])[0] if t <= t_reach else (expm(a * (t - t_reach)) @ at_reach)[0]
             for t in s.t_s]
    assert np.abs(s.x_true[:, 0] - exact).max() < 1e-17
    q = 5e-9
    assert np.all(np.abs(s.x_enc[:, 0] - s.x_true[:, 0]) <= q / 2 * (1 + 1e-9))
    np.testing.assert_allclose(s.x_enc[:, 0] / q, np.round(s.x_enc[:, 0] / q), atol=1e-6)


def test_fmi3_gives_the_same_trajectory_as_fmi2(piezo_fmu, piezo_fmu3):
    def run(path):
        rows = []
        with open_piezo(path, {"omega_n_hz": 80.0, "zeta": 0.5}) as st:
            for k, (h, n) in enumerate([(1e-4, 200), (7e-4, 50), (1 / 300, 30)]):
                s = st.step_samples(h, n, x_target=target(2e-5 * (k + 1), 4e-5 * math.sin(k)))
                rows.append(np.hstack([s.t_s[:, None], s.x_true, s.x_enc]))
        return np.vstack(rows)

    a, b = run(piezo_fmu), run(piezo_fmu3)
    assert np.abs(a[:, 1:]).max() > 1e-5
    np.testing.assert_array_equal(a, b)


def test_a_fixed_step_fmu_is_read_at_its_last_grid_point(piezo_fmu, piezo_fixed_fmu):
    dt = 1e-3
    with open_piezo(piezo_fixed_fmu) as st:
        assert st.mapping.fixed_step_s == dt
        first = st.step_samples(1 / 300, 10, x_target=target(1e-5))       # the binary takes only 1 ms steps
        second = st.step_samples(1 / 300, 10, x_target=target(-1e-5))
    with open_piezo(piezo_fmu) as ref:                                      # the same inputs on the 1 ms grid
        grid = np.vstack([ref.state().x_true, ref.step_samples(dt, 33, x_target=target(1e-5)).x_true,
                          ref.step_samples(dt, 33, x_target=target(-1e-5)).x_true])
    t = np.concatenate([first.t_s, second.t_s])
    k = np.floor(t / dt + 1e-9).astype(int)                                  # last grid point at or before t
    assert list(k[:4]) == [3, 6, 10, 13] and k[-1] == 66
    np.testing.assert_array_equal(np.vstack([first.x_true, second.x_true]), grid[k])
    assert first.t_s[-1] == pytest.approx(1 / 30) and second.last.ticks == 66


def test_reset_restarts_identically(piezo_fmu):
    with open_piezo(piezo_fmu, {"zeta": 0.3}) as st:
        a = st.step_samples(1e-3, 50, x_target=target(2e-5)).x_true
        st.reset()
        assert st.time == 0.0 and not st.state().x_true.any() and st.state().ticks == 0
        b = st.step_samples(1e-3, 50, x_target=target(2e-5)).x_true
    np.testing.assert_array_equal(a, b)


def test_parameters_in_si(piezo_fmu):
    with open_piezo(piezo_fmu) as st:
        p = st.parameters()
    assert (p["slew_mm_s"].unit, p["slew_mm_s"].start) == ("m/s", pytest.approx(0.02))
    assert (p["travel_mm"].unit, p["travel_mm"].start) == ("m", pytest.approx(1e-4))
    assert (p["omega_n_hz"].unit, p["omega_n_hz"].start) == ("Hz", 60.0)
    assert (p["zeta"].unit, p["zeta"].start) == (None, 0.7) and "omega_n_rad_s" not in p


def test_a_parameter_the_fmu_rejects_names_its_key(piezo_fmu):
    # slew_mm_s is refused when set, travel_mm when the FMU leaves initialization
    with pytest.raises(FMUParameterError) as info:
        open_piezo(piezo_fmu, {"slew_mm_s": -1.0})
    assert info.value.parameter == "slew_mm_s"
    assert str(info.value) == ("stage.params.slew_mm_s = -1.0: PiezoXY rejected it (fmi2SetReal failed with status 3 "
                               "(error).); the FMU says: fmi2SetReal: slew_mm_s = -1000 is invalid: allowed > 0 "
                               "(mm/s; inf = no limit)")
    with pytest.raises(FMUParameterError) as info:
        open_piezo(piezo_fmu, {"zeta": 0.5, "travel_mm": 0.0})
    assert info.value.parameter == "travel_mm"
    assert str(info.value).startswith("stage.params.travel_mm = 0.0: PiezoXY rejected it")
    assert str(info.value).endswith("the FMU says: fmi2ExitInitializationMode: parameter travel_mm = 0 is invalid: "
                                    "allowed a finite number > 0 (mm)")


def test_an_fmi_error_raises_fmu_error_with_the_fmus_messages(piezo_fmu):
    with open_piezo(piezo_fmu) as st:
        with pytest.raises(FMUError, match=r"PiezoXY: set inputs at t = 0 s failed: fmi2SetReal failed with status 3 "
                                           r"\(error\)\.; the FMU says: fmi2SetReal: setpoint_x = nan is invalid: "
                                           r"allowed a finite number \(mm\)"):
            st.step_samples(1e-3, 1, x_target=target(math.nan))


def test_mode_must_be_the_stage_command(piezo_fmu):
    with open_piezo(piezo_fmu) as st:
        with pytest.raises(FMUParameterError, match=r"PiezoXY takes position commands only \(stage.command\), so "
                                                    r"axes \['x', 'y'\] must be in mode 1"):
            st.step_samples(1e-3, 1, v_cmd=np.zeros(4), mode=MODE_VELOCITY)


def test_a_velocity_stage_gets_v_cmd_in_its_units(piezo_fmu, tmp_path):
    # the same binary, its set-points declared in mm/s: the velocity path converts v_cmd (m/s) to mm/s
    with zipfile.ZipFile(piezo_fmu) as zin, zipfile.ZipFile(tmp_path / "v.fmu", "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = data.replace(b'<Real unit="mm" start="0.0" />', b'<Real unit="mm/s" start="0.0" />')
            zout.writestr(item, data)
    with open_piezo(tmp_path / "v.fmu", command="velocity") as st:
        assert st.commands == ("velocity",)
        st.step_samples(1e-3, 1, v_cmd=[2e-3, -1e-3, 5.0, 5.0], x_target=target(9.0, 9.0))
        assert st._backend.fmu.getReal([1, 2]) == pytest.approx([2.0, -1.0], rel=1e-15)


def test_several_instances_and_close_cleans_up(piezo_fmu, piezo_fmu3):
    a, b, c = open_piezo(piezo_fmu), open_piezo(piezo_fmu, {"omega_n_hz": 20.0}), open_piezo(piezo_fmu3)
    dirs = [s._unzipdir for s in (a, b, c)]
    try:
        xa, xb, xc = (s.step_samples(0.01, 1, x_target=target(1e-5)).last.x_true[0] for s in (a, b, c))
        assert xa == xc and xb < xa                 # independent instances; 20 Hz responds slower
    finally:
        for s in (a, b, c):
            s.close()
            s.close()                               # idempotent
    assert not any(os.path.exists(d) for d in dirs)
    with pytest.raises(FMUError, match="the stage is closed"):
        a.step_samples(1e-3, 1)
