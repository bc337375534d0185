"""The classical fourth-order Runge-Kutta step, over pytree states.

``field(t, y) -> (dy, out)``: a rate with the pytree structure of y and any side output
(the first stage's is returned). All sums are written out, so they are the same
operations in every layout (single run, vmap, lanes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def tree_axpy(a, x, y):
    """y + a x, leaf by leaf."""
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(field, t, y, h):
    """One RK4 step of size h from (t, y). Returns (y_next, the first stage's output)."""
    k1, out = field(t, y)
    return rk4_from_k1(field, t, y, h, k1), out


def rk4_from_k1(field, t, y, h, k1):
    """The RK4 step whose first stage ``k1 = field(t, y)[0]`` is already known."""
    k2, _ = field(t + 0.5 * h, tree_axpy(0.5 * h, k1, y))
    k3, _ = field(t + 0.5 * h, tree_axpy(0.5 * h, k2, y))
    k4, _ = field(t + h, tree_axpy(h, k3, y))
    incr = jax.tree.map(lambda a, b, c, d: (a + 2.0 * b + 2.0 * c + d) / 6.0, k1, k2, k3, k4)
    return tree_axpy(h, incr, y)


def rk4_from_k1_looped(field, t, y, h, k1):
    """:func:`rk4_from_k1` with stages 2-4 as a loop of three trips over one copy of the
    field: stage i+1 starts from y + c_i h k_i (c = 1/2, 1/2, 1) and adds its rate with
    weight w_i (2, 2, 1) to the sum k1 + 2 k2 + 2 k3 + k4."""
    def trip(i, carry):
        k, total = carry
        c = jnp.where(i == 2, 1.0, 0.5).astype(h.dtype)
        w = jnp.where(i == 2, 1.0, 2.0).astype(h.dtype)
        k_next, _ = field(t + c * h, tree_axpy(c * h, k, y))
        return k_next, tree_axpy(w, k_next, total)

    _, total = jax.lax.fori_loop(0, 3, trip, (k1, k1))
    return tree_axpy(h / 6.0, total, y)
