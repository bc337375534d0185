"""Obstacles as terms of the formation potential: the obstacle part of the paper's (3).

A formation potential F(z) gains, for every obstacle k with weight w_k > 0 and influence
distance rho0_k [m], the repulsive term

    P = sum_i sum_k w_k max(0, rho0_k - c_ik)^2,      c_ik = d(z_i, O_k) - rho_i - L_i,

with d the distance of look-ahead point z_i to the obstacle's set (a disc or a convex
polygon) and rho_i + L_i the reach of the body about z_i (:mod:`phalanx.model.safety`).
P is zero while every robot is farther than rho0 from every obstacle, and C^1: its gradient
is continuous, its rate jumps where a robot enters an influence zone. The gradient f and
its rate f' of the sum come from ``jax.grad`` and ``jax.jvp`` of P added to the formation's
own. A repulsive potential term alone does not guarantee safety (a robot pushed by the
formation can still be driven into an obstacle); the ``[safety]`` filter does.

Shapes: z (N, 2) [m]; circles (K, 3) rows (cx, cy, R) [m]; polygons (P, M, 2)
counter-clockwise vertices [m]; weights and influences per obstacle, discs first.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import Array

from phalanx.model.safety import polygon_nearest


@dataclasses.dataclass(frozen=True)
class WithObstacles:
    """A formation plus the repulsive obstacle terms of the module docstring (a pytree).

    base: the formation; reach: (N,) rho_i + L_i [m]; circles (K, 3), polygons (P, M, 2);
    weights (K + P,), influence (K + P,) [m].
    """

    base: object
    reach: Array
    circles: Array
    polygons: Array
    weights: Array
    influence: Array

    @property
    def n(self) -> int:
        return self.base.n

    def obstacle_potential(self, z: Array) -> Array:
        """P(z), the obstacle terms alone."""
        cols = []
        if self.circles.shape[0]:
            c, r = self.circles[:, :2], self.circles[:, 2]
            d = jnp.sqrt(jnp.sum((z[:, None, :] - c[None]) ** 2, -1) + 1e-300) - r[None]
            cols.append(d)
        if self.polygons.shape[0]:
            d = jax.vmap(lambda zi: jax.vmap(lambda v: polygon_nearest(zi, v)[0])(
                self.polygons))(z)
            cols.append(d)
        d = jnp.concatenate(cols, 1) - self.reach[:, None]
        return jnp.sum(self.weights * jnp.maximum(0.0, self.influence - d) ** 2)

    def potential(self, z: Array) -> Array:
        return self.base.potential(z) + self.obstacle_potential(z)

    def gradient(self, z: Array) -> Array:
        return self.base.gradient(z) + jax.grad(self.obstacle_potential)(z)

    def gradient_rate(self, z: Array, zdot: Array) -> tuple[Array, Array]:
        f, fdot = self.base.gradient_rate(z, zdot)
        g, gdot = jax.jvp(jax.grad(self.obstacle_potential), (z,), (zdot,))
        return f + g, fdot + gdot

    def shape_pairs(self):
        return self.base.shape_pairs()

    @property
    def target_distance(self):
        """The base formation's target distances (N, N) [m]."""
        return self.base.target_distance


jax.tree_util.register_dataclass(
    WithObstacles, data_fields=["base", "reach", "circles", "polygons", "weights", "influence"],
    meta_fields=[],
)
