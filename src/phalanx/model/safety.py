"""Control barrier functions for the look-ahead points, and the exact QP that applies them.

Bodies and the look-ahead point. Robot i's body is a disc of radius rho_i about its axle
centre r_i; its look-ahead point z_i = r_i + L_i (cos theta_i, sin theta_i) (10) is L_i from
r_i, so the disc of radius rho_i + L_i about z_i covers the body. The barriers keep those
discs apart (a conservative footprint, as the Robotarium's certificates do for their
look-ahead points), with an extra ``margin`` [m]:

    pair i, j:   h = |z_i - z_j|^2 - D_ij^2,     D_ij = rho_i + L_i + rho_j + L_j + margin
    disc (c, R): h = |z_i - c|^2 - D_i^2,        D_i  = R + rho_i + L_i + margin
    polygon P:   h = s |s| - D_i^2,              s the signed distance of z_i to P
                                                 (D_i = rho_i + L_i + margin)
    wall x_min:  h = z_i,x - x_min - D_i         (and x_max, y_min, y_max alike)

Dynamic form (any controller). z'' = Gamma(theta) u + b(theta, v, omega) (12) is fully
actuated, so each h has relative degree two in u; the exponential CBF condition with both
roots at -gamma (Nguyen & Sreenath, "Exponential control barrier functions for enforcing
high relative-degree safety-critical constraints", ACC 2016)

    h'' + 2 gamma h' + gamma^2 h >= 0                                                   (C)

keeps h >= 0 for all time when it holds and h(0) >= 0, h'(0) + gamma h(0) >= 0. With a
z-space acceleration a_i = z_i'', (C) is linear in a: for a pair,
h'' = 2 |z'_ij|^2 + 2 z_ij . (a_i - a_j), and each robot takes half of it (the
decentralised split of the Robotarium's certificates: both halves together give (C)):

    z_ij . a_i >= -(2 |z'_ij|^2 + 2 gamma h' + gamma^2 h) / 4.

Obstacles and walls are a robot's alone (no split). The actuator limits are half-planes in
a too (u = Gamma^{-1} (a - b) is affine in a): |F| <= F_max, |tau| <= tau_max and each
wheel torque inside the motor's speed-torque envelope at the measured wheel speed
(:mod:`phalanx.model.actuators`).

Sampled form (any controller; robots with wheels and a wheel speed limit, the ``sampled``
loop). The dynamic form plans a constant z'' over the control period dt, but a held torque
drives a motor-limited robot's wheels to +-w_max within milliseconds (a Burger's motors give
about 80 m/s^2), so that plan is not what the plant does. This form plans the look-ahead
velocity at the END of the hold instead, x = z'(t + dt), and commands the constant (F, tau)
that ramps (v, omega) linearly to it:

    x = Gamma_m nu+,  Gamma_m = [e(theta_m), L e_perp(theta_m)],  theta_m = theta + omega dt / 2,
    F = m (e_m . x - v) / dt,   tau = J (e_perp,m . x / L - omega) / dt,

under which the look-ahead point moves by dz = (dt / 2) (q0 + x) + O(dt^3),
q0 = Gamma_m (v, omega). Each barrier row g . z' >= b of the kinematic form, taken with the
class-K gain gamma_c = (1 - exp(-gamma dt)) / dt (pairs split in half as there), must hold
for the hold's mean velocity and for the end velocity:

    g . x >= b + max(0, b - g . q0).

Every h is convex in z (pairs, discs, polygons from outside) or affine (walls), so
h(z + dz) >= h(z) + grad h . dz, and the mean-velocity row gives the discrete-time CBF
condition h_{k+1} >= exp(-gamma dt) h_k; the end-velocity row keeps the next period's
starting velocity admissible (no alternating fast approach). Actuator rows (affine in x):
|w+| <= w_max for both wheels' end speeds; each wheel torque of the ramp inside the motor's
envelope at both ends of the ramp (the envelope is concave in w, so both ends bound the
whole ramp): tau_w <= tau_s min(1, 1 - w / w_max), tau_w >= -tau_s min(1, 1 + w / w_max)
at w = w0 (a constant bound) and at w = w+ (affine in x); |F| <= F_max, |tau| <= tau_max.
The nominal end velocity is the controller's intent x0 = q0 + dt a_nom, a_nom = Gamma u_nom + b
(the dynamic form's cost |a - a_nom|^2 with a the hold's mean z''). When every barrier row
holds at all four corners of the wheel-speed box (no admissible velocity can break a
barrier within the period) u_nom passes unchanged.

Kinematic form (the kinematic baseline, whose command is a look-ahead velocity z'): the
first-order condition h' >= -gamma h, per pair z_ij . z'_i >= -gamma h / 4 (half), as the
Robotarium's single-integrator barrier certificates (which use gamma h^3).

Deadlock (``swerve`` > 0, off by default). Two robots that drive at each other, or a robot
that drives at a neighbour standing on its path, can stop each other for good: the least
change of a nominal that points straight at a neighbour is to stop, and nothing turns the
robot aside. With ``swerve`` = k the nominal of each robot gets a sideways part before its
QP is solved: for every pair row the nominal breaks (g . x_nom < b), k times the speed (or
acceleration) by which it breaks it, directed to the robot's right of the line to the
neighbour,

    x_nom += k sum_j max(0, b_j - g_j . x_nom) / |g_j| R(-g_j / |g_j|),   R(t) = (t_y, -t_x),

so two robots meeting head-on both sidestep to their right (they pass as traffic does), and
a robot blocked by a standing one goes round it (the rule of the right hand; perturbing the
nominal to leave a deadlock is the resolution of Grover, Liu and Sycara, "Deadlock analysis
and resolution for multi-robot systems", WAFR 2020). A nominal that breaks no pair row is not
changed (the filter stays minimally invasive where that is safe), and the constraints are
the same rows: the barriers hold as without it.

The minimally invasive input minimises |a - a_nom|^2 (dynamic) or |z' - z'_nom|^2
(kinematic) over each robot's half-planes: a QP in two variables, solved exactly
(:func:`solve_qp2`): the nominal if it is feasible, else the nearest point of the feasible
interval of each constraint's line (the optimum of a strictly convex QP in the plane lies on
one of them), the feasible candidate of least cost. When no candidate is feasible the one of
least worst violation is used and the robot's step is marked infeasible.

Shapes: N robots, K constraints per robot; z, z' (N, 2) [m, m/s]; rows g (K, 2), bounds
b (K,) for g . x >= b. Only measured data enter (the filter sees what the controller sees).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from phalanx.model.actuators import motor_torque_bounds, wheel_speeds

FORMS = ("dynamic", "kinematic", "sampled")


def _unit_rows(g: Array, b: Array, dtype) -> tuple[Array, Array, Array, Array]:
    """Rows g . x >= b (K, 2), (K,) scaled to |g| = 1: (on, gn, bn, tol), ``on`` false for a
    zero or unbounded row (made 0 . x >= -1, never active), ``tol`` the feasibility tolerance
    of each row (relative to its bound)."""
    eps = jnp.asarray(1e3 * np.finfo(dtype).eps, dtype)
    nrm = jnp.sqrt(jnp.sum(g * g, axis=1))
    on = (nrm > 0) & jnp.isfinite(b)
    inv = jnp.where(on, 1.0 / jnp.where(on, nrm, 1.0), 0.0)
    bn = jnp.where(on, b * inv, -1.0)
    return on, g * inv[:, None], bn, eps * (1.0 + jnp.abs(bn))


def solve_qp2(x0: Array, g: Array, b: Array) -> tuple[Array, Array]:
    """argmin |x - x0|^2 subject to g x >= b, in the plane, exactly.

    With the rows normalised (|g_k| = 1), x0 is the answer when it satisfies every row.
    Otherwise the answer lies on the boundary of the feasible polygon, so on some row's
    line, inside that line's feasible interval: on line k, x = p_k + t d_k (p_k the
    projection of x0, d_k the line's direction), each other row j bounds t from one side
    (c_kj t >= r_kj, c_kj = g_j . d_k, r_kj = b_j - g_j . p_k; parallel rows bound nothing,
    or empty the line), and the point of the interval [lo_k, hi_k] nearest x0 is
    t = clip(0, lo_k, hi_k), at the cost (b_k - g_k . x0)^2 + t^2. The answer is the
    feasible candidate of least cost: O(K^2) work for K rows, where enumerating every
    active pair is O(K^3) (the candidates' feasibility is checked against every row, with
    the same tolerance).

    Parameters
    ----------
    x0 : Array, shape (2,)
        The nominal point.
    g : Array, shape (K, 2)
        Constraint rows (zero rows are inactive).
    b : Array, shape (K,)
        Bounds (-inf for an inactive row).

    Returns
    -------
    x : Array, shape (2,)
        The optimum; when the constraints have no common point, the point of least worst
        (normalised) violation among x0, each line's candidate and the ends of each line's
        interval (its intersections with the two rows that bound it).
    feasible : Array, shape () bool
    """
    on, gn, bn, tol = _unit_rows(g, b, x0.dtype)
    # by components, not matmuls: the K x K products stay elementwise and fuse (XLA:CPU)
    gx, gy = gn[:, 0], gn[:, 1]
    s0 = gx * x0[0] + gy * x0[1] - bn  # (K,) the slack of x0
    ok0 = jnp.all(s0 >= -tol)
    px, py = x0[0] - s0 * gx, x0[1] - s0 * gy  # projections on the lines
    dx, dy = -gy, gx  # the lines' directions
    c = dx[:, None] * gx[None, :] + dy[:, None] * gy[None, :]  # (K, K): row j along line k
    r = bn[None, :] - (px[:, None] * gx[None, :] + py[:, None] * gy[None, :])
    par = jnp.abs(c) <= 1e-9
    q = r / jnp.where(par, 1.0, c)
    lo = jnp.max(jnp.where(~par & (c > 0), q, -jnp.inf), axis=1)
    hi = jnp.min(jnp.where(~par & (c < 0), q, jnp.inf), axis=1)
    t = jnp.clip(0.0, lo, hi)
    ends = jnp.stack([t, jnp.where(jnp.isfinite(lo), lo, t), jnp.where(jnp.isfinite(hi), hi, t)])
    cx, cy = px[None] + ends * dx[None], py[None] + ends * dy[None]  # (3, K): nearest, both ends
    worst = jnp.max(bn - cx[..., None] * gx - cy[..., None] * gy - tol, axis=-1)  # (3, K)
    ok = on & (worst[0] <= 0)
    best = jnp.argmin(jnp.where(ok, s0 * s0 + t * t, jnp.inf))
    any_ok = jnp.any(ok)
    flat = jnp.where(jnp.concatenate([on, on, on]), worst.reshape(-1), jnp.inf)
    fb = jnp.argmin(flat)
    use_x0 = jnp.max(-s0 - tol) <= flat[fb]
    fallback = jnp.where(use_x0, x0, jnp.stack([cx.reshape(-1)[fb], cy.reshape(-1)[fb]]))
    x = jnp.where(ok0, x0, jnp.where(any_ok, jnp.stack([cx[0, best], cy[0, best]]), fallback))
    return x, ok0 | any_ok


def solve_qp2_enumerated(x0: Array, g: Array, b: Array) -> tuple[Array, Array]:
    """:func:`solve_qp2` by enumerating every active set (x0, each row's projection, each
    pair's intersection; O(K^3)): the reference the tests hold it to. When no candidate is
    feasible, the candidate of least worst violation."""
    k = g.shape[0]
    on, gn, bn, tol = _unit_rows(g, b, x0.dtype)
    proj = x0 + (bn - gn @ x0)[:, None] * gn  # (K, 2)
    i, j = np.triu_indices(k, 1)
    gi, gj = gn[i], gn[j]
    det = gi[:, 0] * gj[:, 1] - gi[:, 1] * gj[:, 0]
    ok2 = on[i] & on[j] & (jnp.abs(det) > 1e-9)
    sdet = jnp.where(ok2, det, 1.0)
    xi = jnp.stack([(bn[i] * gj[:, 1] - bn[j] * gi[:, 1]) / sdet,
                    (gi[:, 0] * bn[j] - gj[:, 0] * bn[i]) / sdet], axis=1)
    cand = jnp.concatenate([x0[None], proj, xi], axis=0)
    valid = jnp.concatenate([jnp.ones((1,), bool), on, ok2])
    slack = cand @ gn.T - bn  # (C, K)
    worst = jnp.max(-slack - tol, axis=1)
    feasible = valid & (worst <= 0)
    cost = jnp.sum((cand - x0) ** 2, axis=1)
    best = jnp.argmin(jnp.where(feasible, cost, jnp.inf))
    fallback = jnp.argmin(jnp.where(valid, worst, jnp.inf))
    any_ok = jnp.any(feasible)
    return cand[jnp.where(any_ok, best, fallback)], any_ok


def _off_diagonal(x: Array) -> Array:
    """x (N, N, ...) without its diagonal: (N, N - 1, ...), row i holding the columns j != i
    in order (slices and reshapes only: no gather)."""
    n, rest = x.shape[0], x.shape[2:]
    flat = x.reshape((n * n,) + rest)[1:]
    return flat.reshape((n - 1, n + 1) + rest)[:, :n].reshape((n, n - 1) + rest)


def nearest(d2: Array, k: int) -> tuple[Array, Array]:
    """The k smallest entries of each row of d2 (N, M) (non-negative, +inf allowed):
    (-values, indices), (N, k) each, as ``jax.lax.top_k(-d2, k)`` gives them (ties to the
    lower index).

    XLA:CPU's top_k sorts, hundreds of times slower for the few neighbours a robot needs.
    Here each entry becomes one integer key, its float's bits (which order non-negative
    floats as integers) with the lowest bits replaced by its column, so that all keys of a
    row differ; k passes of a row minimum over the keys above the last one found give the
    columns, and the values are then read from d2 (exact). For wide rows (M > 8 k) the
    passes run over fewer keys: the row's minimum in each block of 4 columns, the k blocks
    of least minimum (which hold the k smallest keys: a block holding one of them has its
    minimum among the k least), and the passes over those 4 k keys.
    """
    n, m = d2.shape
    itype = jnp.int64 if d2.dtype == jnp.float64 else jnp.int32
    bits = max(1, int(np.ceil(np.log2(max(m, 2)))))
    low = (1 << bits) - 1
    key = jax.lax.bitcast_convert_type(d2, itype)
    key = (key & ~low) | jnp.arange(m, dtype=itype)[None, :]
    top = jnp.asarray(np.iinfo(itype).max, itype)

    def smallest(keys):  # the k least keys of each row, in order
        prev = jnp.full((n, 1), -1, itype)
        found = []
        for _ in range(k):
            prev = jnp.min(jnp.where(keys > prev, keys, top), axis=1, keepdims=True)
            found.append(prev[:, 0])
        return jnp.stack(found, 1)

    if m > 8 * k:
        b = 4
        nb = -(-m // b)
        blocks = jnp.pad(key, ((0, 0), (0, nb * b - m)), constant_values=top).reshape(n, nb, b)
        block = (smallest(jnp.min(blocks, axis=2)) & low) // b
        key = jnp.take_along_axis(blocks, block[:, :, None], axis=1).reshape(n, k * b)
    idx = (smallest(key) & low).astype(jnp.int32)
    return -jnp.take_along_axis(d2, idx, axis=1), idx


def solve_all(x0: Array, g: Array, b: Array) -> tuple[Array, Array]:
    """:func:`solve_qp2` for every robot: x0 (N, 2), g (N, K, 2), b (N, K) -> x (N, 2),
    feasible (N,). When every nominal point already satisfies its rows (the usual case) the
    QPs are skipped (a branch: under ``jax.vmap`` both sides run)."""
    if g.shape[1] == 0:
        return x0, jnp.ones(x0.shape[:1], bool)
    tol = 1e3 * np.finfo(x0.dtype).eps * (1.0 + jnp.abs(b))
    safe = jnp.all(jnp.where(jnp.isfinite(b), jnp.sum(g * x0[:, None, :], -1) >= b - tol, True))
    return jax.lax.cond(safe, lambda: (x0, jnp.ones(x0.shape[:1], bool)),
                        lambda: jax.vmap(solve_qp2)(x0, g, b))


def pad_polygons(polygons, dtype) -> Array:
    """Convex polygons (counter-clockwise vertices) as one (P, M, 2) array, each padded by
    repeating its last vertex (a zero-length edge changes no distance)."""
    if not polygons:
        return jnp.zeros((0, 3, 2), dtype)
    m = max(len(p) for p in polygons)
    out = np.stack([np.concatenate([p, np.repeat(p[-1:], m - len(p), 0)]) for p in polygons])
    return jnp.asarray(out, dtype)


def polygon_nearest(z: Array, verts: Array) -> tuple[Array, Array, Array]:
    """Signed distance s, outward unit normal n and edge flag of point z (2,) to a convex
    polygon verts (M, 2) (counter-clockwise): s > 0 outside; n = (z - p) / |z - p| outside
    (p the nearest boundary point), pointing out of the polygon inside; edge: the nearest
    point is inside an edge (not a vertex)."""
    a = verts
    bb = jnp.roll(verts, -1, axis=0)
    ab = bb - a
    l2 = jnp.sum(ab * ab, axis=1)
    s = jnp.clip(jnp.sum((z - a) * ab, axis=1) / jnp.where(l2 > 0, l2, 1.0), 0.0, 1.0)
    near = a + s[:, None] * ab
    d = jnp.sqrt(jnp.sum((z - near) ** 2, axis=1))
    d = jnp.where(l2 > 0, d, jnp.inf)  # the padding's zero-length edges
    k = jnp.argmin(d)
    cross = ab[:, 0] * (z - a)[:, 1] - ab[:, 1] * (z - a)[:, 0]
    inside = jnp.all(jnp.where(l2 > 0, cross > 0, True))
    dist = d[k]
    diff = z - near[k]
    safe = jnp.where(dist > 0, dist, 1.0)
    # the edge's outward normal (counter-clockwise: right of the edge direction)
    e = ab[k] / jnp.sqrt(jnp.where(l2[k] > 0, l2[k], 1.0))
    edge_normal = jnp.stack([e[1], -e[0]])
    n = jnp.where(inside | (dist == 0), edge_normal, diff / safe)
    edge = (s[k] > 0) & (s[k] < 1)
    return jnp.where(inside, -dist, dist), n, edge


@dataclasses.dataclass(frozen=True)
class CBFFilter:
    """The safety filter's data (a pytree; arrays per robot (N,), obstacles, arena).

    gamma [1/s], margin [m], range_m [m]: see the module docstring; radius, L, m, J: (N,)
    body radii [m], look-ahead distances [m], the filter's model mass [kg] and inertia [kg
    m^2]; circles (K, 3) ``(cx, cy, R)`` [m]; polygons (P, M, 2) counter-clockwise vertices
    [m]; arena (4,) ``(xmin, xmax, ymin, ymax)`` [m] (+-inf: none); force_limit,
    torque_limit, wheel_radius, track, wheel_torque_limit, max_wheel_speed: (N,) the
    actuator limits (:class:`~phalanx.model.actuators.Actuators`; inf: none, wheel_radius 0:
    no wheels). Static: form, ``dynamic``, ``sampled`` or ``kinematic``; neighbors, the
    robots constrained per robot (the nearest; all others when N - 1 <= neighbors); swerve,
    the deadlock gain of the module docstring (0: off); walls, box_limits, wheel_limits:
    whether the arena, the F/tau limits and the wheel limits give rows at all (the QP's cost
    grows as the cube of its rows, so rows that can never act are left out).
    """

    gamma: Array
    margin: Array
    range_m: Array
    radius: Array
    L: Array
    m: Array
    J: Array
    circles: Array
    polygons: Array
    arena: Array
    force_limit: Array
    torque_limit: Array
    wheel_radius: Array
    track: Array
    wheel_torque_limit: Array
    max_wheel_speed: Array
    form: str = "dynamic"
    neighbors: int = 6
    swerve: float = 0.0
    walls: bool = True
    box_limits: bool = True
    wheel_limits: bool = True

    @property
    def n(self) -> int:
        return self.radius.shape[0]

    @property
    def pair_rows(self) -> int:
        """How many of a robot's rows (the first ones) are pair rows."""
        if self.n < 2:
            return 0
        return self.n - 1 if self.n - 1 <= self.neighbors else self.neighbors

    def swerved(self, x: Array, g: Array, b: Array) -> Array:
        """The nominal x (N, 2) with the sideways part of the module docstring (``swerve``);
        g (N, K, 2), b (N, K) the rows, pair rows first. x itself when ``swerve`` is 0."""
        kp = self.pair_rows
        if self.swerve == 0.0 or kp == 0:
            return x
        gp, bp = g[:, :kp], b[:, :kp]
        n = jnp.sqrt(jnp.sum(gp * gp, -1))
        on = jnp.isfinite(bp) & (n > 0.0)
        safe_n = jnp.where(on, n, 1.0)
        short = jnp.where(on, jnp.maximum(bp - jnp.sum(gp * x[:, None, :], -1), 0.0), 0.0)
        t = -gp / safe_n[..., None]  # towards the neighbour
        right = jnp.stack([t[..., 1], -t[..., 0]], -1)
        return x + self.swerve * jnp.sum((short / safe_n)[..., None] * right, 1)

    # --- barrier rows shared by both forms -----------------------------------------

    def _pairs(self, z: Array, zdot: Array):
        """Nearest neighbours of each robot: (idx (N, k), in range (N, k), n_ij (N, k, 2),
        z'_ij (N, k, 2), h (N, k))."""
        n = self.n
        reach = self.radius + self.L
        if n - 1 <= self.neighbors:  # every other robot: (N, N - 1), the diagonal left out
            nij = _off_diagonal(z[:, None, :] - z[None, :, :])
            vij = _off_diagonal(zdot[:, None, :] - zdot[None, :, :])
            d2 = jnp.sum(nij * nij, axis=-1)
            dij = _off_diagonal(reach[:, None] + reach[None, :]) + self.margin
            near = d2 <= self.range_m**2
            return None, near, nij, vij, d2 - dij**2
        diff = z[:, None, :] - z[None, :, :]
        d2 = jnp.sum(diff * diff, axis=-1)
        d2 = jnp.where(jnp.eye(n, dtype=bool), jnp.inf, d2)
        neg, idx = nearest(d2, self.neighbors)
        nij = z[:, None, :] - z[idx]
        vij = zdot[:, None, :] - zdot[idx]
        dij = reach[:, None] + reach[idx] + self.margin
        h = -neg - dij**2
        near = -neg <= self.range_m**2
        return idx, near, nij, vij, h

    def _disc_rows(self, z, zdot, dynamic: bool):
        """Rows for the disc obstacles: g (N, K, 2), b (N, K)."""
        c, rr = self.circles[:, :2], self.circles[:, 2]
        nvec = z[:, None, :] - c[None]
        dd = rr[None, :] + (self.radius + self.L + self.margin)[:, None]
        h = jnp.sum(nvec * nvec, -1) - dd**2
        hd = 2.0 * jnp.sum(nvec * zdot[:, None, :], -1)
        g = 2.0 * nvec
        if dynamic:
            b = -(2.0 * jnp.sum(zdot * zdot, -1)[:, None] + 2 * self.gamma * hd
                  + self.gamma**2 * h)
        else:
            b = -self.gamma * h
        return g, b

    def _polygon_rows(self, z, zdot, dynamic: bool):
        """Rows for the polygon obstacles: g (N, P, 2), b (N, P)."""
        s, nrm, edge = jax.vmap(lambda zi: jax.vmap(lambda v: polygon_nearest(zi, v))(
            self.polygons))(z)
        dd = (self.radius + self.L + self.margin)[:, None]
        h = s * jnp.abs(s) - dd**2
        # grad h = 2 |s| n;  h'' = 2 |s| n . a + 2 (n . z')^2 (edge) or 2 |z'|^2 (vertex)
        g = 2.0 * jnp.abs(s)[..., None] * nrm
        hd = jnp.sum(g * zdot[:, None, :], -1)
        if dynamic:
            nz = jnp.sum(nrm * zdot[:, None, :], -1)
            # inside (overlapping): h = -s^2 along the nearest edge, h'' = -2 (n . z')^2 + ...
            q = jnp.where(s < 0, -2.0 * nz**2,
                          jnp.where(edge, 2.0 * nz**2, 2.0 * jnp.sum(zdot * zdot, -1)[:, None]))
            b = -(q + 2 * self.gamma * hd + self.gamma**2 * h)
        else:
            b = -self.gamma * h
        return g, b

    def _wall_rows(self, z, zdot, dynamic: bool):
        """Rows for the four walls: g (N, 4, 2), b (N, 4); +-inf walls are inactive."""
        x0, x1, y0, y1 = self.arena
        dd = self.radius + self.L + self.margin
        one = jnp.ones_like(dd)
        zero = jnp.zeros_like(dd)
        g = jnp.stack([jnp.stack([one, zero], -1), jnp.stack([-one, zero], -1),
                       jnp.stack([zero, one], -1), jnp.stack([zero, -one], -1)], 1)
        h = jnp.stack([z[:, 0] - x0 - dd, x1 - z[:, 0] - dd, z[:, 1] - y0 - dd,
                       y1 - z[:, 1] - dd], 1)
        hd = jnp.sum(g * zdot[:, None, :], -1)
        finite = jnp.isfinite(jnp.stack([x0, x1, y0, y1]))[None, :]
        b = -(2 * self.gamma * hd + self.gamma**2 * h) if dynamic else -self.gamma * h
        return jnp.where(finite[..., None], g, 0.0), jnp.where(finite, b, -jnp.inf)

    def _barrier_rows(self, z, zdot, dynamic: bool):
        """All barrier rows of every robot: g (N, K, 2), b (N, K)."""
        rows_g, rows_b = [], []
        if self.n > 1:
            _, near, nij, vij, h = self._pairs(z, zdot)
            hd = 2.0 * jnp.sum(nij * vij, -1)
            if dynamic:
                c = 2.0 * jnp.sum(vij * vij, -1) + 2 * self.gamma * hd + self.gamma**2 * h
            else:
                c = self.gamma * h
            rows_g.append(jnp.where(near[..., None], nij, 0.0))
            rows_b.append(jnp.where(near, -c / 4.0, -jnp.inf))
        if self.circles.shape[0]:
            g, b = self._disc_rows(z, zdot, dynamic)
            rows_g.append(g)
            rows_b.append(b)
        if self.polygons.shape[0]:
            g, b = self._polygon_rows(z, zdot, dynamic)
            rows_g.append(g)
            rows_b.append(b)
        if self.walls:
            g, b = self._wall_rows(z, zdot, dynamic)
            rows_g.append(g)
            rows_b.append(b)
        if not rows_g:
            return jnp.zeros((self.n, 0, 2), z.dtype), jnp.zeros((self.n, 0), z.dtype)
        return jnp.concatenate(rows_g, 1), jnp.concatenate(rows_b, 1)

    # --- the two forms ------------------------------------------------------------------

    def _actuator_rows(self, theta, v, omega, drift):
        """Half-planes in a of the actuator limits: g (N, 8, 2), b (N, 8)."""
        c, s = jnp.cos(theta), jnp.sin(theta)
        # u = Minv (a - drift): F = m (c, s) . (a - drift), tau = (J / L) (-s, c) . (a - drift)
        rf = self.m[:, None] * jnp.stack([c, s], -1)
        rt = (self.J / self.L)[:, None] * jnp.stack([-s, c], -1)
        uf = jnp.sum(rf * drift, -1)
        ut = jnp.sum(rt * drift, -1)
        has = self.wheel_radius > 0
        R = jnp.where(has, self.wheel_radius, 1.0)
        W = jnp.where(has, self.track, 1.0)
        # wheel torques (tau_R, tau_L) = (R F / 2 +- R tau / W)
        rr = 0.5 * R[:, None] * rf + (R / W)[:, None] * rt
        rl = 0.5 * R[:, None] * rf - (R / W)[:, None] * rt
        ur = jnp.sum(rr * drift, -1)
        ul = jnp.sum(rl * drift, -1)
        w = wheel_speeds(v, omega, R, W)
        lo, hi = motor_torque_bounds(w, self.wheel_torque_limit[:, None],
                                     self.max_wheel_speed[:, None])
        lo = jnp.where(has[:, None], lo, -jnp.inf)
        hi = jnp.where(has[:, None], hi, jnp.inf)
        fl, tl = self.force_limit, self.torque_limit
        g, b = [], []
        if self.box_limits:
            g += [-rf, rf, -rt, rt]
            b += [-fl - uf, -fl + uf, -tl - ut, -tl + ut]
        if self.wheel_limits:
            g += [-rr, rr, -rl, rl]
            b += [-hi[:, 0] - ur, lo[:, 0] + ur, -hi[:, 1] - ul, lo[:, 1] + ul]
        if not g:
            return jnp.zeros((self.n, 0, 2), theta.dtype), jnp.zeros((self.n, 0), theta.dtype)
        return jnp.stack(g, 1), jnp.stack(b, 1)

    def filter_input(self, z, zdot, theta, v, omega, u_nom):
        """The safe input of the dynamic form.

        Parameters
        ----------
        z, zdot : Array, shape (N, 2)
            Measured look-ahead positions [m] and velocities [m/s].
        theta, v, omega : Array, shape (N,)
            Measured headings [rad], speeds [m/s], turn rates [rad/s].
        u_nom : Array, shape (N, 2)
            The controller's (F, tau).

        Returns
        -------
        u : Array, shape (N, 2)
            The filtered (F, tau).
        feasible : Array, shape (N,) bool
        """
        c, s = jnp.cos(theta), jnp.sin(theta)
        drift = omega[:, None] * jnp.stack([-zdot[:, 1], zdot[:, 0]], -1)
        # a = Gamma u + drift, Gamma = [[c/m, -L s/J], [s/m, L c/J]]
        ax = c * u_nom[:, 0] / self.m - self.L * s * u_nom[:, 1] / self.J
        ay = s * u_nom[:, 0] / self.m + self.L * c * u_nom[:, 1] / self.J
        a_nom = jnp.stack([ax, ay], -1) + drift
        g, b = self._barrier_rows(z, zdot, True)
        ga, ba = self._actuator_rows(theta, v, omega, drift)
        a, ok = solve_all(self.swerved(a_nom, g, b), jnp.concatenate([g, ga], 1),
                          jnp.concatenate([b, ba], 1))
        da = a - drift
        uf = self.m * (c * da[:, 0] + s * da[:, 1])
        ut = (self.J / self.L) * (-s * da[:, 0] + c * da[:, 1])
        return jnp.stack([uf, ut], -1), ok

    def filter_held(self, z, zdot, theta, v, omega, u_nom, dt):
        """The safe input of the sampled form (see the module docstring).

        z, zdot: (N, 2) measured look-ahead positions [m] and velocities [m/s]; theta, v,
        omega: (N,) measured headings [rad], speeds [m/s], turn rates [rad/s]; u_nom: (N, 2)
        the controller's (F, tau); dt [s]: the control period the command is held for.
        Returns (u (N, 2) the filtered (F, tau), feasible (N,) bool).
        """
        dt = jnp.asarray(dt, z.dtype)
        R, W, L, m, J = self.wheel_radius, self.track, self.L, self.m, self.J
        wm = self.max_wheel_speed
        tm = theta + 0.5 * omega * dt
        e = jnp.stack([jnp.cos(tm), jnp.sin(tm)], -1)
        ep = jnp.stack([-e[:, 1], e[:, 0]], -1)
        q0 = v[:, None] * e + (L * omega)[:, None] * ep
        c0, s0 = jnp.cos(theta), jnp.sin(theta)
        drift = omega[:, None] * jnp.stack([-zdot[:, 1], zdot[:, 0]], -1)
        a_nom = jnp.stack([c0 * u_nom[:, 0] / m - L * s0 * u_nom[:, 1] / J,
                           s0 * u_nom[:, 0] / m + L * c0 * u_nom[:, 1] / J], -1) + drift
        x0 = q0 + dt * a_nom
        gam_c = (1.0 - jnp.exp(-self.gamma * dt)) / dt
        g, bk = dataclasses.replace(self, gamma=gam_c)._barrier_rows(z, jnp.zeros_like(z), False)
        gq = jnp.sum(g * q0[:, None, :], -1)
        bb = jnp.where(jnp.isfinite(bk), bk + jnp.maximum(0.0, bk - gq), bk)
        # end wheel speeds w+ = (pR . x, pL . x); ramp F = rf . x - cf, tau = rt . x - ct
        pR = (e + (0.5 * W / L)[:, None] * ep) / R[:, None]
        pL = (e - (0.5 * W / L)[:, None] * ep) / R[:, None]
        rf, cf = (m / dt)[:, None] * e, m * v / dt
        rt, ct = (J / (L * dt))[:, None] * ep, J * omega / dt
        # wheel torques tau_R,L = R F / 2 +- R tau / W = r . x - c
        rR = 0.5 * R[:, None] * rf + (R / W)[:, None] * rt
        rL = 0.5 * R[:, None] * rf - (R / W)[:, None] * rt
        cR, cL = 0.5 * R * cf + R / W * ct, 0.5 * R * cf - R / W * ct
        lo0, hi0 = motor_torque_bounds(wheel_speeds(v, omega, R, W),
                                       self.wheel_torque_limit[:, None], wm[:, None])
        ts = self.wheel_torque_limit
        fin = jnp.isfinite(ts)  # no stall torque: no envelope rows
        k = jnp.where(fin, ts / wm, 0.0)[:, None]
        ts = jnp.where(fin, ts, jnp.inf)
        ga, ba = [], []
        for p, r, cc, j in ((pR, rR, cR, 0), (pL, rL, cL, 1)):
            # |w+| <= w_max; lo(w0) <= tau_w <= hi(w0); -tau_s (1 + w+ / w_max) <= tau_w
            # <= tau_s (1 - w+ / w_max), with tau_w = r . x - c and w+ = p . x
            ga += [-p, p, -r, r, -r - k * p, r + k * p]
            ba += [-wm, -wm, -hi0[:, j] - cc, lo0[:, j] + cc, -ts - cc, cc - ts]
        if self.box_limits:
            fl, tl = self.force_limit, self.torque_limit
            ga += [-rf, rf, -rt, rt]
            ba += [-fl - cf, -fl + cf, -tl - ct, -tl + ct]
        x, ok = solve_all(self.swerved(x0, g, bb), jnp.concatenate([g, jnp.stack(ga, 1)], 1),
                          jnp.concatenate([bb, jnp.stack(ba, 1)], 1))
        u = jnp.stack([m * (jnp.sum(e * x, -1) - v) / dt,
                       J * (jnp.sum(ep * x, -1) / L - omega) / dt], -1)
        # pass-through: every barrier row holds at the four corners of the wheel-speed box
        sg = jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]], z.dtype)
        wc = sg[None] * wm[:, None, None]  # (N, 4, 2)
        vc = 0.5 * R[:, None] * (wc[..., 0] + wc[..., 1])
        oc = R[:, None] * (wc[..., 0] - wc[..., 1]) / W[:, None]
        xc = vc[..., None] * e[:, None] + (L[:, None] * oc)[..., None] * ep[:, None]
        worst = jnp.min(jnp.einsum("nkd,ncd->nkc", g, xc), -1)
        free = jnp.all(jnp.where(jnp.isfinite(bb), worst >= bb, True), -1)
        return jnp.where(free[:, None], u_nom, u), ok | free

    def filter_velocity(self, z, zdot_nom):
        """The safe look-ahead velocity of the kinematic form: (zdot (N, 2), feasible (N,)).

        z: (N, 2) measured look-ahead positions [m]; zdot_nom: (N, 2) the commanded
        look-ahead velocities [m/s].
        """
        g, b = self._barrier_rows(z, jnp.zeros_like(z), False)
        return solve_all(self.swerved(zdot_nom, g, b), g, b)

    def barriers(self, z: Array) -> Array:
        """h of every constrained pair (the nearest ``neighbors`` within range), obstacle and
        finite wall at look-ahead points z (N, 2): one (N, K) array, +inf where a row is
        inactive; for tests and diagnostics."""
        out = []
        if self.n > 1:
            _, near, _, _, h = self._pairs(z, jnp.zeros_like(z))
            out.append(jnp.where(near, h, jnp.inf))
        if self.circles.shape[0]:
            c, rr = self.circles[:, :2], self.circles[:, 2]
            dd = rr[None, :] + (self.radius + self.L + self.margin)[:, None]
            out.append(jnp.sum((z[:, None, :] - c[None]) ** 2, -1) - dd**2)
        if self.polygons.shape[0]:
            s = jax.vmap(lambda zi: jax.vmap(lambda v: polygon_nearest(zi, v)[0])(
                self.polygons))(z)
            out.append(s * jnp.abs(s) - ((self.radius + self.L + self.margin) ** 2)[:, None])
        x0, x1, y0, y1 = self.arena
        dd = self.radius + self.L + self.margin
        walls = jnp.stack([z[:, 0] - x0 - dd, x1 - z[:, 0] - dd, z[:, 1] - y0 - dd,
                           y1 - z[:, 1] - dd], 1)
        out.append(jnp.where(jnp.isfinite(walls), walls, jnp.inf))
        return jnp.concatenate(out, 1)


