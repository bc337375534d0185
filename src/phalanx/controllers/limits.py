"""What a controller knows of the actuator limits it is designed for: a bounded formation
gradient, the saturation error of its own command, and the anti-windup of the integral (24).

A controller never sees the plant; these functions read only the controller's own settings
(a copy of the limits of the robot it is designed for, an
:class:`~phalanx.model.actuators.Actuators`) and what the robot measures.

**Bounded gradient.** With a gradient limit f_max [m^3] the formation gradient f (5) and its
rate f' (26) of every robot are replaced by

    f_b  = sigma(|f|) f / |f|,        sigma(r) = f_max tanh(r / f_max),
    f_b' = q f' + (sigma'(|f|) - q) (fh . f') fh,   q = sigma(|f|) / |f|,  fh = f / |f|,

(f_b' is the Jacobian of the saturation times f': d f_b / d f = q I + (sigma' - q) fh fh^T,
sigma'(r) = 1 - tanh^2(r / f_max)). |f_b| < f_max, f_b = f + O(|f|^3 / f_max^2) near the
formation (the same linearisation at the target) and f_b -> f as f_max -> inf. A gradient
flow z' = -f_b moves no point faster than f_max [m/s per unit gain]: chosen at the robot's
speed, the demands of (28), (31) and the baselines stay within what the wheels can do.

**Saturation error.** The controller's model of its input saturation is the motors' own
(:func:`phalanx.model.actuators.apply_actuators`) evaluated at the measured speeds:
``sat(u) = apply_actuators(u, limits, (., ., theta, v, omega))``, and Delta u = sat(u) - u
(N, 2) [N, N m]. Its effect on the look-ahead point's acceleration, in the controller's
model of (22), is Delta a = G_hat Delta u [m/s^2].

**Anti-windup of (24), back-calculation towards e = 0.** The integral I = int f dt of (24)
is integrated as

    I' = f + c_e,   c = -(k_aw / k2) Delta a,   Delta a = G_hat (sat(u) - u),
    c_e = -min(max(-c . e_hat, 0), k_aw |e|) e_hat,   e_hat = e / |e|,

(k_aw [1/s] the tracking rate, ``anti_windup_rate``). The demand of (28) / (31) depends on I
through -k2 e, so the plain back-calculation c moves I towards the value whose demand the
actuators can deliver: while nothing saturates it is (24) unchanged; under a lasting
saturation I settles where f = -c_e instead of growing. Only the part of c that shrinks |e|
is taken, and at most at the rate k_aw: c also answers saturations the position error did
not cause (a damping or adaptive term's transient demand, or a torque demand seen through
the large L / J column of G_hat), and taken whole it turns a short excess of acceleration
into a position error e of Delta a / k2 (metres, for a light robot's torque) that the
swarm then has to drive off. With the cap, a forward-Euler step of the controller state
(the sampled loop) moves e at most k_aw dt |e| towards 0, so with k_aw dt <= 1 never past
it. (Conditional integration, I' = 0 while saturated, is not enough here: e = z - z_ref + I
also holds the positions, and with the paper's start e(0) = z(0) the frozen integral keeps
the term -k2 e demanding what the wheels cannot give.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from phalanx.controllers.base import Signals
from phalanx.model.actuators import Actuators, apply_actuators
from phalanx.model.lookahead import input_matrix
from phalanx.model.sensing import Measurement


def bounded_gradient(signals: Signals, f_max: Array | None) -> Signals:
    """(f_b, f_b') of the module docstring, per robot; ``f_max`` None: signals unchanged.

    Parameters
    ----------
    signals : Signals
        f (N, 2) [m^3] and f' (N, 2) [m^3/s].
    f_max : Array, shape () or (N,), or None
        The gradient limit [m^3] (> 0; inf: off for that robot).

    Returns
    -------
    Signals
        f_b, f_b' (N, 2); exactly f, f' where f_max is inf.
    """
    if f_max is None:
        return signals
    f, fdot = signals
    f_max = jnp.broadcast_to(jnp.asarray(f_max, f.dtype), f.shape[:1])[:, None]  # (N, 1)
    on = jnp.isfinite(f_max)
    fm = jnp.where(on, f_max, 1.0)
    r2 = jnp.sum(f**2, axis=1, keepdims=True)
    tiny = r2 < 1e-24 * fm**2  # f ~ 0: f_b = f, f_b' = f' to round-off
    r = jnp.sqrt(jnp.where(tiny, 1.0, r2))
    th = jnp.tanh(r / fm)
    q = jnp.where(tiny, 1.0, fm * th / r)
    dsig = jnp.where(tiny, 1.0, 1.0 - th**2)
    fh = jnp.where(tiny, 0.0, f / r)
    fb = q * f
    fbdot = q * fdot + (dsig - q) * jnp.sum(fh * fdot, axis=1, keepdims=True) * fh
    return Signals(jnp.where(on, fb, f), jnp.where(on, fbdot, fdot))


def measured_plant(meas: Measurement) -> Array:
    """(N, 5) ``(0, 0, theta, v, omega)``: what the actuator model reads of the state."""
    zero = jnp.zeros_like(meas.theta)
    return jnp.stack([zero, zero, meas.theta, meas.v, meas.omega], axis=1)


def saturation_error(u: Array, limits: Actuators, meas: Measurement) -> Array:
    """Delta u = sat(u) - u (N, 2) [N, N m] of the controller's own model of its actuators.

    sat is :func:`phalanx.model.actuators.apply_actuators` with the controller's ``limits``
    at the measured heading and speeds (the speed-torque envelope where ``limits`` has a
    wheel speed limit).
    """
    return apply_actuators(u, limits, measured_plant(meas)) - u


def acceleration_error(du: Array, theta: Array, m: Array, J: Array, L: Array) -> Array:
    """Delta a = Gamma(theta; m, J, L) Delta u (N, 2) [m/s^2] of the model (13), per robot."""
    return jax.vmap(lambda th, d, mi, Ji, Li: input_matrix(th, mi, Ji, Li) @ d)(theta, du, m, J, L)


def integral_rate(f: Array, da: Array | None, k2: Array, rate: Array, e: Array) -> Array:
    """I' = f + c_e (N, 2), the back-calculated rate of (24); f when da is None.

    c = -(rate / k2) Delta a is the plain back-calculation; c_e is its component along -e,
    capped at ``rate |e|`` (module docstring): it never moves e away from 0 and never past
    it. da, e: (N, 2) [m/s^2, m].
    """
    if da is None:
        return f
    c = -(rate / k2) * da
    n2 = jnp.sum(e**2, axis=1, keepdims=True)
    some = n2 > 0.0
    n = jnp.where(some, jnp.sqrt(jnp.where(some, n2, 1.0)), 0.0)  # no NaN gradient at e = 0
    eh = e / jnp.where(some, n, 1.0)
    toward = jnp.clip(-jnp.sum(c * eh, axis=1, keepdims=True), 0.0, rate * n)
    return f - toward * eh
