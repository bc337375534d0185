"""The Riccati-like equation (45): CARE and Lyapunov cases, checks and error messages."""

import jax
import numpy as np
import pytest
from scipy import linalg

from phalanx.model.riccati import btp, error_matrices, riccati_residual, solve_riccati

jax.config.update("jax_enable_x64", True)


def test_error_matrices_are_the_kronecker_products():
    A, B = error_matrices(15.0, 4.0)
    np.testing.assert_array_equal(A, [[0, 1, 0, 0], [-4, -15, 0, 0], [0, 0, 0, 1], [0, 0, -4, -15]])
    np.testing.assert_array_equal(B, [[0, 0], [1, 0], [0, 0], [0, 1]])


@pytest.mark.parametrize("r,rho", [(0.05, 0.2), (0.05, 1.0), (1.0, 2.0), (0.02, 0.11)])
def test_care_residual_zero_and_p_positive_definite(r, rho):
    rng = np.random.default_rng(0)
    M = rng.normal(size=(4, 4))
    for Q in (np.eye(4), M @ M.T + 0.1 * np.eye(4)):
        P = solve_riccati(15.0, 4.0, Q, r, rho)
        res = riccati_residual(P, 15.0, 4.0, Q, r, rho)
        assert np.abs(res).max() < 1e-10 * max(1.0, np.abs(P).max())
        np.testing.assert_allclose(P, P.T, atol=1e-14)
        assert np.linalg.eigvalsh(P).min() > 0
        # the stabilising solution: A - c B B^T P is Hurwitz (c = 2/r - 1/rho^2)
        A, B = error_matrices(15.0, 4.0)
        c = 2 / r - 1 / rho**2
        assert np.linalg.eigvals(A - c * B @ B.T @ P).real.max() < 0


def test_default_p_by_hand():
    """Q = I4, r = 0.05, rho = 0.2: c = 15. Each 2x2 block solves the scalar-input CARE,
    checked with an independent formula via the Hamiltonian's stable subspace."""
    P = solve_riccati()
    a = np.array([[0.0, 1.0], [-4.0, -15.0]])
    b = np.array([[0.0], [1.0]])
    Hm = np.block([[a, -15.0 * b @ b.T], [-np.eye(2), -a.T]])
    w, V = np.linalg.eig(Hm)
    Vs = V[:, w.real < 0]
    p = np.real(Vs[2:] @ np.linalg.inv(Vs[:2]))
    np.testing.assert_allclose(P[:2, :2], p, rtol=1e-10)
    np.testing.assert_allclose(P[2:, 2:], p, rtol=1e-10)
    np.testing.assert_allclose(P[:2, 2:], 0.0, atol=1e-14)
    np.testing.assert_allclose(btp(P), P[[1, 3], :])


def test_lyapunov_case_when_two_rho_squared_equals_r():
    r = 0.08
    rho = np.sqrt(r / 2)
    Q = np.diag([1.0, 2.0, 3.0, 4.0])
    P = solve_riccati(15.0, 4.0, Q, r, rho)
    A, _ = error_matrices(15.0, 4.0)
    np.testing.assert_allclose(P @ A + A.T @ P + Q, 0.0, atol=1e-12)
    np.testing.assert_allclose(P, linalg.solve_continuous_lyapunov(A.T, -Q), rtol=1e-12)
    assert np.linalg.eigvalsh(P).min() > 0
    assert np.abs(riccati_residual(P, 15.0, 4.0, Q, r, rho)).max() < 1e-12
    # continuous in rho: just above the boundary the CARE solution is close to it
    P2 = solve_riccati(15.0, 4.0, Q, r, rho * (1 + 1e-6))
    np.testing.assert_allclose(P2, P, rtol=1e-4, atol=1e-6)


def _one_line(fn, *words):
    with pytest.raises(ValueError) as info:
        fn()
    msg = str(info.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg


def test_errors_name_the_value_and_the_fix():
    _one_line(lambda: solve_riccati(r=0.05, rho=0.1),
              "rho=0.1 is too small for r=0.05", "2*rho^2 >= r", "rho >= 0.158")
    _one_line(lambda: solve_riccati(r=-0.05), "r=-0.05", "positive")
    _one_line(lambda: solve_riccati(r=0.0), "r=0", "positive")
    _one_line(lambda: solve_riccati(rho=-1.0), "rho=-1", "positive")
    _one_line(lambda: solve_riccati(Q=-np.eye(4)), "positive semidefinite", "-1")
    _one_line(lambda: solve_riccati(Q=np.diag([1.0, 1.0, -0.5, 1.0])), "positive semidefinite")
    Qa = np.eye(4)
    Qa[0, 1] = 0.3
    _one_line(lambda: solve_riccati(Q=Qa), "not symmetric", "(Q + Q^T)/2")
    _one_line(lambda: solve_riccati(Q=np.eye(3)), "shape (3, 3)", "(4, 4)")
    _one_line(lambda: solve_riccati(Q=np.zeros((4, 4))), "not positive definite",
              "Q positive definite")
    _one_line(lambda: solve_riccati(k1=-1.0), "k1=-1", "positive")
    _one_line(lambda: solve_riccati(r=float("nan")), "r=nan", "finite")


def test_singular_but_detectable_q_is_accepted():
    # Q weights only the positions: (Q^1/2, A) is observable, so P > 0 still
    P = solve_riccati(Q=np.diag([1.0, 0.0, 1.0, 0.0]))
    assert np.linalg.eigvalsh(P).min() > 0
