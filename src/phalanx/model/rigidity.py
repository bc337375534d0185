"""Rigidity of a formation's interaction graph at its target points (NumPy, before a run).

A formation holds its target shape through the edges of its graph only where the graph is
*rigid* for the quantity its family compares, at the target points p (N, 2) [m]. Edges are
index pairs (E, 2), 0-based here (1-based in scenario files). For each family:

- ``distance`` (edge lengths |p_j - p_i|): infinitesimal rigidity (Asimow & Roth 1978). The
  rigidity matrix R (E, 2N) has, for edge k = (i, j), the row ``R[k, 2j:2j+2] = u_ij``,
  ``R[k, 2i:2i+2] = -u_ij`` with ``u_ij = (p_j - p_i) / |p_j - p_i|``. Its kernel holds the
  first-order motions that keep every edge length; the two translations and the rotation are
  always there, so rank R <= 2N - 3, and the graph is rigid at p iff rank R = 2N - 3.
- ``bearing`` (unit bearings g_ij = u_ij): infinitesimal bearing rigidity (Zhao & Zelazo,
  "Bearing rigidity and almost global bearing-only formation stabilization", IEEE TAC 61(5),
  2016). The bearing rigidity matrix R_B (2E, 2N) has the block row ``P_g`` at j and ``-P_g``
  at i, ``P_g = I - g g^T``; the two translations and the scaling are in its kernel, so
  rank R_B <= 2N - 3, and the graph is bearing rigid at p iff rank R_B = 2N - 3. In the plane
  ``P_g = g_perp g_perp^T``, so R_B has the row space of R with every u_ij turned by 90
  degrees: bearing and distance infinitesimal rigidity coincide in the plane (ibid.).
- ``displacement`` (p_j - p_i in a common frame): the incidence matrix H (E, N), ``+1`` at j
  and ``-1`` at i, times I_2; rank 2(N - c) for c connected components, so the shape is held
  up to translation iff the graph is connected (rank 2N - 2).

Rows are scaled to unit edge length (the classical row is p_j - p_i, the paper's R_B is
divided by |p_j - p_i|): scaling a row changes no rank, and makes every entry at most 1 in
size, so the singular values do not depend on the formation's size in metres.

Tolerance (:func:`rank_tolerance`). A singular value is counted as nonzero when it exceeds
``sqrt(eps) * sigma_max`` (about 1.5e-8 sigma_max in float64). With rows of norm sqrt(2),
sigma_max is between sqrt(2) and 2 sqrt(max degree). A singular value that is zero in exact
arithmetic comes out at the size of the rounding of the points and of the SVD, a few eps
times sigma_max: below 1e-15 sigma_max on random knn frameworks of 4 to 500 points. A
nonzero one is the first-order stiffness of the weakest shape mode: the distance
potential's Hessian at the target is 8 R^T W R (rows p_j - p_i), so that mode's rate scales
with sigma_min^2, and a sigma_min of 1.5e-8 means a mode about 1e16 times slower than the
others, which no run can settle. On the same random frameworks the smallest nonzero one was
2e-4 sigma_max (a nearly degenerate draw), on lattices and polygons 0.01 to 0.4. The
threshold sits between the two kinds, at least four orders of magnitude from each
(tests/test_rigidity.py measures the margin).

Rigid graphs are suggested greedily (:func:`missing_edges`): non-edges are tried shortest
target distance first and kept when they raise the rank. The rank is that of a linear
matroid, so the greedy choice adds exactly the missing number of edges.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np

Kind = Literal["distance", "bearing", "displacement"]
KINDS = ("distance", "bearing", "displacement")

#: largest swarm whose rigidity is checked before a run (an SVD of an (E, 2N) matrix: about
#: a second at 500 robots with 6 neighbours each on a loaded 2-core machine)
MAX_CHECKED_ROBOTS = 500
#: a singular value counts when above this times the largest (see the module docstring)
RELATIVE_TOLERANCE = float(np.sqrt(np.finfo(float).eps))
#: above this many robots the edges suggested are sought among each point's nearest targets
_ALL_PAIRS_MAX_N = 200
_NEAREST = 12


def _edges(edges, n: int) -> np.ndarray:
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if e.size and (e.min() < 0 or e.max() >= n):
        raise ValueError(f"edges refer to points outside 0..{n - 1}")
    if np.any(e[:, 0] == e[:, 1]):
        raise ValueError("an edge joins a point to itself")
    return e


def _units(points: np.ndarray, e: np.ndarray) -> np.ndarray:
    """u_ij = (p_j - p_i) / |p_j - p_i| for each edge (E, 2) (0 for coincident points)."""
    d = points[e[:, 1]] - points[e[:, 0]]
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    return np.divide(d, norm, out=np.zeros_like(d), where=norm > 0)


def distance_rigidity_matrix(points, edges) -> np.ndarray:
    """The distance rigidity matrix R (E, 2N), rows scaled to unit edge length.

    Parameters
    ----------
    points : array_like, shape (N, 2)
        Target points [m].
    edges : array_like, shape (E, 2)
        Edges (i, j), 0-based.

    Returns
    -------
    ndarray, shape (E, 2N)
        Row k: ``u_ij`` in columns 2j, 2j+1 and ``-u_ij`` in 2i, 2i+1 (x, y of each point).
    """
    p = np.asarray(points, dtype=float)
    n = p.shape[0]
    e = _edges(edges, n)
    u = _units(p, e)
    r = np.zeros((len(e), n, 2))
    k = np.arange(len(e))
    r[k, e[:, 1]] = u
    r[k, e[:, 0]] = -u
    return r.reshape(len(e), 2 * n)


def bearing_rigidity_matrix(points, edges) -> np.ndarray:
    """The bearing rigidity matrix R_B (2E, 2N) of Zhao & Zelazo (2016), rows times |e_k|.

    Parameters
    ----------
    points : array_like, shape (N, 2)
        Target points [m].
    edges : array_like, shape (E, 2)
        Edges (i, j), 0-based.

    Returns
    -------
    ndarray, shape (2E, 2N)
        Block row k (rows 2k, 2k+1): ``P_g`` in columns 2j, 2j+1 and ``-P_g`` in 2i, 2i+1,
        ``P_g = I - g g^T``, g the unit bearing from i to j.
    """
    p = np.asarray(points, dtype=float)
    n = p.shape[0]
    e = _edges(edges, n)
    g = _units(p, e)
    proj = np.eye(2) - g[:, :, None] * g[:, None, :]  # (E, 2, 2)
    r = np.zeros((len(e), 2, n, 2))
    k = np.arange(len(e))
    r[k, :, e[:, 1], :] = proj
    r[k, :, e[:, 0], :] = -proj
    return r.reshape(2 * len(e), 2 * n)


def displacement_matrix(points, edges) -> np.ndarray:
    """The incidence matrix times I_2 (2E, 2N): the linear map z -> (z_j - z_i) per edge.

    Parameters
    ----------
    points : array_like, shape (N, 2)
        Target points [m] (only their number is used).
    edges : array_like, shape (E, 2)
        Edges (i, j), 0-based.

    Returns
    -------
    ndarray, shape (2E, 2N)
    """
    n = np.asarray(points).shape[0]
    return np.kron(_incidence(_edges(edges, n), n), np.eye(2))


def rigidity_matrix(kind: Kind, points, edges) -> np.ndarray:
    """The matrix whose rank decides whether ``edges`` hold the shape for family ``kind``:
    :func:`distance_rigidity_matrix`, :func:`bearing_rigidity_matrix` or
    :func:`displacement_matrix`."""
    fn = {"distance": distance_rigidity_matrix, "bearing": bearing_rigidity_matrix,
          "displacement": displacement_matrix}
    if kind not in fn:
        raise ValueError(f"kind={kind!r}: use one of {KINDS}")
    return fn[kind](points, edges)


def required_rank(kind: Kind, n: int) -> int:
    """The rank of :func:`rigidity_matrix` that holds the shape of ``n`` points: 2N - 3 for
    distance and bearing (N >= 2), 2N - 2 for displacement (N >= 1), 0 below."""
    if kind == "displacement":
        return max(2 * n - 2, 0)
    return max(2 * n - 3, 0) if n >= 2 else 0


def rank_tolerance(singular_values) -> float:
    """The threshold above which a singular value counts: sqrt(eps) times the largest (see
    the module docstring for why)."""
    s = np.asarray(singular_values, dtype=float)
    return RELATIVE_TOLERANCE * (float(s.max()) if s.size else 0.0)


def numerical_rank(matrix) -> int:
    """The rank of ``matrix`` with the tolerance of :func:`rank_tolerance`."""
    m = np.asarray(matrix, dtype=float)
    if m.size == 0:
        return 0
    s = _svdvals(m)
    return int(np.sum(s > rank_tolerance(s))) if s.max() > 0 else 0


def _svdvals(m: np.ndarray) -> np.ndarray:
    # SciPy's divide-and-conquer SVD: several times faster than NumPy's on tall matrices
    from scipy.linalg import svdvals

    return svdvals(m, check_finite=False)


def _incidence(e: np.ndarray, n: int) -> np.ndarray:
    h = np.zeros((len(e), n))
    k = np.arange(len(e))
    h[k, e[:, 1]] = 1.0
    h[k, e[:, 0]] = -1.0
    return h


def _rows(kind: Kind, p: np.ndarray, e: np.ndarray) -> np.ndarray:
    """One row per edge spanning the same space as the family's matrix, block row by block
    row: R itself (distance), R with each u turned by 90 degrees (bearing: the row space of
    the block P_g is that of g_perp), the incidence matrix (displacement: times I_2)."""
    n = p.shape[0]
    if kind == "displacement":
        return _incidence(e, n)
    u = _units(p, e)
    if kind == "bearing":
        u = np.stack([-u[:, 1], u[:, 0]], axis=1)
    r = np.zeros((len(e), n, 2))
    k = np.arange(len(e))
    r[k, e[:, 1]] = u
    r[k, e[:, 0]] = -u
    return r.reshape(len(e), 2 * n)


def _scale(kind: Kind) -> int:
    """Rank of the family's matrix per unit rank of :func:`_rows`."""
    return 2 if kind == "displacement" else 1


