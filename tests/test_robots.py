"""Robot model: the corrected look-ahead transform against autodiff and finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phalanx.model.lookahead import (
    body_from_lookahead,
    drift,
    h_term,
    input_matrix,
    input_matrix_inverse,
    lookahead_point,
    lookahead_velocity,
)
from phalanx.model.robots import unicycle_dynamics, wrap_angle
from phalanx.sim import rk4_step

RNG = np.random.default_rng(1234)
STATES = [jnp.asarray(np.r_[RNG.normal(size=2), RNG.uniform(-np.pi, np.pi), RNG.normal(size=2)])
          for _ in range(8)]
m, J, L = 0.2, 1.0, 0.1


def qddot_autodiff(s, u):
    """q'' = d/dt qdot(s) along the dynamics, by the chain rule with jax.jacfwd."""
    return jax.jacfwd(lambda ss: lookahead_velocity(ss, L))(s) @ unicycle_dynamics(s, u, m, J)


@pytest.mark.parametrize("s", STATES)
def test_input_matrix_and_drift_match_autodiff(s):
    gamma_ad = jax.jacfwd(lambda u: qddot_autodiff(s, u))(jnp.zeros(2))
    np.testing.assert_allclose(input_matrix(s[2], m, J, L), gamma_ad, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(drift(s, L), qddot_autodiff(s, jnp.zeros(2)), rtol=1e-12, atol=1e-12)
    # H = G g of (28) is minus the drift: q'' = -H + G u
    H = h_term(s[2], s[4], lookahead_velocity(s, L))
    np.testing.assert_allclose(H, -drift(s, L), atol=1e-12)


def test_determinant_is_constant_and_nonzero():
    th = jnp.linspace(-np.pi, np.pi, 97)
    dets = jax.vmap(lambda t: jnp.linalg.det(input_matrix(t, m, J, L)))(th)
    np.testing.assert_allclose(dets, L / (m * J), rtol=1e-12)
    for t in th[::10]:
        np.testing.assert_allclose(input_matrix_inverse(t, m, J, L) @ input_matrix(t, m, J, L),
                                   np.eye(2), atol=1e-12)


def test_printed_gamma_is_singular_at_quarter_pi():
    """The paper's printed sign (13) gives det = -L cos(2 theta)/(m J): zero at pi/4."""
    th = np.pi / 4
    printed = np.array([[np.cos(th) / m, -L * np.sin(th) / J],
                        [np.sin(th) / m, -L * np.cos(th) / J]])
    assert abs(np.linalg.det(printed)) < 1e-12
    assert abs(np.linalg.det(np.asarray(input_matrix(th, m, J, L)))) > 0.1


def test_qddot_matches_finite_difference_of_simulated_trajectory():
    s0 = jnp.array([0.3, -0.2, 0.7, 0.4, -1.1])
    u = jnp.array([0.05, 0.2])
    h = 1e-4

    def field(t, s):
        return unicycle_dynamics(s, u, m, J), None

    s1, _ = rk4_step(field, 0.0, s0, h)
    s2, _ = rk4_step(field, h, s1, h)
    sm, _ = rk4_step(field, 0.0, s0, -h)
    q = [lookahead_point(x, L) for x in (sm, s0, s1)]
    fd = (q[2] - 2 * q[1] + q[0]) / h**2
    formula = input_matrix(s0[2], m, J, L) @ u + drift(s0, L)
    np.testing.assert_allclose(fd, formula, rtol=1e-5, atol=1e-6)
    del s2


@pytest.mark.parametrize("s", STATES)
def test_inverse_map_round_trips(s):
    q = lookahead_point(s, L)
    qd = lookahead_velocity(s, L)
    r, v, om = body_from_lookahead(q, qd, s[2], L)
    np.testing.assert_allclose(r, s[:2], atol=1e-12)
    np.testing.assert_allclose([v, om], s[3:], atol=1e-12)


def test_wrap_angle():
    th = jnp.array([0.0, np.pi, -np.pi, 3 * np.pi, 7.0, -7.0])
    w = np.asarray(wrap_angle(th))
    assert np.all(w > -np.pi) and np.all(w <= np.pi + 1e-12)
    np.testing.assert_allclose(np.cos(w), np.cos(th), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(th), atol=1e-12)
