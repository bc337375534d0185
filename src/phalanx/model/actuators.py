"""Input nonlinearity: saturation and dead-zone on F and tau, or on wheel torques.

Applied to the controller's command before it reaches the plant. Per channel
``c`` with dead-zone ``b`` and limit ``U``:

    deadzone(c) = sign(c) max(|c| - b, 0),   then   clip(., -U, U).

With wheel geometry (radius R, track W) the command is mapped to right and left
wheel torques (each wheel pushes with tau_w / R at +-W/2 from the axle centre):

    tau_R = (F R + 2 tau R / W) / 2,     tau_L = (F R - 2 tau R / W) / 2,

saturated there (each motor on its own, as a motor driver's current limit does) and
mapped back:

    F = (tau_R + tau_L) / R,     tau = (tau_R - tau_L) W / (2 R).

Wheel speeds follow from the body velocities, ``w_R = (v + omega W / 2) / R`` and
``w_L = (v - omega W / 2) / R``. With a wheel speed limit ``w_max`` (the no-load speed
of a voltage-limited DC motor) the torque a wheel can deliver at speed ``w`` lies in the
motor's speed-torque envelope

    -tau_s c(1 + w / w_max)  <=  tau_w  <=  tau_s c(1 - w / w_max),   c(x) = clip(x, -1, 1),

with ``tau_s`` the stall torque (``wheel_torque_limit``, also the drive's current limit):
no torque is left to speed a wheel up at ``w = w_max``, so the wheel speeds stay within
+-w_max; braking is always available, and never more than tau_s. The envelope is a
property of the motor at its present speed: the simulator evaluates it along the plant's
integration, at every RK4 stage, in both loops (in the ``sampled`` loop the controller's
held command is the demand, the envelope acts on it at the plant's current state). Held
over a control period it would be unsound for robots whose wheels reach w_max within a
period (a TurtleBot3 Burger at stall torque does in about 3 ms). The envelope needs the
plant state: it is applied when ``apply_actuators`` is given ``plant`` (N, 5); without
it only the constant torque limits act.

The envelope bounds each wheel's own torque, but the body couples the wheels: with
(8)-(9) a wheel accelerates at

    w_R' = [tau_R (1/m + W^2/(4J)) + tau_L (1/m - W^2/(4J))] / R^2

(and symmetrically), so braking one wheel can push the other beyond w_max when
W^2 > 4 J / m (a Burger: W^2 m / (4 J) = 2.7). A speed-limited servo holds its speed
regardless; :func:`hold_wheel_speeds` models that: after every RK4 sub-step of the
``sampled`` loop each wheel speed is clipped to +-w_max and (v, omega) mapped back,

    w_R,L <- clip(w_R,L, -w_max, w_max),   v = R (w_R + w_L) / 2,   omega = R (w_R - w_L) / W,

the Euclidean projection of the wheel speeds onto the box |w_R|, |w_L| <= w_max (each
motor on its own, as the torque saturation is).

On the envelope's slope the wheel torque falls with the wheel speed, tau_w = tau_s (1 -+
w / w_max), so there the wheel speeds obey w' = -(tau_s / w_max) M w + ..., with M the
matrix of the coupling above, whose eigenvalues are 2 / (m R^2) (both wheels alike) and
W^2 / (2 J R^2) (turning): a stiff mode of rate

    lambda = (tau_s / w_max) max(2 / (m R^2), W^2 / (2 J R^2))      [1/s]

(a Burger: 1041 1/s; a Waffle Pi 826; an e-puck 58; a GRITSbot 163). Explicit RK4 is
stable on it only for steps h lambda < 2.78, so the plant's RK4 step must be at most
``RK4_ENVELOPE_STEP / lambda`` (:func:`envelope_step`; the scenario raises
``simulation.substeps`` to it): at 10 ms a Burger's wheels on the envelope oscillate and
the speed hold clips them to the wrong corner (a turning robot told to reverse ends
spinning instead), so a run's results were the integrator's, not the robot's.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array

from phalanx.arrays import const


class Actuators(NamedTuple):
    """Actuator model, (N,) per robot; inf limits and zero dead-zones mean ideal actuators.

    force_limit [N], torque_limit [N m], force_deadzone [N], torque_deadzone [N m];
    wheel_radius [m] and track [m] (0: no wheel mapping), wheel_torque_limit [N m]
    (the stall torque tau_s of each wheel's motor); max_wheel_speed [rad/s] (the no-load
    speed w_max of the speed-torque envelope; None or inf: no envelope).
    """

    force_limit: Array
    torque_limit: Array
    force_deadzone: Array
    torque_deadzone: Array
    wheel_radius: Array
    track: Array
    wheel_torque_limit: Array
    max_wheel_speed: Array | None = None


def ideal_actuators(n: int, dtype=jnp.float64) -> Actuators:
    """Actuators that pass the command through unchanged, for n robots."""
    inf = jnp.full((n,), jnp.inf, dtype)
    zero = jnp.zeros((n,), dtype)
    return Actuators(inf, inf, zero, zero, zero, zero, inf, None)


def preset_actuators(preset, n: int, dtype=jnp.float64) -> Actuators:
    """The wheel actuators of a robot preset for n robots, as ``[actuators] wheels = true``
    makes them: wheel radius and track, the stall torque, the wheel speed limit (the
    envelope); no limits on F, tau, no dead-zones.

    Parameters
    ----------
    preset : RobotPreset
        :data:`phalanx.model.robots.PRESETS` entry; one without wheel geometry gives
        ideal actuators.
    n : int
        Number of robots N.
    dtype : dtype
        Float type of the arrays.

    Returns
    -------
    Actuators
        (N,) fields; ``max_wheel_speed`` None where the preset has no wheel speed limit.
    """
    wheels = bool(preset.wheel_radius and preset.track)

    def full(x):
        return const(np.full((n,), x, dtype=np.dtype(dtype)))

    inf, zero = full(np.inf), full(0.0)
    return Actuators(
        inf, inf, zero, zero,
        full(preset.wheel_radius if wheels else 0.0), full(preset.track if wheels else 0.0),
        full(preset.max_wheel_torque if (wheels and preset.max_wheel_torque) else np.inf),
        full(preset.max_wheel_speed) if (wheels and preset.max_wheel_speed) else None,
    )


def deadzone(c: Array, b: Array) -> Array:
    """sign(c) max(|c| - b, 0)."""
    return jnp.sign(c) * jnp.maximum(jnp.abs(c) - b, 0.0)


def wheel_torques(u: Array, R: Array, W: Array) -> Array:
    """(F, tau) (..., 2) -> (tau_R, tau_L) (..., 2) [N m] for wheel radius R [m], track W [m]."""
    F, tau = u[..., 0], u[..., 1]
    return jnp.stack([0.5 * (F * R + 2.0 * tau * R / W), 0.5 * (F * R - 2.0 * tau * R / W)], -1)


def body_input(tw: Array, R: Array, W: Array) -> Array:
    """(tau_R, tau_L) (..., 2) -> (F, tau) (..., 2), the inverse of :func:`wheel_torques`."""
    tr, tl = tw[..., 0], tw[..., 1]
    return jnp.stack([(tr + tl) / R, (tr - tl) * W / (2.0 * R)], -1)


def wheel_speeds(v: Array, omega: Array, R: Array, W: Array) -> Array:
    """(w_R, w_L) (..., 2) [rad/s] from forward speed v [m/s] and turn rate omega [rad/s]."""
    return jnp.stack([(v + 0.5 * omega * W) / R, (v - 0.5 * omega * W) / R], -1)


def motor_torque_bounds(w: Array, tau_s: Array, w_max: Array) -> tuple[Array, Array]:
    """(lower, upper) torque [N m] a DC motor delivers at wheel speed w (speed-torque envelope).

    upper = tau_s clip(1 - w / w_max, -1, 1), lower = -tau_s clip(1 + w / w_max, -1, 1); with
    w_max = inf both are -+tau_s (a plain torque limit); with tau_s = inf, -+inf.
    """
    ratio = jnp.where(jnp.isfinite(w_max), w / jnp.where(jnp.isfinite(w_max), w_max, 1.0), 0.0)
    finite = jnp.isfinite(tau_s)  # an envelope needs a finite stall torque
    ts = jnp.where(finite, tau_s, 1.0)
    # the drive's current limit caps |tau| <= tau_s also when back-EMF brakes an over-speed wheel
    upper = jnp.where(finite, ts * jnp.clip(1.0 - ratio, -1.0, 1.0), jnp.inf)
    lower = jnp.where(finite, -ts * jnp.clip(1.0 + ratio, -1.0, 1.0), -jnp.inf)
    return lower, upper


def apply_actuators(u: Array, a: Actuators, plant: Array | None = None) -> Array:
    """Command u (N, 2) -> input reaching the plant (N, 2).

    plant: (N, 5) states ``(x, y, theta, v, omega)``; when given (and ``a.max_wheel_speed``
    is set) the wheel torques are held in the motors' speed-torque envelope.
    """
    F = jnp.clip(deadzone(u[:, 0], a.force_deadzone), -a.force_limit, a.force_limit)
    tau = jnp.clip(deadzone(u[:, 1], a.torque_deadzone), -a.torque_limit, a.torque_limit)
    has_wheels = a.wheel_radius > 0
    R = jnp.where(has_wheels, a.wheel_radius, 1.0)
    W = jnp.where(has_wheels, a.track, 1.0)
    tw = wheel_torques(jnp.stack([F, tau], -1), R, W)  # (N, 2)
    tau_s = a.wheel_torque_limit[:, None]
    if plant is not None and a.max_wheel_speed is not None:
        w = wheel_speeds(plant[:, 3], plant[:, 4], R, W)
        lo, hi = motor_torque_bounds(w, tau_s, a.max_wheel_speed[:, None])
    else:
        lo, hi = -tau_s, tau_s
    tw = jnp.clip(tw, lo, hi)
    uw = body_input(tw, R, W)
    return jnp.where(has_wheels[:, None], uw, jnp.stack([F, tau], axis=1))


def hold_wheel_speeds(plant: Array, a: Actuators) -> Array:
    """plant (N, 5) with (v, omega) projected so that |w_R|, |w_L| <= max_wheel_speed.

    Each wheel speed is clipped to +-w_max and the body velocities mapped back (see the
    module docstring); robots without wheels, without a finite w_max or within it keep
    their state exactly. ``a.max_wheel_speed`` None: plant unchanged.
    """
    if a.max_wheel_speed is None:
        return plant
    has_wheels = a.wheel_radius > 0
    R = jnp.where(has_wheels, a.wheel_radius, 1.0)
    W = jnp.where(has_wheels, a.track, 1.0)
    limited = has_wheels & jnp.isfinite(a.max_wheel_speed)
    w_max = jnp.where(limited, a.max_wheel_speed, 1.0)[:, None]
    w = wheel_speeds(plant[:, 3], plant[:, 4], R, W)  # (N, 2)
    wc = jnp.clip(w, -w_max, w_max)
    vel = jnp.stack([0.5 * R * (wc[:, 0] + wc[:, 1]), R * (wc[:, 0] - wc[:, 1]) / W], axis=1)
    over = limited & jnp.any(jnp.abs(w) > w_max, axis=1)
    return plant.at[:, 3:].set(jnp.where(over[:, None], vel, plant[:, 3:]))


#: h lambda of the plant's RK4 step on the motor envelope's fastest mode (RK4 is stable
#: on the negative real axis up to 2.785)
RK4_ENVELOPE_STEP = 2.5


def envelope_rate(m, J, wheel_radius, track, tau_s, w_max) -> np.ndarray:
    """lambda [1/s] of the module docstring per robot: the rate of the wheel speeds on the
    motor envelope's slope; 0 where a robot has no wheels, no stall torque or no speed
    limit (inputs (N,) or scalars: m [kg], J [kg m^2], wheel radius and track [m], stall
    torque [N m], no-load speed [rad/s])."""
    m, J, R, W, ts, wm = np.broadcast_arrays(*(np.asarray(x, float) for x in (
        m, J, wheel_radius, track, tau_s, w_max)))
    ok = (R > 0) & (W > 0) & np.isfinite(ts) & np.isfinite(wm) & (wm > 0)
    R1, W1, wm1 = np.where(ok, R, 1.0), np.where(ok, W, 1.0), np.where(ok, wm, 1.0)
    lam = np.where(ok, ts, 0.0) / wm1 * np.maximum(2.0 / (m * R1**2), W1**2 / (2.0 * J * R1**2))
    return np.where(ok, lam, 0.0)


def envelope_step(m, J, wheel_radius, track, tau_s, w_max) -> float:
    """The longest RK4 step [s] of the plant that resolves every robot's motor envelope
    (inf when none has one)."""
    lam = float(np.max(envelope_rate(m, J, wheel_radius, track, tau_s, w_max), initial=0.0))
    return np.inf if lam == 0 else RK4_ENVELOPE_STEP / lam
