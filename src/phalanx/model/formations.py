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

Formation families (what the targets are, and what they leave free):

- distance (the potentials above): edge lengths; shape up to translation and rotation;
- displacement (:class:`DisplacementFormation`): relative positions p_j - p_i in a common
  frame; shape up to translation; quadratic F = sum w_ij |(z_j - z_i) - (p_j - p_i)|^2;
- bearing (:class:`BearingFormation`): unit bearings g*_ij and one edge's distance for
  the scale; shape up to translation; quadratic F (the bearing Laplacian plus a scale term).

Each gives ``potential(z)``, ``gradient_rate(z, zdot)`` in closed form and
``shape_pairs()``: ``(i, j, target)`` with target distances (P,) [m] for distance
targets, target displacements p_j - p_i (P, 2) [m] for the two families that leave only
translation free (:func:`phalanx.analysis.metrics.shape_error_series` compares each with
what its family fixes). Whether a graph holds a shape is :mod:`phalanx.model.rigidity`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from phalanx.arrays import const
from phalanx.model.geometry import fit_similarity, points_from_distances  # noqa: F401 - part of this module's API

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
        """(f, f') in closed form: the gradient (5) and its time derivative along zdot.

        Parameters
        ----------
        z, zdot : (N, 2) look-ahead points [m] and their velocities [m/s].

        Returns
        -------
        (f, fdot), (N, 2) each.

        The sums over j are written as ``sum_j a_ij (x_i - x_j) = x_i sum_j a_ij - (a x)_i``
        (a weighted graph Laplacian): one matrix product instead of a reduction over an
        (N, N, 2) array, which XLA:CPU compiles several times faster at every N.
        """
        zx, zy, vx, vy = z[:, 0], z[:, 1], zdot[:, 0], zdot[:, 1]
        s, sd = self._pair_weights(z, zdot)
        rs, rsd = jnp.sum(s, axis=1)[:, None], jnp.sum(sd, axis=1)[:, None]
        m1 = s @ jnp.concatenate([z, zdot], axis=1)  # (N, 4)
        m2 = sd @ z
        f = 4.0 * (rs * z - m1[:, :2])
        fd = 4.0 * (2.0 * (rsd * z - m2) + rs * zdot - m1[:, 2:])
        g = self.kappa * (zx * zx + zy * zy - self.c)
        gd = self.kappa * 2.0 * (zx * vx + zy * vy)
        f = f + 4.0 * g[:, None] * z
        fd = fd + 4.0 * (gd[:, None] * z + g[:, None] * zdot)
        return f, fd

    def gradient_rate_pairwise(self, z: Array, zdot: Array) -> tuple[Array, Array]:
        """:meth:`gradient_rate` with the sums over j written over the pair axis: the form
        that vectorises across a trailing batch axis (the simulator's lanes layout uses it).
        The two agree to round-off."""
        zx, zy, vx, vy = z[:, 0], z[:, 1], zdot[:, 0], zdot[:, 1]
        ax, ay = zx[:, None] - zx[None, :], zy[:, None] - zy[None, :]
        bx, by = vx[:, None] - vx[None, :], vy[:, None] - vy[None, :]
        s, sd = self._pair_weights(z, zdot)
        g = self.kappa * (zx * zx + zy * zy - self.c)
        gd = self.kappa * 2.0 * (zx * vx + zy * vy)
        fx = 4.0 * (jnp.sum(s * ax, axis=1) + g * zx)
        fy = 4.0 * (jnp.sum(s * ay, axis=1) + g * zy)
        fdx = 4.0 * (jnp.sum(2.0 * sd * ax + s * bx, axis=1) + gd * zx + g * vx)
        fdy = 4.0 * (jnp.sum(2.0 * sd * ay + s * by, axis=1) + gd * zy + g * vy)
        return jnp.stack([fx, fy], axis=1), jnp.stack([fdx, fdy], axis=1)

    def _pair_weights(self, z: Array, zdot: Array) -> tuple[Array, Array]:
        """s_ij = w_ij (|z_i - z_j|^2 - d_ij) and its rate sd_ij / 2, each (N, N)."""
        zx, zy, vx, vy = z[:, 0], z[:, 1], zdot[:, 0], zdot[:, 1]
        ax, ay = zx[:, None] - zx[None, :], zy[:, None] - zy[None, :]
        bx, by = vx[:, None] - vx[None, :], vy[:, None] - vy[None, :]
        return self.w * (ax * ax + ay * ay - self.d), self.w * (ax * bx + ay * by)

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


