"""Kinematic look-ahead baseline: velocity commands from the gradient flow (7), a velocity loop.

Kinematic swarm testbeds (the Robotarium, TurtleBot3 ``cmd_vel``) command velocities,
not forces. This baseline does the same and closes a low-level velocity loop to drive
the dynamic plant (8)-(9). Per robot i (index dropped):

    z'_ref  = -k_f f                                                   (7), scaled by k_f
    v_ref   = z'_ref,x cos(theta) + z'_ref,y sin(theta)                (18), corrected
    w_ref   = (-z'_ref,x sin(theta) + z'_ref,y cos(theta)) / L         (18), corrected
    (v_ref, w_ref) <- c (v_ref, w_ref),
        c = min(1, v_max/|v_ref|, w_max/|w_ref|, W_max/|w_R|, W_max/|w_L|)
    F       = m_hat [k_v (b v_ref - v) + k_i I_v],     I_v' = v_ref - v
    tau     = J_hat [k_w (b w_ref - w) + k_i I_w],     I_w' = w_ref - w

``c`` scales both commands by one factor, so a saturated command keeps its curvature
(the Robotarium's wheel-speed scaling); ``w_R, w_L = (v_ref +- w_ref W / 2) / R`` are the
commanded wheel speeds. The velocity loop is a PI with set-point weight b, scaled by the
model's m_hat, J_hat (the robot's nominal mass and inertia) so that its bandwidth does not
depend on them. With the true values, v(s) / v_ref(s) = (b k_v s + k_i) / (s^2 + k_v s +
k_i): k_v = 10 1/s, k_i = 25 1/s^2 put a double pole at -5 1/s, and b = 0.5 puts the zero
on it, so the speed follows a step of v_ref as 5 / (s + 5), without overshoot (with b = 1
it overshoots by 14 %, and a command held at the wheel speed limit would be exceeded).
The integrals reject constant disturbances; they are frozen while |I| >= integral_limit
and growing (anti-windup). The actuator limits of the scenario act on (F, tau) after this,
as for every controller.

Unlike (28) this controller has no formation-error integral (24): it leaves the centroid
where it is (sum_i f_i = 0) and it needs no f'.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import Array

from phalanx.controllers.base import Signals
from phalanx.model.sensing import Measurement


def velocity_command(zdot_ref: Array, theta: Array, L: Array) -> tuple[Array, Array]:
    """The speed and turn rate that move the look-ahead point at zdot_ref, eq. (18).

    Parameters
    ----------
    zdot_ref : Array, shape (2,)
        Wanted velocity of the look-ahead point [m/s].
    theta : Array, shape ()
        Heading [rad].
    L : Array, shape ()
        Look-ahead distance [m].

    Returns
    -------
    v_ref, w_ref : Array, shape ()
        Forward speed [m/s] and turn rate [rad/s].
    """
    c, s = jnp.cos(theta), jnp.sin(theta)
    return zdot_ref[0] * c + zdot_ref[1] * s, (-zdot_ref[0] * s + zdot_ref[1] * c) / L


def limit_velocity(
    v: Array, w: Array, max_speed: Array, max_turn_rate: Array,
    wheel_radius: Array, track: Array, max_wheel_speed: Array,
) -> tuple[Array, Array]:
    """Scale (v, w) by one factor c <= 1 so that |v|, |w| and both wheel speeds are in limits.

    Parameters
    ----------
    v, w : Array, shape (N,)
        Forward speeds [m/s] and turn rates [rad/s].
    max_speed, max_turn_rate : Array, shape (N,)
        Limits [m/s], [rad/s]; inf: off.
    wheel_radius, track : Array, shape (N,)
        Wheel geometry [m]; wheel_radius = 0: none (wheel limit ignored).
    max_wheel_speed : Array, shape (N,)
        Wheel speed limit [rad/s]; inf: off.

    Returns
    -------
    v, w : Array, shape (N,)
        c v and c w; the curvature w / v is kept.
    """
    has_wheels = wheel_radius > 0
    R = jnp.where(has_wheels, wheel_radius, 1.0)
    wr = jnp.abs(v + 0.5 * w * track) / R
    wl = jnp.abs(v - 0.5 * w * track) / R
    wheel = jnp.where(has_wheels, jnp.maximum(wr, wl), 0.0)

    def ratio(limit, value):
        return jnp.where(value > 0, limit / jnp.where(value > 0, value, 1.0), jnp.inf)

    c = jnp.minimum(1.0, jnp.minimum(jnp.minimum(ratio(max_speed, jnp.abs(v)),
                                                 ratio(max_turn_rate, jnp.abs(w))),
                                     ratio(max_wheel_speed, wheel)))
    return c * v, c * w


@dataclasses.dataclass(frozen=True)
class KinematicLookahead:
    """Velocity commands from zdot = -k_f f and a PI velocity loop. See the module docstring.

    k_f [1/s per m^2 of f]: gain of the gradient flow (7); k_v, k_w [1/s]: proportional gains
    of the speed and turn-rate loops; k_i [1/s^2]: their integral gain; b: set-point weight
    of the proportional term; integral_limit [m, rad]:
    anti-windup bound on the integrals; m_model [kg], J_model [kg m^2], L [m]: (N,) the
    controller's model; max_speed [m/s], max_turn_rate [rad/s], max_wheel_speed [rad/s]:
    (N,) command limits (inf: none); wheel_radius, track [m]: (N,) wheel geometry for the
    wheel-speed limit (0: none).
    """

    k_f: Array
    k_v: Array
    k_w: Array
    k_i: Array
    b: Array
    integral_limit: Array
    m_model: Array
    J_model: Array
    L: Array
    max_speed: Array
    max_turn_rate: Array
    max_wheel_speed: Array
    wheel_radius: Array
    track: Array

    def init(self, meas: Measurement, signals: Signals) -> Array:
        """State: (N, 2) integrals of the speed and turn-rate errors [m, rad], zero."""
        return jnp.zeros_like(meas.z)

    def commands(self, meas: Measurement, signals: Signals) -> tuple[Array, Array]:
        """(v_ref (N,), w_ref (N,)) after the limits."""
        zdot_ref = -self.k_f * signals.f
        v_ref, w_ref = jax.vmap(velocity_command)(zdot_ref, meas.theta, self.L)
        return limit_velocity(v_ref, w_ref, self.max_speed, self.max_turn_rate,
                              self.wheel_radius, self.track, self.max_wheel_speed)

    def step(self, t, state: Array, meas: Measurement, signals: Signals):
        """(F, tau) of the PI velocity loop; aux: v_ref, w_ref (N,), velocity_error (N, 2).

        See :meth:`phalanx.controllers.base.Controller.step`.
        """
        v_ref, w_ref = self.commands(meas, signals)
        err = jnp.stack([v_ref - meas.v, w_ref - meas.omega], axis=1)  # (N, 2)
        kp = jnp.stack([jnp.broadcast_to(self.k_v, v_ref.shape),
                        jnp.broadcast_to(self.k_w, v_ref.shape)], axis=1)
        ref = jnp.stack([v_ref, w_ref], axis=1)
        meas_vel = jnp.stack([meas.v, meas.omega], axis=1)
        acc = kp * (self.b * ref - meas_vel) + self.k_i * state
        u = jnp.stack([self.m_model * acc[:, 0], self.J_model * acc[:, 1]], axis=1)
        winding = (jnp.abs(state) >= self.integral_limit) & (state * err > 0)
        dstate = jnp.where(winding, 0.0, err)
        return u, dstate, {"v_ref": v_ref, "w_ref": w_ref, "velocity_error": err}


jax.tree_util.register_dataclass(
    KinematicLookahead,
    data_fields=["k_f", "k_v", "k_w", "k_i", "b", "integral_limit", "m_model", "J_model", "L",
                 "max_speed", "max_turn_rate", "max_wheel_speed", "wheel_radius", "track"],
    meta_fields=[],
)
