"""microservo.analysis.models: the discretized loop of eqs. 15/17 against closed forms."""
import math

import control
import numpy as np
import pytest

from microservo.analysis import models
from microservo.errors import InputError

T = 1.0 / 30.0


def eq17_gain(J, Q, L, T):
    """Test oracle: eq. (17) written out, K = (T^2 J^T Q J + L)^-1 T J^T Q."""
    return np.linalg.solve(T**2 * J.T @ Q @ J + L, T * J.T @ Q)


def translation(j, q, l):
    J = np.diag([j, -j])  # one feature, image y opposite to task Y (microservo.controllers.projection)
    return J, eq17_gain(J, q * np.eye(2), l * np.eye(2), T)


@pytest.mark.parametrize("j,q,l", [(2.2857e5, 90.0, 1e8), (1.1429e6, 75.0, 1e8), (2.2857e5, 90.0, 5.2e9),
                                   (5.7143e6, 75.0, 1e12)])
def test_pure_translation_pole_is_closed_form(j, q, l):
    J, K = translation(j, q, l)
    p = l / (T**2 * j**2 * q + l)
    poles = models.servo_loop(J, K, T).poles()
    assert len(poles) == 2  # minimal: one state per controlled axis
    # eig of a 2x2 diagonal matrix: rounding only
    np.testing.assert_allclose(np.sort(poles.real), [p, p], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(poles.imag, 0.0, atol=1e-12)


def test_step_response_is_geometric():
    J, K = translation(2.2857e5, 90.0, 5e9)
    p = 5e9 / (T**2 * 2.2857e5**2 * 90 + 5e9)
    sys = models.servo_loop(J, K, T)
    resp = control.step_response(sys[0, 0], T=np.arange(20) * T)
    # x(k) = 1 - p^k for a unit step of x_D with x(0) = 0; lsim rounding only
    np.testing.assert_allclose(np.squeeze(resp.outputs), 1 - p ** np.arange(20), atol=1e-12)
    # the other axis does not move
    np.testing.assert_allclose(np.squeeze(control.step_response(sys[1, 0], T=np.arange(20) * T).outputs), 0, atol=1e-12)


def roots_with_latency(g, d):
    """Oracle: characteristic polynomial z^d (z - 1) + g of the loop g/(z-1) z^-d."""
    return np.roots(np.concatenate(([1.0, -1.0], np.zeros(d))) + np.concatenate((np.zeros(d + 1), [g])))


@pytest.mark.parametrize("l", [1e8, 2e9, 5e9, 2e10])
@pytest.mark.parametrize("d", [1, 2, 3])
def test_latency_poles_match_characteristic_polynomial(l, d):
    j, q = 2.2857e5, 90.0
    J, K = translation(j, q, l)
    g = 1 - l / (T**2 * j**2 * q + l)
    poles = models.servo_loop(J, K, T, latency_frames=d).poles()
    want = roots_with_latency(g, d)
    # each axis contributes the same d+1 roots; np.roots vs eig agree to ~1e-9 for these well-separated roots
    np.testing.assert_allclose(np.sort(np.abs(poles)), np.sort(np.abs(np.concatenate([want, want]))), atol=1e-7)


def test_one_frame_latency_gives_radius_sqrt_g():
    # z^2 - z + g = 0 has |z|^2 = g: deadbeat-like designs (g -> 1) oscillate almost undamped with d = 1
    J, K = translation(5.7143e6, 75.0, 1e8)
    g = 1 - 1e8 / (T**2 * 5.7143e6**2 * 75 + 1e8)
    rho = np.max(np.abs(models.servo_loop(J, K, T, latency_frames=1).poles()))
    assert rho == pytest.approx(math.sqrt(g), rel=1e-9)  # rounding of a 4x4 eig


@pytest.mark.parametrize("l", [1e8, 2e9, 5e9, 2e10, 1e11])
def test_max_stable_latency_matches_roots(l):
    j, q = 2.2857e5, 90.0
    J, K = translation(j, q, l)
    g = 1 - l / (T**2 * j**2 * q + l)
    expected = -1
    for d in range(31):
        if np.max(np.abs(roots_with_latency(g, d))) >= 1:
            break
        expected = d
    assert models.max_stable_latency(J, K, T) == expected
    assert expected >= 1


@pytest.mark.parametrize("g", [1.0, 0.98, 0.5, 0.2])
def test_margins_of_integrating_loop(g):
    # L(z) = g/(z - 1): phase crossover at z = -1 where |L| = g/2 -> GM = 2/g;
    # gain crossover where 2 sin(w T/2) = g, phase -(90 + w T/2) deg -> PM = 90 - asin(g/2) (deg)
    loop = control.ss([[1.0]], [[1.0]], [[g]], [[0.0]], dt=T)
    gm_db, pm = models.margins(loop)
    assert gm_db == pytest.approx(20 * math.log10(2 / g), abs=1e-6)  # closed form; frequency search rounding
    assert pm == pytest.approx(90 - math.degrees(math.asin(g / 2)), abs=1e-3)


def test_axis_loop_is_scalar_loop_when_decoupled():
    j, q, l = 1.1429e6, 75.0, 1e8
    J, K = translation(j, q, l)
    for axis in (0, 1):
        loop = models.axis_loop(J, K, T, axis, latency_frames=1)
        g = K[axis, axis] * J[axis, axis] * T
        for z in np.exp(1j * np.array([0.1, 1.0, 2.5])):
            # k j T/(z - 1) z^-1 exactly; rounding only
            assert complex(np.squeeze(loop(z))) == pytest.approx(g / (z - 1) / z, rel=1e-9)


def test_multi_feature_rigid_motion():
    # three features, x, y and in-plane rotation: a J with the structure of microservo.controllers.jacobian's
    rng = np.random.default_rng(5)
    j = 1.1429e6
    pts = rng.uniform(-1e-4, 1e-4, size=(3, 2))  # task-frame offsets of the features from the rotation axis, m
    J = np.zeros((6, 3))
    J[0::2, 0] = j
    J[1::2, 1] = -j
    J[0::2, 2] = -j * pts[:, 1]
    J[1::2, 2] = -j * pts[:, 0]
    Q = 75.0 * np.eye(6)
    L = np.diag([1e9, 1e9, 1e3])
    K = eq17_gain(J, Q, L, T)
    sys = models.servo_loop(J, K, T, latency_frames=2)
    assert sys.nstates == 3 + 2 * 3
    # with d = 0 the poles are eig(I - T K J) (eq. 15 closed by eq. 17)
    np.testing.assert_allclose(np.sort(models.servo_loop(J, K, T).poles().real),
                               np.sort(np.linalg.eigvals(np.eye(3) - T * K @ J).real), atol=1e-12)
    # a reachable target (a rigid motion) is reached exactly: DC gain maps J dp to J dp
    dp = np.array([3e-6, -1e-6, 2e-3])
    np.testing.assert_allclose(control.dcgain(sys) @ (J @ dp), J @ dp, rtol=1e-8)


def test_stage_model_shape_and_dt_checked():
    J, K = translation(2e5, 90, 1e8)
    with pytest.raises(InputError, match="dt"):
        models.servo_loop(J, K, T, stage=control.ss([[0.0]], [[1.0]], [[1.0]], [[0.0]]))
    with pytest.raises(InputError, match="2 controlled"):
        models.servo_loop(J, K, T, stage=[models.ideal_stage(T)] * 3)


@pytest.mark.parametrize("kwargs,field", [({"latency_frames": -1}, "latency_frames"),
                                          ({"latency_frames": 1.5}, "latency_frames")])
def test_bad_latency(kwargs, field):
    J, K = translation(2e5, 90, 1e8)
    with pytest.raises(ValueError, match=field):
        models.servo_loop(J, K, T, **kwargs)


def test_bad_T_and_shapes():
    J, K = translation(2e5, 90, 1e8)
    with pytest.raises(InputError, match="T = "):
        models.servo_loop(J, K, 0.0)
    with pytest.raises(InputError, match="K has shape"):
        models.servo_loop(J, K[:, :1], T)