@dataclasses.dataclass(frozen=True)
class SparseFormation:
    """The polynomial potential (4) over a sparse graph: robot i is tied to at most k others.

    The same potential as :class:`PolynomialFormation` with weights w_ij on the graph's
    edges (equal to it when the graph is complete), stored as padded neighbour lists so
    that F, f and f' cost O(N k) (gathers) instead of O(N^2):

        F   = 1/2 sum_i sum_a w_ia (|z_i - z_nbr[i,a]|^2 - d_ia)^2 + sum_i kappa_i (|z_i|^2 - c_i)^2
        f_i = 4 sum_a w_ia (|z_ia|^2 - d_ia) z_ia + 4 kappa_i (|z_i|^2 - c_i) z_i

    The lists are symmetric (j is a neighbour of i exactly when i is one of j, with the same
    d and w), so each edge appears twice in the sum, hence the 1/2.

    nbr: (N, k) int32 neighbour indices; padding entries point at the robot itself.
    mask: (N, k) 1 for a real edge, 0 for padding.
    d: (N, k) values compared with |z_i - z_nbr|^2 [m^2] (0 on padding).
    w: (N, k) edge weights (0 on padding).
    kappa: (N,) weights of the global term; c: (N,) its targets [m^2].
    target_points: (N, 2) the target shape [m] (for the shape metrics).

    Build it with :func:`sparse_formation`.
    """

    nbr: Array
    mask: Array
    d: Array
    w: Array
    kappa: Array
    c: Array
    target_points: Array

    @property
    def n(self) -> int:
        return self.nbr.shape[0]

    @property
    def degree(self) -> int:
        """k, the padded number of neighbours per robot."""
        return self.nbr.shape[1]

    def _pairs(self, z: Array) -> tuple[Array, Array]:
        zia = z[:, None, :] - z[self.nbr]  # (N, k, 2)
        return zia, self.w * (jnp.sum(zia**2, axis=-1) - self.d)

    def potential(self, z: Array) -> Array:
        """F(z), eq. (4) on the graph. z: (N, 2) [m]. Returns a scalar."""
        zia = z[:, None, :] - z[self.nbr]
        s = jnp.sum(zia**2, axis=-1) - self.d
        g = jnp.sum(z**2, axis=-1) - self.c
        return 0.5 * jnp.sum(self.w * s**2) + jnp.sum(self.kappa * g**2)

    def gradient(self, z: Array) -> Array:
        """f = dF/dz, closed form. Returns (N, 2)."""
        zia, s = self._pairs(z)
        g = self.kappa * (jnp.sum(z**2, axis=-1) - self.c)
        return 4.0 * jnp.sum(s[:, :, None] * zia, axis=1) + 4.0 * g[:, None] * z

    def gradient_rate(self, z: Array, zdot: Array) -> tuple[Array, Array]:
        """(f, f') in closed form along zdot, (N, 2) each; cost O(N k).

        Per coordinate, with one gather per coordinate ((N, k) arrays): 40% faster on
        XLA:CPU than gathering (N, k, 2) blocks.
        """
        zx, zy, vx, vy = z[:, 0], z[:, 1], zdot[:, 0], zdot[:, 1]
        ax, ay = zx[:, None] - zx[self.nbr], zy[:, None] - zy[self.nbr]
        bx, by = vx[:, None] - vx[self.nbr], vy[:, None] - vy[self.nbr]
        s = self.w * (ax * ax + ay * ay - self.d)
        sd = self.w * (ax * bx + ay * by)
        f = 4.0 * jnp.stack([jnp.sum(s * ax, axis=1), jnp.sum(s * ay, axis=1)], axis=1)
        fd = 4.0 * jnp.stack(
            [jnp.sum(2.0 * sd * ax + s * bx, axis=1), jnp.sum(2.0 * sd * ay + s * by, axis=1)],
            axis=1,
        )
        g = self.kappa * (zx * zx + zy * zy - self.c)
        gd = self.kappa * 2.0 * (zx * vx + zy * vy)
        f = f + 4.0 * g[:, None] * z
        fd = fd + 4.0 * (gd[:, None] * z + g[:, None] * zdot)
        return f, fd

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """The graph's edges as index arrays (i, j) with i < j."""
        nbr, mask = np.asarray(self.nbr), np.asarray(self.mask) > 0
        i = np.repeat(np.arange(self.n), self.degree).reshape(nbr.shape)
        keep = mask & (i < nbr)
        return i[keep], nbr[keep]

    def shape_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pairs (i, j, target distance [m]) that the shape metrics compare: the graph's edges."""
        i, j = self.edges()
        p = np.asarray(self.target_points, dtype=float)
        return i, j, np.linalg.norm(p[i] - p[j], axis=1)

    @property
    def target_distance(self) -> np.ndarray:
        """(N, N) target distances [m] of all pairs (dense, O(N^2) memory: for small N only)."""
        return distance_table(np.asarray(self.target_points))

    def to_polynomial(self, dtype=None) -> PolynomialFormation:
        """The same potential as a dense :class:`PolynomialFormation` (O(N^2), for checks)."""
        n = self.n
        dtype = dtype or self.d.dtype
        nbr, mask = np.asarray(self.nbr), np.asarray(self.mask) > 0
        i = np.repeat(np.arange(n), self.degree).reshape(nbr.shape)
        w = np.zeros((n, n))
        d = np.zeros((n, n))
        w[i[mask], nbr[mask]] = np.asarray(self.w)[mask]
        d[i[mask], nbr[mask]] = np.asarray(self.d)[mask]
        return PolynomialFormation(
            d=const(d, dtype), w=const(w, dtype), kappa=const(self.kappa, dtype),
            c=const(self.c, dtype), target_distance=const(self.target_distance, dtype),
        )


