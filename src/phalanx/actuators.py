"""Input nonlinearity: saturation and dead-zone on F and tau, or on wheel torques.

Applied to the controller's command before it reaches the plant. Per channel
``c`` with dead-zone ``b`` and limit ``U``:

    deadzone(c) = sign(c) max(|c| - b, 0),   then   clip(., -U, U).

With wheel geometry (radius R, track W) the command is mapped to right and left
wheel torques, ``tau_R = (F R + 2 tau R / W) / 2``, ``tau_L = (F R - 2 tau R / W) / 2``,
saturated there and mapped back: ``F = (tau_R + tau_L) / R``,
``tau = (tau_R - tau_L) W / (2 R)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array


class Actuators(NamedTuple):
    """Actuator model, (N,) per robot; inf limits and zero dead-zones mean ideal actuators.

    force_limit [N], torque_limit [N m], force_deadzone [N], torque_deadzone [N m];
    wheel_radius [m] and track [m] (0: no wheel mapping), wheel_torque_limit [N m].
    """

    force_limit: Array
    torque_limit: Array
    force_deadzone: Array
    torque_deadzone: Array
    wheel_radius: Array
    track: Array
    wheel_torque_limit: Array


def ideal_actuators(n: int, dtype=jnp.float64) -> Actuators:
    inf = jnp.full((n,), jnp.inf, dtype)
    zero = jnp.zeros((n,), dtype)
    return Actuators(inf, inf, zero, zero, zero, zero, inf)


def deadzone(c: Array, b: Array) -> Array:
    return jnp.sign(c) * jnp.maximum(jnp.abs(c) - b, 0.0)


def apply_actuators(u: Array, a: Actuators) -> Array:
    """Command u (N, 2) -> input reaching the plant (N, 2)."""
    F = jnp.clip(deadzone(u[:, 0], a.force_deadzone), -a.force_limit, a.force_limit)
    tau = jnp.clip(deadzone(u[:, 1], a.torque_deadzone), -a.torque_limit, a.torque_limit)
    has_wheels = a.wheel_radius > 0
    R = jnp.where(has_wheels, a.wheel_radius, 1.0)
    W = jnp.where(has_wheels, a.track, 1.0)
    tr = 0.5 * (F * R + 2.0 * tau * R / W)
    tl = 0.5 * (F * R - 2.0 * tau * R / W)
    tr = jnp.clip(tr, -a.wheel_torque_limit, a.wheel_torque_limit)
    tl = jnp.clip(tl, -a.wheel_torque_limit, a.wheel_torque_limit)
    Fw = (tr + tl) / R
    tauw = (tr - tl) * W / (2.0 * R)
    return jnp.stack([jnp.where(has_wheels, Fw, F), jnp.where(has_wheels, tauw, tau)], axis=1)
