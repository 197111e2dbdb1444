"""Eq. (15)-(17) controller: closed forms, optimality of eq. 17 for eq. 16, validation."""
from __future__ import annotations

import numpy as np
import pytest

from microservo.controllers.law import ControlledActiveVision, control_input, gain_matrix, limit_velocity
from microservo.errors import InputError

PITCH_M = 87.5e-6
T = 1 / 30
TABLE1_MQ = [(20, 90.0), (100, 75.0), (200, 100.0), (500, 75.0)]   # magnification, Q (Table 1)


def translation_jacobian(m, n_features=1):
    """Stage x, y Jacobian of M features under pure translation (eqs. 5, 6 with {C}/{T} signs)."""
    return np.tile(np.diag([m / PITCH_M, -m / PITCH_M]), (n_features, 1))


def error_transition(J, K):
    """The ideal loop's error transition (eq. 15 closed by u = -K e): e(k+1) = (I - T J K) e(k)."""
    return np.eye(J.shape[0]) - T * (J @ K)


def translation_pole(j_px_per_m, q, L):
    """Closed form of one translation axis: p = L / (T^2 j^2 q + L)."""
    return L / (T ** 2 * j_px_per_m ** 2 * q + L)


def cost(x, xd, J, u, Q, L):
    """Eq. (16) evaluated on the eq. (15) prediction."""
    e = x + T * J @ u - xd
    return e @ Q @ e + u @ L @ u


def random_design(rng, rows=6, n=3, rank=4):
    B = rng.normal(size=(rows, rank))
    Q = B @ B.T                                  # PSD, rank-deficient on purpose
    C = rng.normal(size=(n, n))
    L = (C @ C.T + 0.5 * np.eye(n)) * 1e8        # PD, in the px^2 s^2/m^2 range of the stage
    J = rng.normal(size=(rows, n)) * 2e5         # px/m, the 20X order of magnitude
    return J, Q, L


@pytest.mark.parametrize("m, q", TABLE1_MQ)
@pytest.mark.parametrize("n_features", [1, 3])
@pytest.mark.parametrize("L", [1e8, 3e10])
def test_closed_loop_eigenvalues_equal_translation_pole(m, q, n_features, L):
    J = translation_jacobian(m, n_features)
    K = ControlledActiveVision(Q=q, L=L, T=T).gain(J)
    eig = np.sort(np.linalg.eigvals(error_transition(J, K)).real)
    p = translation_pole(m / PITCH_M, n_features * q, L)   # J^2 summed over the M features
    expected = np.sort(np.r_[p, p, np.ones(2 * n_features - 2)])
    # eigenvalues of a 6x6 float matrix: rounding ~1e-15 relative to its unit-size entries
    np.testing.assert_allclose(eig, expected, rtol=0, atol=1e-9)


def test_one_stage_space_L_cannot_give_one_pole_at_every_objective():
    # T^2 J^2 Q spans 625 x (Q ratio) across the objectives: with one L the poles differ by about that
    J = np.array([m / PITCH_M for m, _ in TABLE1_MQ])
    Q = np.array([q for _, q in TABLE1_MQ])
    p = np.array([np.sort(np.linalg.eigvals(error_transition(
        translation_jacobian(m), ControlledActiveVision(Q=q, L=1e8, T=T).gain(translation_jacobian(m)))).real)[0]
        for m, q in TABLE1_MQ])
    np.testing.assert_allclose(p, translation_pole(J, Q, 1e8), rtol=1e-9)
    assert np.all(p < 0.02) and p[0] / p[-1] > 400


def test_eq17_minimises_eq16():
    rng = np.random.default_rng(17)
    J, Q, L = random_design(rng)
    law = ControlledActiveVision(Q=Q, L=L, T=T)
    x = rng.uniform(0, 640, 6)
    xd = rng.uniform(0, 640, 6)
    u = control_input(law, J, x, xd)
    # stationarity of eq. 16: 2 T J^T Q (x + T J u - x_D) + 2 L u = 0
    grad = 2 * T * J.T @ Q @ (x + T * J @ u - xd) + 2 * L @ u
    scale = np.abs(2 * T * J.T @ Q @ (x - xd)).max()
    assert np.abs(grad).max() < 1e-9 * scale      # linear solve: rounding ~1e-13 of the scale
    F0 = cost(x, xd, J, u, Q, L)
    H = T * T * J.T @ Q @ J + L
    for _ in range(50):
        d = rng.normal(size=3) * np.abs(u).max() * rng.choice([1e-3, 1e-1, 1.0])
        F1 = cost(x, xd, J, u + d, Q, L)
        assert F1 > F0
        # quadratic identity F(u + d) - F(u) = d^T H d at the minimiser; float rounding of F ~1e-12 F
        assert F1 - F0 == pytest.approx(d @ H @ d, rel=1e-6, abs=1e-10 * F0)


def test_gain_matrix_forms_agree_and_match_inverse_formula():
    rng = np.random.default_rng(3)
    J, _, _ = random_design(rng)
    qd = rng.uniform(0, 100, 6)
    K_scalar = gain_matrix(J, 75.0, 1e8, T)
    K_full = gain_matrix(J, 75.0 * np.eye(6), 1e8 * np.eye(3), T)
    K_diag = gain_matrix(J, qd, np.full(3, 1e8), T)
    inv = np.linalg.inv(T * J.T @ np.diag(qd) @ (T * J) + 1e8 * np.eye(3)) @ (T * J.T @ np.diag(qd))
    np.testing.assert_allclose(K_scalar, K_full, rtol=1e-12)   # same arithmetic up to rounding
    np.testing.assert_allclose(K_diag, inv, rtol=1e-8)         # inverse vs solve: cond ~1e3
    assert K_scalar.shape == (3, 6)


