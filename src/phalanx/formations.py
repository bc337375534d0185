"""Formations: target shapes, artificial potentials (3), (4), (51), their gradient and its rate.

A formation potential is a scalar JAX function ``F(z)`` of the positions
``z: (N, 2)`` of the look-ahead points [m]. The controllers need its gradient
``f_i = dF/dz_i`` (5) and the time derivative ``f'_i`` along a motion ``z'``.

For the paper's polynomial potential

    F = sum_{i<j} w_ij (|z_i - z_j|^2 - d_ij)^2 + sum_i kappa_i (|z_i|^2 - c_i)^2     (4), (51)

both are written in closed form (the hot path):

    f_i  = 4 sum_j w_ij (|z_ij|^2 - d_ij) z_ij + 4 kappa_i (|z_i|^2 - c_i) z_i
    f'_i = 4 sum_j w_ij [2 (z_ij . z'_ij) z_ij + (|z_ij|^2 - d_ij) z'_ij] + (global term alike)

with ``z_ij = z_i - z_j``. ``d_ij`` is compared with *squared* distances; by default it
is the squared target distance, so the minimum F = 0 is the exact shape. The paper's
Table 1 lists plain distances (1, 1.7, 2) and (51) compares them with squared ones;
``distance_mode="literal"`` reproduces that printed formula, whose minimum is a
regular hexagon of side about 0.749 with F_min about 1.337 (see the design notes).

Any other potential is accepted as a plain function through
:class:`PotentialFormation`; its gradient and rate come from ``jax.grad`` and ``jax.jvp``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

# Table 1 of the paper: d_ij by |i - j| for the hexagon, as printed.
TABLE1_DISTANCES = {1: 1.0, 2: 1.7, 3: 2.0, 4: 1.7, 5: 1.0}


def regular_polygon(n: int, circumradius: float = 1.0, rotation: float = 0.0) -> np.ndarray:
    """Vertices (n, 2) [m] of a regular n-gon centred at the origin, counter-clockwise."""
    a = rotation + 2.0 * np.pi * np.arange(n) / n
    return circumradius * np.stack([np.cos(a), np.sin(a)], axis=1)


def distance_table(points: np.ndarray) -> np.ndarray:
    """Pairwise Euclidean distances (N, N) [m] of target points (N, 2)."""
    p = np.asarray(points, dtype=float)
    return np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)


def table1_hexagon() -> np.ndarray:
    """The paper's Table 1 as a (6, 6) table of d_ij, exactly as printed."""
    d = np.zeros((6, 6))
    for i in range(6):
        for j in range(6):
            if i != j:
                d[i, j] = TABLE1_DISTANCES[abs(i - j)]
    return d


