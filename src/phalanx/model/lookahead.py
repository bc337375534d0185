"""The holonomic look-ahead point, eqs (10)-(19), with the corrections of the design notes.

For a robot at ``r = (x, y)`` with heading ``theta`` the point
``q = r + L (cos theta, sin theta)`` (10) is fully actuated:

    q'' = Gamma(theta) u + omega (-q'_y, q'_x)                       (12), simplified

with the corrected input matrix (13)

    Gamma = [[cos(theta)/m, -L sin(theta)/J],
             [sin(theta)/m, +L cos(theta)/J]],   det Gamma = L / (m J) != 0.

(The paper prints ``-L cos(theta)/J`` in the second row, which makes Gamma
singular at theta = pi/4 + k pi/2.) In the paper's notation (22)-(23)
``q'' = -H + G u`` with ``G = Gamma`` and ``H = G g = omega (q'_y, -q'_x)``;
H does not depend on m or J.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array


def lookahead_point(s: Array, L: Array) -> Array:
    """Position q of the look-ahead point, eq. (10). s: (5,) state, L [m]. Returns (2,) [m]."""
    x, y, theta = s[0], s[1], s[2]
    return jnp.stack([x + L * jnp.cos(theta), y + L * jnp.sin(theta)])


def lookahead_velocity(s: Array, L: Array) -> Array:
    """Velocity dq/dt of the look-ahead point, eq. (11). Returns (2,) [m/s]."""
    theta, v, omega = s[2], s[3], s[4]
    c, sn = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([v * c - L * omega * sn, v * sn + L * omega * c])


def input_matrix(theta: Array, m: Array, J: Array, L: Array) -> Array:
    """Gamma(theta) = G(theta), the corrected input matrix of eq. (13). Returns (2, 2)."""
    c, sn = jnp.cos(theta), jnp.sin(theta)
    return jnp.array([[c / m, -L * sn / J], [sn / m, L * c / J]])


def input_matrix_inverse(theta: Array, m: Array, J: Array, L: Array) -> Array:
    """M(theta) = Gamma^{-1}, eq. (15), in closed form. Returns (2, 2)."""
    c, sn = jnp.cos(theta), jnp.sin(theta)
    return jnp.array([[m * c, m * sn], [-J * sn / L, J * c / L]])


def drift(s: Array, L: Array) -> Array:
    """The input-free part of q'', eq. (12): omega (-q'_y, q'_x). Returns (2,) [m/s^2]."""
    qd = lookahead_velocity(s, L)
    return s[4] * jnp.stack([-qd[1], qd[0]])


def h_term(theta: Array, omega: Array, qdot: Array) -> Array:
    """H = G g of eq. (28) from measured heading, turn rate and look-ahead velocity.

    ``q'' = -H + G u``, so ``H = omega (q'_y, -q'_x)``. Returns (2,) [m/s^2].
    """
    del theta
    return omega * jnp.stack([qdot[1], -qdot[0]])


def body_from_lookahead(
    q: Array, qdot: Array, theta: Array, L: Array
) -> tuple[Array, Array, Array]:
    """Invert (10)-(11): robot centre r (2,), forward speed v and turn rate omega, eq. (18).

    Corrected: ``omega = (-q'_x sin(theta) + q'_y cos(theta)) / L``.
    """
    c, sn = jnp.cos(theta), jnp.sin(theta)
    r = q - L * jnp.stack([c, sn])
    v = qdot[0] * c + qdot[1] * sn
    omega = (-qdot[0] * sn + qdot[1] * c) / L
    return r, v, omega