jax.tree_util.register_dataclass(
    CBFFilter,
    data_fields=["gamma", "margin", "range_m", "radius", "L", "m", "J", "circles", "polygons",
                 "arena", "force_limit", "torque_limit", "wheel_radius", "track",
                 "wheel_torque_limit", "max_wheel_speed"],
    meta_fields=["form", "neighbors", "swerve", "walls", "box_limits", "wheel_limits"],
)


def held_form_applies(actuators) -> bool:
    """Whether the sampled form can filter for these actuators: every robot on wheels with a
    finite wheel speed limit."""
    if actuators is None or actuators.max_wheel_speed is None:
        return False
    return bool(np.all(np.asarray(actuators.wheel_radius) > 0)
                and np.all(np.isfinite(np.asarray(actuators.max_wheel_speed))))


def cbf_filter(*, radius, L, m, J, circles=(), polygons=(), arena=None, gamma=3.0, margin=0.02,
               range_m=1.5, neighbors=6, form="dynamic", actuators=None, swerve=0.0,
               dtype=jnp.float64) -> CBFFilter:
    """A :class:`CBFFilter` from NumPy data.

    radius, L, m, J: (N,) [m, m, kg, kg m^2]; circles: (K, 3); polygons: sequence of (M, 2)
    counter-clockwise vertices; arena: (4,) or None; swerve: the deadlock gain (>= 0, 0: off);
    actuators: an
    :class:`~phalanx.model.actuators.Actuators` whose limits the filter keeps (None: no
    limits).
    """
    if form not in FORMS:
        raise ValueError(f"form={form!r}: use one of {FORMS}")
    if form == "sampled" and not held_form_applies(actuators):
        raise ValueError("form='sampled' needs every robot on wheels with a finite wheel speed "
                         "limit ([actuators] wheels = true and a preset with max_wheel_speed)")
    n = len(np.atleast_1d(radius))

    def per(x):
        return jnp.asarray(np.broadcast_to(np.asarray(x, float), (n,)), dtype)

    inf = np.full(n, np.inf)
    if actuators is None:
        lim = dict(force_limit=inf, torque_limit=inf, wheel_radius=np.zeros(n), track=np.zeros(n),
                   wheel_torque_limit=inf, max_wheel_speed=inf)
    else:
        lim = dict(
            force_limit=np.asarray(actuators.force_limit), torque_limit=np.asarray(
                actuators.torque_limit), wheel_radius=np.asarray(actuators.wheel_radius),
            track=np.asarray(actuators.track),
            wheel_torque_limit=np.asarray(actuators.wheel_torque_limit),
            max_wheel_speed=(inf if actuators.max_wheel_speed is None
                             else np.asarray(actuators.max_wheel_speed)))
    box = np.array([-np.inf, np.inf, -np.inf, np.inf]) if arena is None else np.asarray(arena)
    return CBFFilter(
        gamma=jnp.asarray(gamma, dtype), margin=jnp.asarray(margin, dtype),
        range_m=jnp.asarray(range_m, dtype), radius=per(radius), L=per(L), m=per(m), J=per(J),
        circles=jnp.asarray(np.asarray(circles, float).reshape(-1, 3), dtype),
        polygons=pad_polygons([np.asarray(p, float) for p in polygons], dtype),
        arena=jnp.asarray(box, dtype), **{k: per(v) for k, v in lim.items()},
        form=form, neighbors=int(neighbors), swerve=float(swerve),
        walls=bool(np.any(np.isfinite(box))),
        box_limits=bool(np.any(np.isfinite(lim["force_limit"]))
                        or np.any(np.isfinite(lim["torque_limit"]))),
        wheel_limits=bool(np.any(np.asarray(lim["wheel_radius"]) > 0)
                          and np.any(np.isfinite(lim["wheel_torque_limit"]))),
    )