@dataclasses.dataclass(frozen=True)
class PolynomialFormation:
    """The paper's potential (4)/(51) over a weighted graph of pairs.

    d: (N, N) symmetric values compared with |z_i - z_j|^2 [m^2].
    w: (N, N) symmetric pair weights, zero diagonal (1 for the complete graph of (51)).
    kappa: (N,) weights of the global term Q_i of (3)/(4) (0: no global term).
    c: (N,) global targets c_i compared with |z_i|^2 [m^2].
    target_distance: (N, N) target distances [m] used by the shape metrics.
    """

    d: Array
    w: Array
    kappa: Array
    c: Array
    target_distance: Array

    @property
    def n(self) -> int:
        return self.d.shape[0]

    def potential(self, z: Array) -> Array:
        """F(z), eq. (4). z: (N, 2) [m]. Returns a scalar."""
        zij = z[:, None, :] - z[None, :, :]
        s = jnp.sum(zij**2, axis=-1) - self.d
        pair = 0.5 * jnp.sum(self.w * s**2)
        g = jnp.sum(z**2, axis=-1) - self.c
        return pair + jnp.sum(self.kappa * g**2)

    def gradient(self, z: Array) -> Array:
        """f = dF/dz, eq. (5), closed form. Returns (N, 2)."""
        zij = z[:, None, :] - z[None, :, :]
        s = self.w * (jnp.sum(zij**2, axis=-1) - self.d)
        g = self.kappa * (jnp.sum(z**2, axis=-1) - self.c)
        return 4.0 * jnp.einsum("ij,ijk->ik", s, zij) + 4.0 * g[:, None] * z

    def gradient_rate(self, z: Array, zdot: Array) -> tuple[Array, Array]:
        """(f, f') in closed form: the gradient and its time derivative along zdot. (N, 2) each."""
        zij = z[:, None, :] - z[None, :, :]
        vij = zdot[:, None, :] - zdot[None, :, :]
        s = self.w * (jnp.sum(zij**2, axis=-1) - self.d)
        sd = self.w * jnp.sum(zij * vij, axis=-1)
        f = 4.0 * jnp.einsum("ij,ijk->ik", s, zij)
        fd = 4.0 * (jnp.einsum("ij,ijk->ik", 2.0 * sd, zij) + jnp.einsum("ij,ijk->ik", s, vij))
        r2 = jnp.sum(z**2, axis=-1)
        g = self.kappa * (r2 - self.c)
        gd = self.kappa * 2.0 * jnp.sum(z * zdot, axis=-1)
        f = f + 4.0 * g[:, None] * z
        fd = fd + 4.0 * (gd[:, None] * z + g[:, None] * zdot)
        return f, fd

    def shape_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pairs (i, j, target distance [m]) that the shape metrics compare: all weighted i < j."""
        w = np.asarray(self.w)
        i, j = np.nonzero(np.triu(w > 0, k=1))
        return i, j, np.asarray(self.target_distance)[i, j]


jax.tree_util.register_dataclass(
    PolynomialFormation,
    data_fields=["d", "w", "kappa", "c", "target_distance"],
    meta_fields=[],
)


@dataclasses.dataclass(frozen=True)
class PotentialFormation:
    """Any user potential ``F(z, params) -> scalar``; gradient and rate by autodiff.

    fn: a JAX-traceable function of positions (N, 2) and a parameter pytree.
    params: pytree of arrays passed to ``fn``.
    target_distance: (N, N) target distances [m] for the shape metrics.
    """

    fn: Callable[[Array, object], Array]
    params: object
    target_distance: Array

    @property
    def n(self) -> int:
        return self.target_distance.shape[0]

    def potential(self, z: Array) -> Array:
        return self.fn(z, self.params)

    def gradient(self, z: Array) -> Array:
        return jax.grad(self.fn)(z, self.params)

    def gradient_rate(self, z: Array, zdot: Array) -> tuple[Array, Array]:
        return jax.jvp(self.gradient, (z,), (zdot,))

    def shape_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = self.n
        i, j = np.triu_indices(n, k=1)
        return i, j, np.asarray(self.target_distance)[i, j]


jax.tree_util.register_dataclass(
    PotentialFormation, data_fields=["params", "target_distance"], meta_fields=["fn"]
)


def autodiff_gradient_rate(formation, z: Array, zdot: Array) -> tuple[Array, Array]:
    """(f, f') of any formation by ``jax.grad`` and ``jax.jvp`` of its potential (for checks)."""
    return jax.jvp(jax.grad(formation.potential), (z,), (zdot,))


def polynomial_formation(
    target_distance: np.ndarray,
    *,
    distance_mode: str = "squared",
    weights: np.ndarray | None = None,
    kappa: np.ndarray | float = 0.0,
    c: np.ndarray | float = 0.0,
    literal_table: np.ndarray | None = None,
    dtype=jnp.float64,
) -> PolynomialFormation:
    """Build the polynomial potential from target distances (N, N) [m].

    distance_mode: ``"squared"`` compares |z_ij|^2 with target_distance^2 (exact shape);
    ``"literal"`` compares |z_ij|^2 with ``literal_table`` (or the distances themselves) as (51)
    is printed.
    weights: (N, N) pair weights; default the complete graph.
    """
    t = np.asarray(target_distance, dtype=float)
    n = t.shape[0]
    if distance_mode == "squared":
        d = t**2
    elif distance_mode == "literal":
        d = np.asarray(literal_table if literal_table is not None else t, dtype=float)
    else:
        raise ValueError(f"distance_mode={distance_mode!r}: use 'squared' or 'literal'")
    w = np.ones((n, n)) - np.eye(n) if weights is None else np.asarray(weights, dtype=float)
    kappa = np.broadcast_to(np.asarray(kappa, dtype=float), (n,))
    c = np.broadcast_to(np.asarray(c, dtype=float), (n,))
    return PolynomialFormation(
        d=jnp.asarray(d, dtype), w=jnp.asarray(w, dtype), kappa=jnp.asarray(kappa, dtype),
        c=jnp.asarray(c, dtype), target_distance=jnp.asarray(t, dtype),
    )


def knn_graph(points: np.ndarray, k: int) -> np.ndarray:
    """Symmetric 0/1 adjacency (N, N) tying each target point to its k nearest targets."""
    dist = distance_table(points)
    n = dist.shape[0]
    np.fill_diagonal(dist, np.inf)
    k = min(k, n - 1)
    nn = np.argsort(dist, axis=1)[:, :k]
    a = np.zeros((n, n))
    a[np.repeat(np.arange(n), k), nn.ravel()] = 1.0
    return np.maximum(a, a.T)


def fit_similarity(z: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Target points (N, 2) moved by the rotation and translation that best fit positions z.

    Least squares (Kabsch / Procrustes, reflections allowed, no scaling): the target
    polygon drawn over a formation.
    """
    z = np.asarray(z, float)
    t = np.asarray(target, float)
    zc, tc = z.mean(0), t.mean(0)
    u, _, vt = np.linalg.svd((t - tc).T @ (z - zc))
    rot = u @ vt
    return (t - tc) @ rot + zc


def points_from_distances(dist: np.ndarray) -> np.ndarray:
    """Planar points (N, 2) whose distances best match a table (classical MDS), for drawing."""
    d2 = np.asarray(dist, float) ** 2
    n = d2.shape[0]
    c = np.eye(n) - np.ones((n, n)) / n
    b = -0.5 * c @ d2 @ c
    w, v = np.linalg.eigh(b)
    idx = np.argsort(w)[::-1][:2]
    return v[:, idx] * np.sqrt(np.maximum(w[idx], 0.0))