def collinear(points) -> bool:
    """Whether all points lie on one line: the second singular value of the centred points
    is at most sqrt(eps) times the first (True for fewer than 3 points)."""
    p = np.asarray(points, dtype=float)
    if p.shape[0] < 3:
        return True
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    return bool(s[1] <= RELATIVE_TOLERANCE * s[0])


class Rigidity(NamedTuple):
    """What :func:`rigidity` finds.

    rank: the rank of :func:`rigidity_matrix`; needed: :func:`required_rank`;
    missing: how many edges are lacking (0: rigid); suggested: (K, 2) 0-based edges whose
    addition makes the graph rigid, found greedily (at most ``limit`` of them).
    """

    rank: int
    needed: int
    missing: int
    suggested: np.ndarray

    @property
    def rigid(self) -> bool:
        return self.missing == 0


def rank(kind: Kind, points, edges) -> int:
    """The rank of :func:`rigidity_matrix` (computed from one row per edge, see
    :func:`rigidity`)."""
    p = np.asarray(points, dtype=float)
    return _scale(kind) * numerical_rank(_rows(kind, p, _edges(edges, p.shape[0])))


def is_rigid(kind: Kind, points, edges) -> bool:
    """Whether ``edges`` hold the shape ``points`` for family ``kind`` (rank = needed)."""
    p = np.asarray(points, dtype=float)
    return rank(kind, p, edges) == required_rank(kind, p.shape[0])