jax.tree_util.register_dataclass(
    SparseFormation,
    data_fields=["nbr", "mask", "d", "w", "kappa", "c", "target_points"],
    meta_fields=[],
)

SPARSE_GRAPHS = ("knn", "ring", "complete")


def ring_edges(n: int, k: int) -> np.ndarray:
    """Edges (E, 2) tying robot i to i +- 1, ..., i +- k (indices mod n): a band of width k."""
    if not 1 <= k < n:
        raise ValueError(f"ring of n={n} robots with k={k} neighbours per side: use 1 <= k < n")
    i = np.repeat(np.arange(n), k)
    j = (i + np.tile(np.arange(1, k + 1), n)) % n
    return np.stack([i, j], axis=1)


def knn_edges(points: np.ndarray, k: int) -> np.ndarray:
    """Edges (E, 2) tying each target point to its k nearest target points (a k-d tree,
    O(N log N))."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=float)
    n = p.shape[0]
    if not 1 <= k < n:
        raise ValueError(f"knn graph of {n} points with k={k}: use 1 <= k < {n}")
    _, idx = cKDTree(p).query(p, k=k + 1)
    i = np.repeat(np.arange(n), k)
    j = idx[:, 1:].ravel()
    return np.stack([i, j], axis=1)


def sparse_formation(
    target_points: np.ndarray,
    *,
    graph: str = "knn",
    k: int = 6,
    edges: np.ndarray | None = None,
    distance_mode: str = "squared",
    weight: float = 1.0,
    kappa: np.ndarray | float = 0.0,
    c: np.ndarray | float = 0.0,
    dtype=jnp.float64,
) -> SparseFormation:
    """A :class:`SparseFormation` for a target shape ``target_points`` (N, 2) [m].

    graph: ``"knn"`` ties each robot to the k nearest points of the target shape (the lists
    are made symmetric, so a robot can have more than k neighbours), ``"ring"`` to the
    robots i +- 1, ..., i +- k (the target points in order around a closed curve),
    ``"complete"`` to all others (the dense potential (51), for checks). ``edges`` (E, 2):
    any graph, overriding ``graph``. Pick a rigid graph (knn with k >= 4 on a lattice, a
    ring with k >= 2) or the shape is not fixed by its edge lengths.
    distance_mode: ``"squared"`` (edge targets = squared target distances: the exact shape)
    or ``"literal"`` (the distances themselves, as (51) is printed).
    """
    p = np.asarray(target_points, dtype=float)
    n = p.shape[0]
    if edges is None:
        if graph == "knn":
            edges = knn_edges(p, k)
        elif graph == "ring":
            edges = ring_edges(n, k)
        elif graph == "complete":
            edges = np.stack(np.triu_indices(n, k=1), axis=1)
        else:
            raise ValueError(f"graph={graph!r}: use one of {SPARSE_GRAPHS} or give edges")
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if e.size and (e.min() < 0 or e.max() >= n):
        raise ValueError(f"edges refer to robots outside 0..{n - 1}")
    e = e[e[:, 0] != e[:, 1]]
    e = np.unique(np.sort(e, axis=1), axis=0)  # undirected, no duplicates
    both = np.concatenate([e, e[:, ::-1]])  # symmetric lists
    order = np.lexsort((both[:, 1], both[:, 0]))
    src, dst = both[order, 0], both[order, 1]
    deg = np.bincount(src, minlength=n)
    kmax = max(int(deg.max()) if deg.size else 0, 1)
    start = np.concatenate([[0], np.cumsum(deg)[:-1]])
    slot = np.arange(src.size) - start[src]
    nbr = np.repeat(np.arange(n)[:, None], kmax, axis=1)
    mask = np.zeros((n, kmax))
    nbr[src, slot] = dst
    mask[src, slot] = 1.0
    dist = np.linalg.norm(p[:, None, :] - p[nbr], axis=-1)
    if distance_mode == "squared":
        d = dist**2
    elif distance_mode == "literal":
        d = dist
    else:
        raise ValueError(f"distance_mode={distance_mode!r}: use 'squared' or 'literal'")
    kappa = np.broadcast_to(np.asarray(kappa, dtype=float), (n,))
    c = np.broadcast_to(np.asarray(c, dtype=float), (n,))
    return SparseFormation(
        nbr=const(nbr, jnp.int32), mask=const(mask, dtype),
        d=const(d * mask, dtype), w=const(weight * mask, dtype),
        kappa=const(kappa, dtype), c=const(c, dtype),
        target_points=const(p, dtype),
    )


def lattice_points(n: int, spacing: float = 1.0) -> np.ndarray:
    """n target points (n, 2) [m] on a square lattice, row by row, centred at the origin."""
    cols = int(np.ceil(np.sqrt(n)))
    idx = np.arange(n)
    pts = spacing * np.stack([idx % cols, idx // cols], axis=1).astype(float)
    return pts - pts.mean(axis=0)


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
        d=const(d, dtype), w=const(w, dtype), kappa=const(kappa, dtype),
        c=const(c, dtype), target_distance=const(t, dtype),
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


# --- formation families: displacement and bearing targets --------------------------------

FAMILIES = ("distance", "displacement", "bearing")


def edge_weights(n: int, edges, weight: float = 1.0) -> np.ndarray:
    """Symmetric pair weights (N, N) with ``weight`` on each edge (E, 2), 0-based."""
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    w = np.zeros((n, n))
    w[e[:, 0], e[:, 1]] = weight
    w[e[:, 1], e[:, 0]] = weight
    np.fill_diagonal(w, 0.0)
    return w


def weight_edges(w: np.ndarray) -> np.ndarray:
    """The edges (E, 2), i < j, of the pairs with a positive weight in w (N, N)."""
    i, j = np.nonzero(np.triu(np.asarray(w) > 0, k=1))
    return np.stack([i, j], axis=1)


def _complete(n: int) -> np.ndarray:
    return np.ones((n, n)) - np.eye(n)


def _translation_pairs(w, target_points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    e = weight_edges(np.asarray(w))
    p = np.asarray(target_points, dtype=float)
    return e[:, 0], e[:, 1], p[e[:, 1]] - p[e[:, 0]]


@dataclasses.dataclass(frozen=True)
class DisplacementFormation:
    """Displacement targets: relative positions p_j - p_i in a common frame.

    The shape is fixed up to translation (not rotation) on any connected graph:

        F   = sum_{i<j} w_ij |(z_j - z_i) - (p_j - p_i)|^2 = sum_k ((z - p)^T Lap (z - p))_kk
        f   = 2 Lap (z - p)
        f'  = 2 Lap z'

    with Lap = D - W the weighted graph Laplacian (D_ii = sum_j w_ij). F [m^2], f [m].
    The gradient flow z' = -f is the consensus on z - p (e.g. Oh, Park & Ahn, "A survey of
    multi-agent formation control", Automatica 53, 2015, Sec. 4): f_i = 2 sum_j w_ij
    ((z_i - p_i) - (z_j - p_j)) uses the neighbours' relative positions only.

    lap: (N, N) weighted Laplacian [1]; w: (N, N) the pair weights it was built from.
    target_points: (N, 2) the target shape p [m].
    """

    lap: Array
    w: Array
    target_points: Array

    @property
    def n(self) -> int:
        return self.lap.shape[0]

    def potential(self, z: Array) -> Array:
        """F(z) [m^2]. z: (N, 2) [m]. Returns a scalar."""
        y = z - self.target_points
        return jnp.sum(y * (self.lap @ y))

    def gradient(self, z: Array) -> Array:
        """f = dF/dz = 2 Lap (z - p), (N, 2) [m]."""
        return 2.0 * (self.lap @ (z - self.target_points))

    def gradient_rate(self, z: Array, zdot: Array) -> tuple[Array, Array]:
        """(f, f') = (2 Lap (z - p), 2 Lap z'), (N, 2) each."""
        return self.gradient(z), 2.0 * (self.lap @ zdot)

    def shape_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pairs (i, j, p_j - p_i) of the graph's edges, i < j: the target displacements
        (P, 2) [m], so that the shape error measures (z_j - z_i) - (p_j - p_i) (rotation
        and scale included: only translation is free)."""
        return _translation_pairs(self.w, self.target_points)

    @property
    def target_distance(self) -> np.ndarray:
        """(N, N) target distances [m] of all pairs (for figures)."""
        return distance_table(np.asarray(self.target_points))


