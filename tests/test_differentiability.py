"""Derivatives through each differentiable part of a run against central finite differences
(docs/differentiability.md): the safety filter's QP (model/safety.py), the saturation of the
actuators (model/actuators.py) and of the controller's own limits (controllers/limits.py),
the dead-zone's subgradient, and the divergence stop, which passes no derivative.

Each part is evaluated at points away from its switching surfaces (where a constraint
becomes active, a channel saturates, the dead band ends): there it is smooth and its
Jacobian is the one of the branch taken; at a switching point JAX returns one of the
one-sided derivatives or their mean, a subgradient.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phalanx.controllers.base import Signals
from phalanx.controllers.limits import bounded_gradient, saturation_error
from phalanx.model.actuators import (
    Actuators,
    apply_actuators,
    deadzone,
    hold_wheel_speeds,
    preset_actuators,
)
from phalanx.model.robots import PRESETS
from phalanx.model.safety import cbf_filter, solve_qp2
from phalanx.model.sensing import Measurement

EPS = 1e-6


def central(f, x, eps=EPS):
    """d f / d x (out..., in...) by central differences, f: array -> array."""
    f = jax.jit(f)
    x = np.asarray(x, float)
    cols = []
    for k in range(x.size):
        e = np.zeros(x.size)
        e[k] = eps
        e = e.reshape(x.shape)
        cols.append((np.asarray(f(jnp.asarray(x + e))) - np.asarray(f(jnp.asarray(x - e))))
                    / (2 * eps))
    return np.stack(cols, axis=-1).reshape(np.shape(f(jnp.asarray(x))) + x.shape)


def assert_jacobian(f, x, rtol=1e-6, atol=1e-8):
    jac = np.asarray(jax.jit(jax.jacfwd(f))(jnp.asarray(x, float)))
    np.testing.assert_allclose(jac, central(f, x), rtol=rtol, atol=atol)
    return jac


# --- the safety filter's QP ---------------------------------------------------------------


G = jnp.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])


@pytest.mark.parametrize(("x0", "b", "active"), [
    ([2.0, 3.0], [0.0, 0.0, 1.0], 0),       # inside: x* = x0
    ([-1.0, 3.0], [0.0, 0.0, 1.0], 1),      # on x >= 0: the projection onto its line
    ([-2.0, 0.0], [0.0, 0.0, 1.0], 2),      # the vertex of x = 0 and x + y = 1
])
def test_qp_solution_derivatives(x0, b, active):
    """x*(x0, b) of argmin |x - x0|^2 s.t. G x >= b: d x*/d x0 is I, I - n n^T or 0 with 0, 1
    or 2 active constraints, and d x*/d b the matching inverse of the active rows."""
    x0, b = np.asarray(x0), np.asarray(b)
    jx = assert_jacobian(lambda x: solve_qp2(x, G, jnp.asarray(b))[0], x0)
    jb = assert_jacobian(lambda bb: solve_qp2(jnp.asarray(x0), G, bb)[0], b)
    assert np.linalg.matrix_rank(jx, tol=1e-9) == 2 - active
    assert np.abs(jb).sum() > 0 if active else np.abs(jb).sum() == 0
    assert bool(solve_qp2(jnp.asarray(x0), G, jnp.asarray(b))[1])


def test_safety_filter_input_derivatives():
    """The filtered (F, tau) of two robots heading at each other, with respect to the
    nominal input and to the measured positions, while the pair's barrier row is active."""
    filt = cbf_filter(radius=np.full(2, 0.1), L=np.full(2, 0.1), m=np.full(2, 1.0),
                      J=np.full(2, 0.01), gamma=3.0, margin=0.02)
    z = np.array([[0.0, 0.0], [0.6, 0.05]])
    zdot = np.array([[0.3, 0.0], [-0.3, 0.0]])
    theta = np.array([0.0, np.pi])
    v, omega = np.array([0.3, 0.3]), np.zeros(2)
    u_nom = np.array([[2.0, 0.01], [2.0, -0.01]])

    def by_u(u):
        return filt.filter_input(jnp.asarray(z), jnp.asarray(zdot), jnp.asarray(theta),
                                 jnp.asarray(v), jnp.asarray(omega), u)[0]

    def by_z(zz):
        return filt.filter_input(zz, jnp.asarray(zdot), jnp.asarray(theta), jnp.asarray(v),
                                 jnp.asarray(omega), jnp.asarray(u_nom))[0]

    u = np.asarray(by_u(jnp.asarray(u_nom)))
    assert not np.allclose(u, u_nom)  # the filter acts
    ju = assert_jacobian(by_u, u_nom, rtol=1e-5)
    assert not np.allclose(ju.reshape(4, 4), np.eye(4))  # ... and shapes the derivative
    assert_jacobian(by_z, z, rtol=1e-5, atol=1e-6)


