"""Unicycle robots: parameters, kinematics (8) and dynamics (9), presets.

The plant state of one robot is ``s = (x, y, theta, v, omega)``:

- ``x, y``  [m]      position of the wheel-axle centre ``r``,
- ``theta`` [rad]    heading,
- ``v``     [m/s]    forward speed,
- ``omega`` [rad/s]  turn rate.

The input is ``u = (F, tau)``: force [N] along the heading and torque [N m]
about the vertical axis. Everything here is written for one robot; swarms are
handled with :func:`jax.vmap`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

STATE_NAMES = ("x", "y", "theta", "v", "omega")
INPUT_NAMES = ("F", "tau")


class RobotParams(NamedTuple):
    """Physical parameters of a swarm, one entry per robot.

    m: (N,) mass [kg], eq. (9).
    J: (N,) moment of inertia about the vertical axis [kg m^2], eq. (9).
    L: (N,) look-ahead distance of the holonomic point [m], eq. (10).
    """

    m: Array
    J: Array
    L: Array


def unicycle_dynamics(s: Array, u: Array, m: Array, J: Array) -> Array:
    """Time derivative of one robot's state, eqs (8)-(9).

    s: (5,) state ``(x, y, theta, v, omega)``; u: (2,) input ``(F, tau)``;
    m [kg], J [kg m^2] scalars. Returns ds/dt, shape (5,).
    """
    _, _, theta, v, omega = s
    return jnp.stack(
        [v * jnp.cos(theta), v * jnp.sin(theta), omega, u[0] / m, u[1] / J]
    )


def wrap_angle(theta: Array) -> Array:
    """Wrap an angle to (-pi, pi] [rad]."""
    return jnp.pi - jnp.mod(jnp.pi - theta, 2.0 * jnp.pi)


# --- Presets -----------------------------------------------------------------

class RobotPreset(NamedTuple):
    """Public specifications of a differential-drive robot.

    Wheel speed and torque limits bound the inputs (see :mod:`phalanx.actuators`).
    ``source`` says where each figure comes from.
    """

    name: str
    m: float  # [kg]
    J: float  # [kg m^2]
    L: float  # [m] look-ahead distance used with this robot
    wheel_radius: float | None  # [m]
    track: float | None  # [m] distance between the wheels
    max_speed: float | None  # [m/s]
    max_turn_rate: float | None  # [rad/s]
    max_wheel_speed: float | None  # [rad/s]
    max_wheel_torque: float | None  # [N m]
    source: str


PRESETS: dict[str, RobotPreset] = {
    "paper": RobotPreset(
        "paper", 0.2, 1.0, 0.1, None, None, None, None, None, None,
        "Ranjbarsahraei et al. 2011, Sect. 5.1: m = 0.2 kg, J = 1 kg m^2; L = 0.1 m chosen here "
        "(the paper gives no L).",
    ),
    "turtlebot3_burger": RobotPreset(
        "turtlebot3_burger", 1.0, 2.0e-3, 0.05, 0.033, 0.160, 0.22, 2.84, 0.22 / 0.033, 1.5,
        "ROBOTIS TurtleBot3 Burger specification (1 kg, 0.22 m/s, 2.84 rad/s, wheel radius "
        "33 mm, track 160 mm); Izz from the URDF base link; XL430-W250 stall torque 1.5 N m.",
    ),
    "turtlebot3_waffle_pi": RobotPreset(
        "turtlebot3_waffle_pi", 1.8, 1.46e-2, 0.08, 0.033, 0.287, 0.26, 1.82, 0.26 / 0.033, 1.5,
        "ROBOTIS TurtleBot3 Waffle Pi specification (1.8 kg, 0.26 m/s, 1.82 rad/s, wheel "
        "radius 33 mm, track 287 mm); Izz from the URDF base link; XL430-W250 stall torque.",
    ),
    "epuck": RobotPreset(
        "epuck", 0.15, 0.5 * 0.15 * 0.035**2, 0.03, 0.0205, 0.053, 0.13, 0.13 / 0.0265,
        0.13 / 0.0205, 0.01,
        "GCtronic e-puck: 0.15 kg, about 0.13 m/s, wheel radius 20.5 mm, track 53 mm; Izz "
        "estimated as a uniform disc of radius 35 mm; torque limit estimated.",
    ),
    "gritsbot": RobotPreset(
        "gritsbot", 0.07, 0.5 * 0.07 * 0.05**2, 0.03, 0.016, 0.105, 0.2, 0.2 / 0.0525, 12.5, 0.01,
        "Robotarium GRITSbot X: wheel radius 16 mm, track 105 mm, 0.2 m/s, wheel 12.5 rad/s; "
        "mass and Izz not published, estimated (70 g, uniform disc of radius 50 mm).",
    ),
}