jax.tree_util.register_dataclass(
    DisplacementFormation, data_fields=["lap", "w", "target_points"], meta_fields=[]
)


def displacement_formation(
    target_points: np.ndarray, *, weights: np.ndarray | None = None, dtype=jnp.float64
) -> DisplacementFormation:
    """A :class:`DisplacementFormation` for ``target_points`` (N, 2) [m] on the graph of
    ``weights`` (N, N) (default: the complete graph, all weights 1)."""
    p = np.asarray(target_points, dtype=float)
    n = p.shape[0]
    w = _complete(n) if weights is None else np.asarray(weights, dtype=float)
    lap = np.diag(w.sum(axis=1)) - w
    return DisplacementFormation(lap=const(lap, dtype), w=const(w, dtype),
                                 target_points=const(p, dtype))


@dataclasses.dataclass(frozen=True)
class BearingFormation:
    """Bearing targets g*_ij = (p_j - p_i) / |p_j - p_i| and one distance for the scale.

    Bearings fix a shape up to translation and scale (on an infinitesimally bearing rigid
    graph, :mod:`phalanx.model.rigidity`); the target distance d_ab of one edge, the scale
    edge (a, b), fixes the scale. With P*_ij = I - g*_ij g*_ij^T (the projection onto the
    normal of the target bearing) and z flattened to 2N entries:

        F  = sum_{i<j} w_ij |P*_ij (z_j - z_i)|^2 + k_s (g*_ab . (z_b - z_a) - d_ab)^2
           = (z - p)^T A (z - p),   A = L_B + k_s c c^T
        f  = 2 A (z - p),   f' = 2 A z'

    L_B is the bearing Laplacian (2 x 2 blocks -w_ij P*_ij off the diagonal, sum_j w_ij P*_ij
    on it), c has g*_ab at b and -g*_ab at a, and A p = k_s d_ab c; F [m^2], f [m]; k_s
    is set by :func:`bearing_formation`.

    Why this law: the first term is the bearing-Laplacian potential of Zhao & Zelazo
    ("Translational and scaling formation maneuver control via a bearing-based approach",
    IEEE TCNS 4(3), 2017; bearing rigidity from their IEEE TAC 61(5) 2016 paper), whose
    gradient flow is z_i' = -sum_j P*_ij (z_i - z_j). The bearing-only law of the TAC
    paper, z_i' = -sum_j P_{g_ij} g*_ij (measured bearings g_ij), is not the gradient of any
    potential (its Jacobian is not symmetric) and leaves the scale where the robots start,
    while this simulator's controllers need F, f and f' (feedback linearization (28) feeds
    f' forward). Here F is quadratic and, on a bearing rigid graph, the kernel of L_B is the
    translations and the scaling z = s p + t (TAC 2016), so with the scale term the
    minimum F = 0 is z = p + t alone and the gradient flow converges to it globally and
    exponentially. The scale term is signed, along g*_ab, rather than on the length
    (|z_b - z_a|^2 - d_ab^2)^2: the projections do not see the sign of a bearing
    (P_g = P_{-g}), so a length term would also vanish at the shape turned by 180 degrees
    (s = -1), a second minimum.

    a: (2N, 2N) the matrix A [1] (row and column 2i + k: coordinate k of robot i).
    w: (N, N) the graph's pair weights. target_points: (N, 2) the target shape p [m].
    scale_edge: the scale edge (a, b), 0-based (static).
    """

    a: Array
    w: Array
    target_points: Array
    scale_edge: tuple[int, int] = (0, 1)

    @property
    def n(self) -> int:
        return self.target_points.shape[0]

    def _apply(self, y: Array) -> Array:
        return (self.a @ y.reshape(-1)).reshape(y.shape)

    def potential(self, z: Array) -> Array:
        """F(z) [m^2]. z: (N, 2) [m]. Returns a scalar."""
        y = z - self.target_points
        return jnp.sum(y * self._apply(y))

    def gradient(self, z: Array) -> Array:
        """f = dF/dz = 2 A (z - p), (N, 2) [m]."""
        return 2.0 * self._apply(z - self.target_points)

    def gradient_rate(self, z: Array, zdot: Array) -> tuple[Array, Array]:
        """(f, f') = (2 A (z - p), 2 A z'), (N, 2) each."""
        return self.gradient(z), 2.0 * self._apply(zdot)

    def shape_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pairs (i, j, p_j - p_i) of the graph's edges, i < j (P, 2) [m]: bearings and the
        scale edge fix the shape up to translation, so the shape error measures
        (z_j - z_i) - (p_j - p_i), as for displacement targets."""
        return _translation_pairs(self.w, self.target_points)

    @property
    def target_distance(self) -> np.ndarray:
        """(N, N) target distances [m] of all pairs (for figures)."""
        return distance_table(np.asarray(self.target_points))


jax.tree_util.register_dataclass(
    BearingFormation, data_fields=["a", "w", "target_points"], meta_fields=["scale_edge"]
)


def bearing_laplacian(target_points: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The bearing Laplacian L_B (2N, 2N) of ``target_points`` (N, 2) on ``weights`` (N, N):
    blocks -w_ij P*_ij (i != j) and sum_j w_ij P*_ij on the diagonal, P* = I - g* g*^T."""
    p = np.asarray(target_points, dtype=float)
    w = np.asarray(weights, dtype=float)
    n = p.shape[0]
    d = p[None, :, :] - p[:, None, :]  # d[i, j] = p_j - p_i
    norm = np.linalg.norm(d, axis=-1)
    g = np.divide(d, norm[..., None], out=np.zeros_like(d), where=norm[..., None] > 0)
    proj = np.eye(2) - g[..., :, None] * g[..., None, :]  # (N, N, 2, 2)
    blocks = -w[..., None, None] * proj
    idx = np.arange(n)
    blocks[idx, idx] = 0.0
    blocks[idx, idx] = -blocks.sum(axis=1)
    return blocks.transpose(0, 2, 1, 3).reshape(2 * n, 2 * n)