def _candidates(p: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Non-edges (C, 2), i < j, shortest target distance first (ties: by i, then j)."""
    n = p.shape[0]
    if n <= _ALL_PAIRS_MAX_N:
        i, j = np.triu_indices(n, k=1)
        pairs = np.stack([i, j], axis=1)
    else:
        from scipy.spatial import cKDTree

        _, idx = cKDTree(p).query(p, k=min(_NEAREST, n - 1) + 1)
        pairs = np.stack([np.repeat(np.arange(n), idx.shape[1] - 1), idx[:, 1:].ravel()], 1)
        pairs = np.unique(np.sort(pairs, axis=1), axis=0)
    have = {(int(a), int(b)) for a, b in np.sort(e, axis=1)} if len(e) else set()
    keep = np.array([(int(a), int(b)) not in have for a, b in pairs], dtype=bool)
    pairs = pairs[keep] if len(pairs) else pairs.reshape(0, 2)
    d = np.linalg.norm(p[pairs[:, 1]] - p[pairs[:, 0]], axis=1)
    order = np.lexsort((pairs[:, 1], pairs[:, 0], d))
    return pairs[order]


def rigidity(kind: Kind, points, edges, limit: int | None = None) -> Rigidity:
    """The rank of the family's matrix at ``points``, what is needed, and which edges to add.

    Parameters
    ----------
    kind : {"distance", "bearing", "displacement"}
        The formation family.
    points : array_like, shape (N, 2)
        Target points [m].
    edges : array_like, shape (E, 2)
        The graph's edges (i, j), 0-based.
    limit : int or None
        Suggest at most this many edges (the count ``missing`` is exact regardless).

    Returns
    -------
    Rigidity
        ``missing`` is (needed - rank) edges for distance and bearing (an edge adds at most
        one to the rank), (needed - rank) / 2 for displacement (components - 1).
    """
    if kind not in KINDS:
        raise ValueError(f"kind={kind!r}: use one of {KINDS}")
    p = np.asarray(points, dtype=float)
    n = p.shape[0]
    e = _edges(edges, n)
    rows = _rows(kind, p, e)
    scale = _scale(kind)
    needed = required_rank(kind, n)
    r = numerical_rank(rows)
    missing = (needed - scale * r) // scale
    suggested = []
    if missing > 0 and (limit is None or limit > 0):
        if r:
            from scipy.linalg import svd

            basis = svd(rows, full_matrices=False, check_finite=False)[2][:r]
        else:
            basis = np.zeros((0, rows.shape[1]))
        want = missing if limit is None else min(missing, limit)
        cand = _candidates(p, e)
        chunk = 512
        start = 0
        while start < len(cand) and len(suggested) < want:
            block = _rows(kind, p, cand[start:start + chunk])
            res = block - (block @ basis.T) @ basis
            res = res - (res @ basis.T) @ basis  # twice: orthogonal to round-off
            norm = np.linalg.norm(res, axis=1)
            hit = np.nonzero(norm > RELATIVE_TOLERANCE * np.linalg.norm(block, axis=1))[0]
            if not len(hit):
                start += chunk
                continue
            k = int(hit[0])
            suggested.append(cand[start + k])
            basis = np.vstack([basis, res[k] / norm[k]])
            start += k + 1
    sug = np.asarray(suggested, dtype=np.int64).reshape(-1, 2)
    return Rigidity(rank=scale * r, needed=needed, missing=int(missing), suggested=sug)


def missing_edges(kind: Kind, points, edges, limit: int | None = None) -> np.ndarray:
    """Edges (K, 2), 0-based, that make ``edges`` rigid for family ``kind`` at ``points``:
    the greedy choice of :func:`rigidity` (K = its ``missing`` when the candidates allow it;
    empty when the graph is rigid already)."""
    return rigidity(kind, points, edges, limit=limit).suggested


def smallest_rigid_knn(kind: Kind, points, knn_edges, start: int = 1) -> int | None:
    """The smallest k >= ``start`` for which ``knn_edges(points, k)`` is rigid for family
    ``kind``, or None when no k < N is. ``knn_edges(points, k)`` gives the (E, 2) edges of
    the k-nearest graph; its edges for k are among those for k + 1, so rigidity is monotone
    in k: k = start, 2 start, 4 start, ... until one is rigid, then bisection (the small k,
    the cheap ones, are tried first)."""
    p = np.asarray(points, dtype=float)
    n = p.shape[0]
    lo = hi = max(int(start), 1)  # every k < lo is flexible; hi is the next k to try
    if hi > n - 1:
        return None
    while not is_rigid(kind, p, knn_edges(p, hi)):
        if hi >= n - 1:
            return None
        lo, hi = hi + 1, min(2 * hi, n - 1)
    while lo < hi:  # hi is rigid
        mid = (lo + hi) // 2
        if is_rigid(kind, p, knn_edges(p, mid)):
            hi = mid
        else:
            lo = mid + 1
    return lo
