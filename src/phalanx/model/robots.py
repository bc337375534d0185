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

    Wheel speed and torque limits bound the inputs (see :mod:`phalanx.model.actuators`).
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
    radius: float = 0.05  # [m] body radius about the wheel-axle centre (a disc that covers it)


# Sources (checked for this table):
#   [TB3]   ROBOTIS e-Manual, TurtleBot3 "Specifications" (max translational / rotational
#           velocity, weight incl. SBC, battery and sensors): Burger 0.22 m/s, 2.84 rad/s, 1 kg;
#           Waffle Pi 0.26 m/s, 1.82 rad/s, 1.8 kg.
#   [URDF]  ROBOTIS-GIT/turtlebot3, turtlebot3_description/urdf/turtlebot3_{burger,waffle_pi}.urdf:
#           wheel joints at y = +-0.080 m (Burger) and +-0.144 m (Waffle Pi), wheel cylinders of
#           radius 0.033 m and mass 2.85e-2 kg; base_link Izz 2.0064271e-3 kg m^2 (Burger, base
#           mass 0.826 kg) and 1.4612727e-2 kg m^2 (Waffle Pi, base mass 1.373 kg).
#   [DXL]   ROBOTIS e-Manual, DYNAMIXEL XL430-W250 (Burger's wheels): stall torque 1.4 N m,
#           no-load speed 57 rev/min at 11.1 V; XM430-W210 (Waffle Pi's wheels): 2.7 N m,
#           70 rev/min at 11.1 V (the robots run on an 11.1 V Li-Po). ROBOTIS notes that stall
#           torque is the maximum instantaneous torque; sustained motion wants <= 1/5 of it.
#   [RBT]   robotarium/robotarium_python_simulator, rps/robotarium_abc.py: wheel_radius
#           0.016 m, base_length 0.105 m, max_linear_velocity 0.2 m/s, max_wheel_velocity
#           = 0.2 / 0.016 = 12.5 rad/s, robot_diameter 0.11 m, time_step 0.033 s.
#   [EPK]   GCtronic e-puck documentation: 70 mm diameter, wheel diameter 41 mm, axle 53 mm,
#           stepper motors of 1000 steps/rev at up to 1000 steps/s (1 rev/s = 2 pi rad/s,
#           0.129 m/s), about 150 g.
#   [NAV2]  ROBOTIS-GIT/turtlebot3, turtlebot3_navigation2/param/{burger,waffle_pi}.yaml:
#           robot_radius 0.105 m (Burger) and 0.220 m (Waffle Pi), the footprint Nav2 plans for.
# J of a preset is the base link's Izz plus the two wheels as point masses at +-track/2
# (2 m_w (W/2)^2); where no inertia is published it is a uniform disc of the body's radius.
# Figures marked "estimated" are not published: replace them with measured values.


def _wheels_izz(track: float, wheel_mass: float = 2.8498940e-2) -> float:
    """Izz contribution [kg m^2] of two wheels of mass wheel_mass as point masses at +-track/2."""
    return 2.0 * wheel_mass * (0.5 * track) ** 2


PRESETS: dict[str, RobotPreset] = {
    "paper": RobotPreset(
        "paper", 0.2, 1.0, 0.1, None, None, None, None, None, None,
        "Ranjbarsahraei et al. 2011, Sect. 5.1: m = 0.2 kg, J = 1 kg m^2; L = 0.1 m chosen here "
        "(the paper gives no L). No actuator limits (the paper has none). Body radius 0.05 m "
        "chosen here (the paper's robots are points).",
        radius=0.05,
    ),
    "turtlebot3_burger": RobotPreset(
        "turtlebot3_burger", 1.0, 2.0064271e-3 + _wheels_izz(0.160), 0.05, 0.033, 0.160,
        0.22, 2.84, 0.22 / 0.033, 1.4,
        "[TB3] 1 kg, 0.22 m/s, 2.84 rad/s; [URDF] wheel radius 0.033 m, track 0.160 m, "
        "Izz = base link 2.006e-3 + wheels 3.6e-4 kg m^2; wheel speed limit 0.22/0.033 = "
        "6.67 rad/s (the spec speed; [DXL] no-load 57 rev/min = 5.97 rad/s at 11.1 V); "
        "[DXL] XL430-W250 stall torque 1.4 N m at 11.1 V. L = 0.05 m chosen here. "
        "[NAV2] body radius 0.105 m.",
        radius=0.105,
    ),
    "turtlebot3_waffle_pi": RobotPreset(
        "turtlebot3_waffle_pi", 1.8, 1.4612727e-2 + _wheels_izz(0.288), 0.08, 0.033, 0.288,
        0.26, 1.82, 0.26 / 0.033, 2.7,
        "[TB3] 1.8 kg, 0.26 m/s, 1.82 rad/s; [URDF] wheel radius 0.033 m, track 0.288 m "
        "(wheels at +-0.144 m; the spec sheet rounds to 287 mm), Izz = base link 1.461e-2 + "
        "wheels 1.2e-3 kg m^2; wheel speed limit 0.26/0.033 = 7.88 rad/s ([DXL] no-load "
        "70 rev/min = 7.33 rad/s at 11.1 V); [DXL] XM430-W210 stall torque 2.7 N m at 11.1 V. "
        "L = 0.08 m chosen here. [NAV2] body radius 0.22 m.",
        radius=0.22,
    ),
    "epuck": RobotPreset(
        "epuck", 0.15, 0.5 * 0.15 * 0.035**2, 0.03, 0.0205, 0.053,
        2.0 * 3.141592653589793 * 0.0205, 2.0 * 2.0 * 3.141592653589793 * 0.0205 / 0.053,
        2.0 * 3.141592653589793, 0.01,
        "[EPK] 0.15 kg, wheel radius 20.5 mm, axle 53 mm, wheel speed 2 pi rad/s (1000 steps/s "
        "of a 1000 steps/rev stepper): 0.129 m/s, 4.86 rad/s in place; Izz estimated (uniform "
        "disc of radius 35 mm); wheel torque limit 0.01 N m estimated (not published). "
        "L = 0.03 m chosen here. [EPK] body radius 35 mm.",
        radius=0.035,
    ),
    "gritsbot": RobotPreset(
        "gritsbot", 0.07, 0.5 * 0.07 * 0.055**2, 0.03, 0.016, 0.105,
        0.2, 2.0 * 0.2 / 0.105, 12.5, 0.01,
        "[RBT] Robotarium GRITSbot X: wheel radius 16 mm, track 105 mm, 0.2 m/s, wheel "
        "12.5 rad/s (3.81 rad/s in place); the Robotarium steps its robots at 0.033 s (30 Hz). "
        "Mass (70 g), Izz (uniform disc of the 110 mm diameter) and wheel torque limit "
        "(0.01 N m) estimated: not published. L = 0.03 m chosen here. [RBT] body radius "
        "55 mm (robot_diameter 0.11 m).",
        radius=0.055,
    ),
}