def bearing_formation(
    target_points: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    scale_edge: tuple[int, int] = (0, 1),
    scale_weight: float = 1.0,
    dtype=jnp.float64,
) -> BearingFormation:
    """A :class:`BearingFormation` for ``target_points`` (N, 2) [m] on the graph of
    ``weights`` (N, N) (default: complete), the scale held by ``scale_edge`` (a, b),
    0-based, an edge of the graph.

    The scale term's weight is k_s = scale_weight * max_i sum_j w_ij (the largest weighted
    degree). Its one nonzero eigenvalue, 2 k_s, is then no larger than the bound 2 max_i
    sum_j w_ij on those of the bearing Laplacian, so A's largest eigenvalue (the stiffness)
    is at most twice that bound; and the scaling mode, the slowest (one edge sets the size
    of the whole formation), gets 78 % of the rate it would have with k_s -> infinity
    (regular 4- to 8-gons, complete graph, side as scale edge). With k_s = w_ab instead the
    scale edge would be a displacement edge (w_ab |z_ab - p_ab|^2), and that mode would get
    34 to 54 %.
    """
    p = np.asarray(target_points, dtype=float)
    n = p.shape[0]
    w = _complete(n) if weights is None else np.asarray(weights, dtype=float)
    a_, b_ = (int(v) for v in scale_edge)
    if not (0 <= a_ < n and 0 <= b_ < n) or a_ == b_ or w[a_, b_] <= 0:
        raise ValueError(f"scale_edge={scale_edge} is not an edge of the graph")
    g = p[b_] - p[a_]
    dist = float(np.linalg.norm(g))
    c = np.zeros((n, 2))
    c[b_], c[a_] = g / dist, -g / dist
    c = c.reshape(-1)
    k_s = scale_weight * float(np.max(w.sum(axis=1)))
    a = bearing_laplacian(p, w) + k_s * np.outer(c, c)
    return BearingFormation(a=const(a, dtype), w=const(w, dtype), target_points=const(p, dtype),
                            scale_edge=(a_, b_))