# --- saturation ---------------------------------------------------------------------------


def box_actuators(n=2, force=1.0, torque=0.1, fdz=0.0, tdz=0.0):
    full = lambda x: jnp.full((n,), x)  # noqa: E731
    return Actuators(full(force), full(torque), full(fdz), full(tdz), full(0.0), full(0.0),
                     full(jnp.inf), None)


def test_box_saturation_derivative():
    """clip: derivative 1 inside the limit, 0 beyond, per channel; and d/d(limit) = sign."""
    a = box_actuators()
    u = np.array([[0.5, 0.3], [-2.0, -0.05]])  # F in, tau beyond; F beyond, tau in
    jac = assert_jacobian(lambda x: apply_actuators(x, a), u)
    np.testing.assert_allclose(jac.reshape(4, 4), np.diag([1.0, 0.0, 0.0, 1.0]))
    jl = assert_jacobian(lambda lim: apply_actuators(jnp.asarray(u), a._replace(force_limit=lim)),
                         np.array([1.0, 1.0]))
    np.testing.assert_allclose(jl[:, 0, :], [[0.0, 0.0], [0.0, -1.0]])


def test_wheel_envelope_derivative():
    """Wheel torques in the motors' speed-torque envelope: the command beyond a wheel's
    envelope gives the envelope's torque, which moves with the wheel speed."""
    a = preset_actuators(PRESETS["turtlebot3_burger"], 1)
    w_max = float(a.max_wheel_speed[0])
    R = float(a.wheel_radius[0])
    plant = np.array([[0.0, 0.0, 0.0, 0.7 * w_max * R, 0.0]])  # both wheels at 0.7 w_max
    u = np.array([[40.0, 0.05]])  # far beyond the envelope's 0.3 tau_s forward

    out = np.asarray(apply_actuators(jnp.asarray(u), a, jnp.asarray(plant)))
    assert out[0, 0] < 40.0
    jp = assert_jacobian(lambda p: apply_actuators(jnp.asarray(u), a, p), plant, rtol=1e-5)
    assert abs(jp[0, 0, 0, 3]) > 0  # d F / d v: the envelope shrinks as the wheels speed up
    assert_jacobian(lambda x: apply_actuators(x, a, jnp.asarray(plant)), u)


def test_hold_wheel_speeds_derivative():
    """The projection of the wheel speeds onto |w| <= w_max after a sub-step."""
    a = preset_actuators(PRESETS["turtlebot3_burger"], 1)
    plant = np.array([[0.1, 0.2, 0.3, 0.25, 1.0]])  # the right wheel beyond its limit
    held = np.asarray(hold_wheel_speeds(jnp.asarray(plant), a))
    assert not np.allclose(held, plant)
    assert_jacobian(lambda p: hold_wheel_speeds(p, a), plant)


