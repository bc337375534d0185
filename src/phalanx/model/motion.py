"""Moving formations (formation maneuvering) and leader-follower formations.

A reference motion moves the target shape: the centroid c(t) [m] and the shape's rotation
phi(t) [rad] give every robot's reference point

    p*_i(t) = c(t) + R(phi(t)) q_i,                                                  (M1)

with q_i (N, 2) [m] the target points about their centroid and R the rotation matrix. Three
motions (:class:`Motion`, ``kind``):

- ``velocity``: c = c_0 + v t, phi = omega t (``velocity`` v [m/s], ``rotation_rate`` omega
  [rad/s], ``start`` c_0 [m]);
- ``circle``: c = center + r (cos(2 pi t / T), sin(2 pi t / T)), phi = 0 (``center``,
  ``radius`` r [m], ``period`` T [s]);
- ``waypoints``: c moves along the polyline through ``points`` at ``speed`` [m/s] and stops
  at its end; phi = 0.

The controllers of phalanx drive the look-ahead point towards the velocity z' = -f, f being
the formation signal ((24)-(28): e' = z' + f). :class:`MovingFormation` replaces the
formation gradient f of the shape by

    f~_i = f_i + k (z_i - p*_i) - p*'_i                 (robot i knows the reference)   (M2)
    f~_i = f_i - sum_j a_ij z'_j                       (a follower)                    (M3)

and its rate f~' = f' + k (z' - p*') - p*'' for an informed robot, f~' = f' for a follower
(it measures its neighbours' velocities, not their accelerations). (M2) is velocity
feed-forward of the reference with a proportional tracking term of gain k [1/s], the
formation maneuvering law of Cai and de Queiroz (rigid-graph maneuvering, 2015) written on
the look-ahead point; with it the errors (24)-(25) of feedback linearization (28) and the
adaptive controller become the tracking errors z - p* of a moving target, and both track
it without a lag (their design makes e'' + k1 e' + k2 e = 0 for any signal f). (M3) is the
velocity consensus of leader-follower flocking (Olfati-Saber, IEEE TAC 2006): a follower
moves with the mean velocity of its neighbours in the formation graph (a_ij = 1 / deg_i on
the graph's edges) and keeps the shape from the gradient alone. The kinematic, PD and SMC
baselines read f with their own gain (z'_ref = -k_f f, F = -k_p f - ...), so they track a
moving reference with a lag proportional to its speed; that is their law, not changed here.

Leaders (``[formation] leaders``): only they know the reference ((M2)); everyone else is a
follower ((M3)). Without leaders every robot knows it. The potential recorded is the shape's
F plus the tracking potential k/2 sum_(informed i) |z_i - p*_i|^2 [m^2/s].

Shapes: z, zdot (N, 2) [m], [m/s]; t a scalar [s]. Everything is JAX and differentiable in
z, zdot and the leaves; the waypoint path is piecewise linear, so c'(t) jumps at its corners.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

MOTIONS = ("velocity", "circle", "waypoints")


@dataclasses.dataclass(frozen=True)
class Motion:
    """A reference motion of the centroid and the shape's orientation (a pytree).

    kind (static): ``velocity``, ``circle`` or ``waypoints``. Leaves: origin (2,) [m] (c_0,
    or the circle's center), velocity (2,) [m/s], rotation_rate () [rad/s], radius () [m],
    period () [s], points (K, 2) [m] (the waypoints; (1, 2) otherwise), speed () [m/s].
    """

    kind: str
    origin: Array
    velocity: Array
    rotation_rate: Array
    radius: Array
    period: Array
    points: Array
    speed: Array

    def at(self, t: Array) -> tuple[Array, Array, Array, Array, Array, Array]:
        """(c (2,), c' (2,), c'' (2,), phi (), phi' (), phi'' ()) at time t [s]."""
        t = jnp.asarray(t, self.origin.dtype)
        zero = jnp.zeros((), t.dtype)
        zeros2 = jnp.zeros(2, t.dtype)
        if self.kind == "velocity":
            c = self.origin + self.velocity * t
            return c, self.velocity, zeros2, self.rotation_rate * t, self.rotation_rate, zero
        if self.kind == "circle":
            w = 2.0 * jnp.pi / self.period
            a = w * t
            u = jnp.stack([jnp.cos(a), jnp.sin(a)])
            du = jnp.stack([-jnp.sin(a), jnp.cos(a)])
            c = self.origin + self.radius * u
            return c, self.radius * w * du, -self.radius * w * w * u, zero, zero, zero
        # waypoints: arc length s = speed t along the polyline, clipped at its end
        seg = self.points[1:] - self.points[:-1]  # (K - 1, 2)
        length = jnp.linalg.norm(seg, axis=1)
        ends = jnp.cumsum(length)
        s = jnp.minimum(self.speed * t, ends[-1])
        k = jnp.clip(jnp.searchsorted(ends, s, side="right"), 0, seg.shape[0] - 1)
        start = ends[k] - length[k]
        tangent = seg[k] / length[k]
        c = self.points[k] + (s - start) * tangent
        moving = (self.speed * t < ends[-1]).astype(t.dtype)
        return c, moving * self.speed * tangent, zeros2, zero, zero, zero

    def path(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The centroid (T, 2) [m] and orientation (T,) [rad] at the times t (T,) [s]."""
        c, _, _, phi, _, _ = jax.vmap(self.at)(jnp.asarray(t, self.origin.dtype))
        return np.asarray(c), np.asarray(phi)


jax.tree_util.register_dataclass(
    Motion,
    data_fields=["origin", "velocity", "rotation_rate", "radius", "period", "points", "speed"],
    meta_fields=["kind"],
)


def motion(kind: str, *, origin=(0.0, 0.0), velocity=(0.0, 0.0), rotation_rate=0.0,
           radius=1.0, period=1.0, points=None, speed=0.0, dtype=jnp.float64) -> Motion:
    """A :class:`Motion` from host values (see its fields for the units).

    Raises ValueError for an unknown kind or fewer than two distinct waypoints.
    """
    if kind not in MOTIONS:
        raise ValueError(f"motion kind {kind!r}: use one of {MOTIONS}")
    pts = np.zeros((2, 2)) if points is None else np.asarray(points, float)
    if kind == "waypoints" and (pts.ndim != 2 or pts.shape[0] < 2
                                or np.any(np.linalg.norm(np.diff(pts, axis=0), axis=1) == 0)):
        raise ValueError("a waypoint path needs at least two points, each differing from the "
                         "one before")
    if kind != "waypoints":
        pts = np.array([[0.0, 0.0], [1.0, 0.0]])

    def a(x):
        return jnp.asarray(np.asarray(x, float), dtype)

    return Motion(kind, a(origin), a(velocity), a(rotation_rate), a(radius), a(period), a(pts),
                  a(speed))


def _rot(phi: Array) -> Array:
    c, s = jnp.cos(phi), jnp.sin(phi)
    return jnp.array([[c, -s], [s, c]])


def reference_points(mot: Motion, offsets: Array, t: Array) -> tuple[Array, Array, Array]:
    """p*, p*', p*'' (N, 2) each at time t: (M1) and its derivatives.

    offsets: q (N, 2) [m], the target points about their centroid.
    """
    c, dc, ddc, phi, dphi, ddphi = mot.at(t)
    rq = offsets @ _rot(phi).T  # R q_i
    jrq = jnp.stack([-rq[:, 1], rq[:, 0]], axis=1)  # J R q_i, J the rotation by +90 degrees
    p = c + rq
    dp = dc + dphi * jrq
    ddp = ddc + ddphi * jrq - dphi * dphi * rq
    return p, dp, ddp


@dataclasses.dataclass(frozen=True)
class MovingFormation:
    """A formation whose target moves: (M2) for informed robots, (M3) for followers.

    base: the shape's formation (any of :mod:`phalanx.model.formations`, obstacle terms or a
    :class:`~phalanx.model.schedule.ScheduledFormation` included); motion: :class:`Motion`;
    offsets: q (N, 2) [m]; gain: k () [1/s]; informed: (N,) 1 for a robot that knows the
    reference, 0 for a follower; follow: (N, N) a_ij, the rows of followers the graph's
    edges over the degree (rows of informed robots 0).
    """

    base: object
    motion: Motion
    offsets: Array
    gain: Array
    informed: Array
    follow: Array

    @property
    def n(self) -> int:
        return self.base.n

    def _base_at(self, name: str, t, *args):
        if hasattr(self.base, name + "_at"):
            return getattr(self.base, name + "_at")(t, *args)
        return getattr(self.base, name)(*args)

    def reference(self, t: Array) -> tuple[Array, Array, Array]:
        """p*, p*', p*'' (N, 2) at time t [s] (:func:`reference_points`)."""
        return reference_points(self.motion, self.offsets, t)

    def potential_at(self, t: Array, z: Array) -> Array:
        """The shape's F at time t plus k/2 sum_(informed i) |z_i - p*_i|^2."""
        p, _, _ = self.reference(t)
        track = 0.5 * self.gain * jnp.sum(self.informed * jnp.sum((z - p) ** 2, axis=1))
        return self._base_at("potential", t, z) + track

    def gradient_rate_at(self, t: Array, z: Array, zdot: Array) -> tuple[Array, Array]:
        """(f~, f~') (N, 2) each: (M2) for informed robots, (M3) for followers."""
        f, fdot = self._base_at("gradient_rate", t, z, zdot)
        p, dp, ddp = self.reference(t)
        lead = self.gain * (z - p) - dp
        dlead = self.gain * (zdot - dp) - ddp
        follow = -(self.follow @ zdot)
        w = self.informed[:, None]
        return f + w * lead + (1.0 - w) * follow, fdot + w * dlead

    # --- without a time: the shape ---------------------------------------------------

    def potential(self, z: Array) -> Array:
        """The shape's F (no tracking term): what figures and shape metrics read."""
        return self.base.potential(z)

    def gradient(self, z: Array) -> Array:
        return self.base.gradient(z)

    def gradient_rate(self, z: Array, zdot: Array) -> tuple[Array, Array]:
        return self.base.gradient_rate(z, zdot)

    def shape_pairs(self):
        return self.base.shape_pairs()

    @property
    def target_distance(self):
        return self.base.target_distance

    def segment_pairs(self) -> list:
        """The base's segments' pairs (one segment unless the base has a schedule)."""
        if hasattr(self.base, "segment_pairs"):
            return self.base.segment_pairs()
        return [self.base.shape_pairs()]

    def start_times(self) -> np.ndarray:
        if hasattr(self.base, "start_times"):
            return self.base.start_times()
        return np.zeros(1)


jax.tree_util.register_dataclass(
    MovingFormation, data_fields=["base", "motion", "offsets", "gain", "informed", "follow"],
    meta_fields=[],
)


def follower_weights(adjacency: np.ndarray, informed: np.ndarray) -> np.ndarray:
    """a_ij (N, N): each follower's graph edges over its degree; informed robots' rows 0.

    adjacency: (N, N) the formation graph's edge weights (> 0 on an edge), informed (N,)
    bool. Raises ValueError naming a follower with no neighbour.
    """
    a = (np.asarray(adjacency, float) > 0).astype(float)
    np.fill_diagonal(a, 0.0)
    deg = a.sum(axis=1)
    out = np.zeros_like(a)
    for i in range(a.shape[0]):
        if informed[i]:
            continue
        if deg[i] == 0:
            raise ValueError(f"robot {i + 1} follows but has no neighbour in the formation graph")
        out[i] = a[i] / deg[i]
    return out


def moving_formation(base, mot: Motion, target_points: np.ndarray, *, gain: float = 1.0,
                     leaders=None, adjacency: np.ndarray | None = None,
                     dtype=jnp.float64) -> MovingFormation:
    """A :class:`MovingFormation` from host values.

    target_points: (N, 2) [m] the shape (its centroid is removed: q_i); leaders: 0-based
    indices of the robots that know the reference, None for all; adjacency: (N, N) the
    formation graph (needed with leaders: the followers' neighbours).
    """
    pts = np.asarray(target_points, float)
    n = pts.shape[0]
    informed = np.ones(n, bool)
    if leaders is not None:
        informed = np.zeros(n, bool)
        informed[np.asarray(leaders, int)] = True
    follow = np.zeros((n, n))
    if not informed.all():
        if adjacency is None:
            raise ValueError("followers need the formation graph (adjacency)")
        follow = follower_weights(adjacency, informed)

    def a(x):
        return jnp.asarray(np.asarray(x, float), dtype)

    return MovingFormation(base, mot, a(pts - pts.mean(axis=0)), a(gain), a(informed), a(follow))
