"""Bodies, obstacles and the arena of a run, in NumPy (no JAX: figures and metrics read it in a
process that never imports JAX).

Each robot's body is a disc of radius ``rho_i`` [m] centred at its wheel-axle centre
``r_i = (x_i, y_i)`` (the plant's position, not the look-ahead point). Obstacles are discs
(``circles``: rows ``(cx, cy, R)`` [m]) and convex polygons (``polygons``: each (M, 2)
vertices [m], counter-clockwise). The arena is the box ``[xmin, xmax] x [ymin, ymax]`` [m]
that holds every body, or None.

Clearances are distances between surfaces [m]: ``|r_i - r_j| - rho_i - rho_j`` for two bodies,
``d(r_i, obstacle) - rho_i`` for a body and an obstacle (``d`` the Euclidean distance to the
obstacle's set, negative inside it), the distance from the body's edge to a wall for the arena.
A clearance below zero is an overlap (a contact).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np


@dataclasses.dataclass(frozen=True)
class Scene:
    """What a run's bodies can hit.

    radius: (N,) body radii [m]; circles: (K, 3) disc obstacles ``(cx, cy, R)`` [m];
    polygons: convex polygon obstacles, each (M, 2) counter-clockwise vertices [m];
    arena: (4,) ``(xmin, xmax, ymin, ymax)`` [m] or None.
    """

    radius: np.ndarray
    circles: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    polygons: tuple = ()
    arena: np.ndarray | None = None

    @property
    def n_obstacles(self) -> int:
        return len(self.circles) + len(self.polygons)

    def to_json(self) -> str:
        """The scene as JSON text (for a result file's attributes)."""
        return json.dumps({
            "radius": np.asarray(self.radius, float).tolist(),
            "circles": np.asarray(self.circles, float).reshape(-1, 3).tolist(),
            "polygons": [np.asarray(p, float).tolist() for p in self.polygons],
            "arena": None if self.arena is None else np.asarray(self.arena, float).tolist(),
        })

    @classmethod
    def from_json(cls, text: str) -> Scene:
        d = json.loads(text)
        return cls(
            radius=np.asarray(d["radius"], float),
            circles=np.asarray(d["circles"], float).reshape(-1, 3),
            polygons=tuple(np.asarray(p, float).reshape(-1, 2) for p in d["polygons"]),
            arena=None if d["arena"] is None else np.asarray(d["arena"], float),
        )


def polygon_is_convex(vertices: np.ndarray) -> bool:
    """True when the vertices (M >= 3, 2) make a strictly convex polygon (either orientation)."""
    v = np.asarray(vertices, float)
    if len(v) < 3:
        return False
    e = np.roll(v, -1, axis=0) - v
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    if not (np.all(cross > 0) or np.all(cross < 0)):
        return False
    # a star polygon turns the same way at every vertex but winds more than once
    turns = np.arctan2(cross, np.sum(e * np.roll(e, -1, axis=0), axis=1))
    return bool(abs(abs(turns.sum()) - 2 * np.pi) < 1e-6)


def counter_clockwise(vertices: np.ndarray) -> np.ndarray:
    """The vertices (M, 2) in counter-clockwise order."""
    v = np.asarray(vertices, float)
    area2 = np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
    return v if area2 > 0 else v[::-1].copy()


def polygon_distance(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Signed distance [m] from points (..., 2) to a convex polygon (M, 2): > 0 outside,
    < 0 inside (minus the distance to the nearest edge)."""
    p = np.asarray(points, float)
    v = counter_clockwise(vertices)
    a, b = v, np.roll(v, -1, axis=0)  # edges a -> b, (M, 2)
    ab = b - a
    ap = p[..., None, :] - a  # (..., M, 2)
    s = np.clip(np.sum(ap * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
    near = a + s[..., None] * ab
    dist = np.min(np.linalg.norm(p[..., None, :] - near, axis=-1), axis=-1)
    # inside: left of every counter-clockwise edge
    cross = ab[:, 0] * ap[..., 1] - ab[:, 1] * ap[..., 0]
    inside = np.all(cross > 0, axis=-1)
    return np.where(inside, -dist, dist)


def obstacle_clearances(positions: np.ndarray, scene: Scene) -> np.ndarray:
    """Clearance [m] of every body to every obstacle: (..., N, K) for positions (..., N, 2),
    discs first, then polygons."""
    p = np.asarray(positions, float)
    rho = np.asarray(scene.radius, float)
    cols = []
    for cx, cy, r in np.asarray(scene.circles, float).reshape(-1, 3):
        cols.append(np.linalg.norm(p - np.array([cx, cy]), axis=-1) - r - rho)
    for poly in scene.polygons:
        cols.append(polygon_distance(p, poly) - rho)
    if not cols:
        return np.zeros(p.shape[:-1] + (0,))
    return np.stack(cols, axis=-1)


def wall_clearances(positions: np.ndarray, scene: Scene) -> np.ndarray:
    """Clearance [m] of every body to the four walls (xmin, xmax, ymin, ymax): (..., N, 4);
    (..., N, 0) without an arena."""
    p = np.asarray(positions, float)
    if scene.arena is None:
        return np.zeros(p.shape[:-1] + (0,))
    x0, x1, y0, y1 = np.asarray(scene.arena, float)
    rho = np.asarray(scene.radius, float)
    x, y = p[..., 0], p[..., 1]
    return np.stack([x - x0 - rho, x1 - x - rho, y - y0 - rho, y1 - y - rho], axis=-1)


#: up to this many bodies the pairs are compared all at once (N (N - 1) / 2 distances); above,
#: a k-d tree finds the candidates (and SciPy's spatial module, 0.3 s to import, is loaded)
DENSE_MAX_N = 256


def overlapping_pairs(positions: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Pairs (P, 2) of bodies i < j that overlap (clearance < 0), positions (N, 2), sorted by
    i then j; above :data:`DENSE_MAX_N` bodies a k-d tree finds the candidates, so large
    swarms are cheap."""
    p = np.asarray(positions, float)
    rho = np.asarray(radius, float)
    if len(p) < 2:
        return np.zeros((0, 2), int)
    if len(p) <= DENSE_MAX_N:
        i, j = np.triu_indices(len(p), 1)
        d = np.linalg.norm(p[i] - p[j], axis=1)
        hit = d < rho[i] + rho[j]
        return np.stack([i[hit], j[hit]], axis=1)
    from scipy.spatial import cKDTree

    cand = cKDTree(p).query_pairs(2.0 * float(rho.max()), output_type="ndarray")
    if not len(cand):
        return np.zeros((0, 2), int)
    i, j = cand[:, 0], cand[:, 1]
    d = np.linalg.norm(p[i] - p[j], axis=1)
    hit = cand[d < rho[i] + rho[j]]
    return np.sort(hit, axis=1)


def pair_clearances(positions: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Clearance [m] of every pair of bodies i < j: (..., N (N - 1) / 2), in the order of
    ``np.triu_indices(N, 1)``."""
    p = np.asarray(positions, float)
    n = p.shape[-2]
    i, j = np.triu_indices(n, 1)
    rho = np.asarray(radius, float)
    return np.linalg.norm(p[..., i, :] - p[..., j, :], axis=-1) - rho[i] - rho[j]


def closest_pair(positions: np.ndarray, radius: np.ndarray) -> tuple[float, float]:
    """The smallest clearance [m] and the smallest centre distance [m] over the pairs of
    bodies at positions (N, 2) with radii (N,): ``(inf, inf)`` for fewer than two bodies.

    A k-d tree finds each body's nearest neighbour; with unequal radii the pairs whose centres
    are closer than the nearest pair's clearance plus twice the largest radius are checked too
    (a pair farther apart cannot have a smaller clearance). O(N log N), no N x N array.
    """
    from scipy.spatial import cKDTree

    p = np.asarray(positions, float)
    rho = np.asarray(radius, float)
    n = len(p)
    if n < 2:
        return float("inf"), float("inf")
    tree = cKDTree(p)
    d, idx = tree.query(p, k=2)
    own = np.arange(n)
    # coincident centres: the query may list the other body first
    j = np.where(idx[:, 1] == own, idx[:, 0], idx[:, 1])
    d_min = float(d[:, 1].min())
    c_near = float(np.min(d[:, 1] - rho - rho[j]))
    if float(rho.max()) == float(rho.min()):
        return c_near, d_min
    cand = tree.query_pairs(c_near + 2.0 * float(rho.max()), output_type="ndarray")
    if not len(cand):
        return c_near, d_min
    a, b = cand[:, 0], cand[:, 1]
    c = np.linalg.norm(p[a] - p[b], axis=1) - rho[a] - rho[b]
    return min(c_near, float(c.min())), d_min


def scene_from_attrs(attrs) -> Scene | None:
    """The Scene stored as JSON under ``"scene"`` in a mapping (a result dataset's
    attributes), or None when there is none (a result file of an earlier version)."""
    text = attrs.get("scene")
    return None if not text else Scene.from_json(str(text))