def test_deadbeat_translation_reaches_the_target_in_one_step():
    m = 500
    J = translation_jacobian(m, 2)
    law = ControlledActiveVision(Q=75.0, L=1e-6, T=T)     # L << T^2 J^2 Q: deadbeat
    x = np.array([[369.5, 239.5], [400.0, 100.0]])
    xd = x - (50.0, 0.0)
    u = control_input(law, J, x, xd)
    x1 = x + T * (J @ u).reshape(-1, 2)                     # eq. 15
    np.testing.assert_allclose(x1, xd, atol=1e-6)           # pole ~1e-18: one-step convergence
    np.testing.assert_allclose(u, [-50 * PITCH_M / m / T, 0.0], rtol=1e-9)   # 0.26 mm/s at 500X


def test_velocity_limit_keeps_direction():
    J = translation_jacobian(20)
    law = ControlledActiveVision(Q=90.0, L=1e6, T=T, v_max=(1e-3, 2e-3))
    u_free = control_input(ControlledActiveVision(Q=90.0, L=1e6, T=T), J, [[369.5, 289.5]], [[319.5, 239.5]])
    u = control_input(law, J, [[369.5, 289.5]], [[319.5, 239.5]])
    assert np.max(np.abs(u) / (1e-3, 2e-3)) == pytest.approx(1.0, rel=1e-12)   # binding limit met exactly
    np.testing.assert_allclose(u / np.linalg.norm(u), u_free / np.linalg.norm(u_free), rtol=1e-12)
    np.testing.assert_array_equal(limit_velocity([1e-4, -1e-4], 1e-3), [1e-4, -1e-4])   # inside: untouched
    np.testing.assert_array_equal(limit_velocity([4e-3, -1e-3], 2e-3), [2e-3, -0.5e-3])


@pytest.mark.parametrize("kwargs, match", [
    (dict(Q=-1.0, L=1.0, T=T), "Q"),
    (dict(Q=np.diag([1.0, -0.5]), L=1.0, T=T), "Q has eigenvalue -0.5"),
    (dict(Q=[[1.0, 2.0], [0.0, 1.0]], L=1.0, T=T), "Q is not symmetric"),
    (dict(Q=np.ones((2, 3)), L=1.0, T=T), r"Q has shape \(2, 3\)"),
    (dict(Q=1.0, L=0.0, T=T), "L"),
    (dict(Q=1.0, L=[[1.0, 2.0], [2.0, 1.0]], T=T), "L has eigenvalue -1"),
    (dict(Q=1.0, L=[1.0, np.nan], T=T), "L contains non-finite"),
    (dict(Q=1.0, L=1.0, T=0.0), "T=0"),
    (dict(Q=1.0, L=1.0, T=T, v_max=[1.0, -1.0]), "v_max"),
])
def test_bad_designs_raise_design_error(kwargs, match):
    with pytest.raises(InputError, match=match):
        ControlledActiveVision(**kwargs)


def test_psd_q_with_zero_eigenvalue_is_allowed():
    law = ControlledActiveVision(Q=np.diag([1.0, 0.0]), L=1.0, T=T)
    assert law.Q.shape == (2, 2) and not law.Q.flags.writeable


def test_bad_runtime_inputs_raise_law_error():
    J = translation_jacobian(100, 2)
    law = ControlledActiveVision(Q=75.0, L=1e8, T=T, v_max=[1e-3, 1e-3, 1e-3])
    good = np.zeros((2, 2))
    with pytest.raises(InputError, match=r"x is non-finite at feature\(s\) \[1\]"):
        control_input(law, J, [[0.0, 0.0], [np.nan, 0.0]], good)
    with pytest.raises(InputError, match="x_desired_next has shape"):
        control_input(law, J, good, np.zeros(3))
    with pytest.raises(InputError, match="J has shape"):
        control_input(law, np.zeros((3, 2)), good, good)
    with pytest.raises(InputError, match="v_max has 3 limits"):
        control_input(law, J, good, good)
    with pytest.raises(InputError, match="Q has shape"):
        gain_matrix(J, np.eye(2), 1.0, T)


def test_image_space_weight_gives_one_pole_at_every_magnification():
    # L = l J^T J: the closed loop's non-trivial eigenvalues are l/(T^2 q + l) whatever m and M.
    from microservo.controllers.law import image_space_weight

    T, l = 1 / 30, 0.02
    for m, q in [(20, 90.0), (100, 75.0), (200, 100.0), (500, 75.0)]:
        j = m / 87.5e-6
        J = np.tile(np.array([[j, 0.0], [0.0, -j]]), (3, 1))  # 3 features, x/y translation
        L = image_space_weight(J, l)
        K = gain_matrix(J, q, L, T)
        ev = np.sort(np.linalg.eigvals(error_transition(J, K)).real)
        expected = l / (T ** 2 * q + l)
        assert ev[:2] == pytest.approx([expected, expected], rel=1e-9)   # the two controllable modes
        assert ev[2:] == pytest.approx(np.ones(4), rel=1e-12)            # error modes no dof can move


def test_image_space_weight_refuses_invisible_dof():
    from microservo.controllers.law import image_space_weight

    J = np.array([[1.0, 0.0], [0.0, 0.0]])
    with pytest.raises(InputError, match="rank deficient"):
        image_space_weight(J, 0.02)