def test_controller_limits_derivatives():
    """The bounded formation gradient (tanh saturation of |f|) and the controller's own
    saturation error Delta u = sat(u) - u."""
    f = np.array([[0.3, -0.4], [1e-3, 2e-3], [2.0, 1.0]])
    fdot = np.array([[0.1, 0.2], [0.3, -0.1], [-0.5, 0.4]])
    f_max = jnp.full((3,), 0.5)
    assert_jacobian(lambda x: bounded_gradient(Signals(x, jnp.asarray(fdot)), f_max).f, f)
    assert_jacobian(lambda x: bounded_gradient(Signals(jnp.asarray(f), x), f_max).fdot, fdot)
    a = box_actuators()
    meas = Measurement(jnp.zeros((2, 2)), jnp.zeros((2, 2)), jnp.zeros(2), jnp.zeros(2),
                       jnp.zeros(2))
    u = np.array([[0.5, 0.3], [-2.0, -0.05]])
    jac = assert_jacobian(lambda x: saturation_error(x, a, meas), u)
    np.testing.assert_allclose(jac.reshape(4, 4), np.diag([0.0, -1.0, -1.0, 0.0]))


# --- dead-zones ------------------------------------------------------------------------


def test_deadzone_subgradient():
    """sign(c) max(|c| - b, 0): derivative 0 in the dead band, 1 outside; at the band's
    edge JAX returns a subgradient between the one-sided derivatives 0 and 1."""
    b = jnp.asarray(0.2)
    for c, want in ((0.1, 0.0), (-0.1, 0.0), (0.5, 1.0), (-0.5, 1.0)):
        assert float(jax.grad(deadzone)(jnp.asarray(c), b)) == pytest.approx(want)
        fd = (float(deadzone(jnp.asarray(c + EPS), b)) - float(deadzone(jnp.asarray(c - EPS), b))
              ) / (2 * EPS)
        assert fd == pytest.approx(want, abs=1e-9)
    edge = float(jax.grad(deadzone)(jnp.asarray(0.2), b))
    right = (float(deadzone(jnp.asarray(0.2 + EPS), b)) - 0.0) / EPS
    left = (0.0 - float(deadzone(jnp.asarray(0.2 - EPS), b))) / EPS
    assert min(left, right) - 1e-9 <= edge <= max(left, right) + 1e-9
    # and through the actuator model: d u / d deadzone = -sign(c) outside the band
    a = box_actuators(force=np.inf, torque=np.inf, fdz=0.2, tdz=0.01)
    u = np.array([[0.5, -0.3], [0.1, 0.005]])
    jac = assert_jacobian(lambda x: apply_actuators(x, a), u)
    np.testing.assert_allclose(jac.reshape(4, 4), np.diag([1.0, 1.0, 0.0, 0.0]))


# --- the divergence stop ----------------------------------------------------------------


def test_divergence_stop_passes_no_derivative():
    """A step to a state out of bound is refused: the carry keeps its last good state, whose
    derivative with respect to the refused step is zero (a branch, not a function of it)."""
    from phalanx.sim.loop import accept
    from phalanx.sim.types import STATUS_BOUND, STATUS_OK, Carry, SimConfig

    cfg = SimConfig(dt=0.01, n_records=1, bound=10.0)
    old = jnp.ones((2, 5))
    c = Carry(t=jnp.asarray(0.0), plant=old, cstate=jnp.zeros((2, 1)),
              status=jnp.asarray(STATUS_OK, jnp.int32), t_fail=jnp.asarray(jnp.inf),
              robot_fail=jnp.asarray(-1, jnp.int32), step=jnp.asarray(0, jnp.int32),
              key=jax.random.PRNGKey(0))

    def plant_after(new):
        return accept(c, new, jnp.zeros((2, 1)), cfg).plant

    fine = np.full((2, 5), 2.0)
    far = fine.copy()
    far[1, 0] = 50.0  # beyond the bound
    assert int(accept(c, jnp.asarray(far), jnp.zeros((2, 1)), cfg).status) == STATUS_BOUND
    j_fine = assert_jacobian(plant_after, fine)
    np.testing.assert_allclose(j_fine.reshape(10, 10), np.eye(10))
    j_far = assert_jacobian(plant_after, far)
    np.testing.assert_allclose(j_far, 0.0)
