"""Adaptive fuzzy H-infinity formation controller, eqs (29)-(31) and (42)-(45) (Examples II, III).

Per robot i (index i dropped), with E = [e1, e1', e2, e2'] the formation error (24)-(25)
and s = B^T P E (2,):

    u    = Ghat^-1(theta) [Hhat - f' - k1 e' - k2 e + u_a]                              (31)
    u_a  = -(1/r) s                                                                    (42)
    Hhat = phi_H^T zeta_H(z, z', theta),            phi_H (21, 2)                       (29)
    Ghat[a, b] = sum_k zeta_G[k](theta) phi_G[k, a, b],   phi_G (3, 2, 2)               (30)
    phi_H' = -gamma1 zeta_H s^T                                    (- leak_H phi_H)     (43)
    phi_G' = +gamma2 zeta_G s u^T W / n(u)                (- leak_G (phi_G - phi_G(0)))  (44)

P solves the Riccati-like equation (45) (:func:`phalanx.model.riccati.solve_riccati`). The plant
is ``z'' = -H + G u`` with the corrected ``G = Gamma`` of (13) and ``H = omega (z'_y, -z'_x)``
(design notes, section 4). The controller holds only its own model guess (``m_guess``,
``J_guess``) and the look-ahead distance ``L`` it uses; it is never handed the plant.

``law="literal"`` is the paper as printed: phi(0) = 0, W = I, n(u) = 1, no leakage, no
projection. It cannot work: Ghat(0) = 0 has no inverse, the damped inverse gives u = 0,
and (44) is proportional to u^T, so phi_G never moves and the robots never move (a
test shows it). ``law="robust"`` (default) changes four things:

- **Nominal start with a margin.** phi_G(0) = least-squares fit of Ghat(theta) to
  Gamma(theta; m_guess / c_F, J_guess / c_tau, L) over a theta grid, c = ``g_margin``
  = (2, 2) (:func:`nominal_phi_G`); phi_H(0) = 0 (H vanishes at rest and does not depend
  on m, J). The margin keeps the loop gain K = G Ghat^-1 small enough for RK4 at the run's
  step wherever the three-set theta basis fits Gamma poorly (near theta = +-pi/2).
- **Scaled, normalised G update.** The law runs on psi = phi_G S with S = diag(m_guess,
  J_guess / L) (N, 2) and the input u_s = S^-1 u [m/s^2]: phi_G' = gamma2 zeta_G s u_s^T
  S^-1 / (1 + |u_s|^2), i.e. (44) with the adaptation gain W = S^-2 (the proof of (46)
  holds for any constant W > 0, with |phi~_G S|^2 / gamma2 in (47)) and normalised, so
  that the columns of G, of scales 1/m and L/J, adapt at comparable rates.
- **Leakage** (sigma-modification, Ioannou and Kokotovic 1983) ``leak_H = leak_G = 1``
  1/s, towards phi_H = 0 and phi_G(0): under noise u is correlated with s, and the mean
  of s u^T would push Ghat towards singular (d det Ghat/dt ~ -det tr(Ghat^-1 Ghat^-T) < 0).
- **Projection** (Wang 1997, :func:`project_ball`, :func:`project_det`): phi_H in
  |phi_H| <= D_H, psi in |psi| <= D_G, and the G update frozen while det Ghat(theta) < eps
  and the update would lower it. The safety net for other settings, e.g. ``leak_G = 0``.

Not in the paper's proof: the leakage, the normalisation and the margin change (47)-(49)
(leakage adds -sigma phi~^T (phi - phi_0), bounded but not sign-definite), so the bound
(46) is checked on runs (:mod:`phalanx.analysis.hinf`), not guaranteed.

Options for robots with actuator limits (off by default; then the law is the above
exactly). ``saturation`` is the controller's copy of the actuator limits it is designed for
(:class:`~phalanx.model.actuators.Actuators`); Delta u = sat(u) - u is the saturation error
of its own actuator model at the measured speeds (:mod:`phalanx.controllers.limits`) and
Delta a = Ghat Delta u its effect on z'' in the controller's model.

- ``gradient_limit`` f_max [m^3]: f, f' replaced by the bounded f_b, f_b' in (24)-(31).
- ``anti_windup_rate`` k_aw [1/s] (with ``saturation``): back-calculation of the integral
  of (24), I' = f - (k_aw / k2) Delta a.
- ``saturation_aware`` (with ``saturation``): the auxiliary system of Chen, Ge and Ren,
  "Robust adaptive control of uncertain MIMO nonlinear systems with input saturation",
  Automatica 47 (2011) 452-465, which filters the saturation error through known stable
  dynamics and takes its response out of the tracking error. Here the known dynamics are
  the nominal error dynamics (27), so the auxiliary state chi (4,) per robot, in the
  coordinates of E, follows

      chi' = A chi + B Delta a,   A = diag(A_1, A_1),  A_1 = [[0, 1], [-k2, -k1]],
      B = [[0, 0], [1, 0], [0, 0], [0, 1]],  chi(0) = 0

  (Chen et al.'s lambda' = -K lambda + Delta u with -K = A, and Delta u mapped into the
  error space by the model), and the corrected error E~ = E - chi replaces E in the robust
  term (42) and the adaptation (43)-(44): s = B^T P (E - chi). Up to the model error
  (G - Ghat) Delta u, E~ obeys the error dynamics of the unsaturated loop, so the
  parameters do not adapt to (and u_a does not push against) the part of the error the
  saturation caused. Unlike Chen et al. there is no dead-zone on |chi| and no extra
  |Delta u| term in the chi dynamics: A is Hurwitz and Delta u is bounded whenever u is,
  so chi is bounded (their terms serve their Lyapunov proof, which is not repeated here).

  In the ``sampled`` loop the controller's state takes one explicit Euler step of the
  control period dt under the held command (:func:`phalanx.sim.field.finish_step`), and
  Delta a is held over the period. For chi that step is wrong where it matters: the
  fast root of A_1 (-14.7 1/s for k1 = 15, k2 = 4) times dt = 0.1 s gives the factor
  1 - 1.47 = -0.47 per period, so chi's velocity part changes sign every period and
  drives the command with it. :meth:`AdaptiveFuzzy.for_period` gives chi the rate whose
  Euler step of dt is the exact update under the held Delta a (the zero-order-hold
  discretisation): with exp([[A_1, b], [0, 0]] dt) = [[Phi, g], [0, 1]], b = (0, 1),

      chi_axis' = ((Phi - I) chi_axis + g Delta a_axis) / dt,

  so chi(t + dt) = Phi chi(t) + g Delta a, the continuous system's own response. The
  scenario build applies it to every ``sampled`` run; the continuous loop keeps (27).

Shapes: N robots, n_H rules of the H basis (21 for Table 3a), n_G of the G basis (3 for
Table 3b); per robot z, z', e, e', s, u are (2,) (u = (F [N], tau [N m])).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from phalanx import pytrees
from phalanx.arrays import const
from phalanx.controllers.base import Signals
from phalanx.controllers.feedback_linearization import (
    ERROR_STARTS,
    ErrorState,
    formation_error,
    init_error_state,
)
from phalanx.controllers.limits import bounded_gradient, integral_rate, saturation_error
from phalanx.model.actuators import Actuators
from phalanx.model.fuzzy import (
    FuzzyBasis,
    basis_matrix,
    basis_matrix_host,
    basis_vector,
    h_inputs,
    paper_g_basis,
    paper_h_basis,
)
from phalanx.model.lookahead import h_term, input_matrix
from phalanx.model.riccati import solve_riccati
from phalanx.model.sensing import Measurement

LAWS = ("robust", "literal")
G_STARTS = ("nominal", "zero")

# damping of the inverse of Ghat: u = adj(Ghat) v det / (det^2 + DET_DAMP^2). It only
# matters when det Ghat is ~0: with Ghat = 0 exactly (the paper's zero start) it gives u = 0.
DET_DAMP = 1e-9


class AdaptiveState(NamedTuple):
    """State of the adaptive fuzzy controller; every leaf has leading axis N.

    error: :class:`ErrorState` (integral of f (N, 2), z_ref (N, 2)).
    phi_H: (N, n_H, 2) consequents of Hhat (n_H = 21 for Table 3a).
    phi_G: (N, n_G, 2, 2) consequents of Ghat (n_G = 3 for Table 3b).
    phi_G0: (N, n_G, 2, 2) phi_G(0), the centre of the leakage (constant).
    chi: (N, 4) the auxiliary system's state (the part of E the input saturation caused),
    only with ``saturation_aware``; else None.
    """

    error: ErrorState
    phi_H: Array
    phi_G: Array
    phi_G0: Array
    chi: Array | None = None


# --- Projection ----------------------------------------------------------------------

def project_ball(phi: Array, dphi: Array, radius: Array, pull: Array = 0.0) -> Array:
    """Projected parameter rate keeping ``phi`` in the ball ``|phi| <= radius`` (Frobenius).

    Wang (1997)'s projection: inside the ball, or on/outside its boundary while moving
    inward (``<phi, dphi> <= 0``), the rate is unchanged; on/outside the boundary while
    moving outward the outward component is removed,
    ``dphi - <phi, dphi> phi / |phi|^2``. Outside the ball (only reachable through the
    discretisation) a radial pull ``-pull (|phi| - radius) phi / |phi|`` is added.

    Invariants (tested):
    - ``<phi, result> <= 0`` whenever ``|phi| >= radius``: the ball is forward invariant
      for the ODE ``phi' = result``;
    - the result equals ``dphi`` when ``|phi| < radius``, and ``|result| <= |dphi|`` when
      ``pull = 0``;
    - an Euler step of size h from the boundary ends at ``|phi + h result|^2 <= radius^2 +
      h^2 |dphi|^2`` (the tangent step's second-order excess); a step from inside can end
      at most ``h |dphi|`` outside; ``pull`` takes such an excess back (at a rate of
      ``pull``; with ``pull * h = 1`` one Euler step removes it, above 2 Euler oscillates);
    - with phi* in the ball, ``<phi - phi*, result - dphi> <= 0``: the Lyapunov function
      (47) decreases at least as fast as without projection.
    """
    alpha = ball_coefficient(jnp.sum(phi**2), jnp.sum(phi * dphi), radius, pull)
    return dphi - alpha * phi


def ball_coefficient(n2: Array, inner: Array, radius: Array, pull: Array = 0.0) -> Array:
    """alpha () with :func:`project_ball`'s rate ``dphi - alpha phi``, from ``n2 = |phi|^2``
    and ``inner = <phi, dphi>``: ``inner / n2`` while on or outside the ball and moving
    outward (else 0), plus the radial pull ``pull (|phi| - radius) / |phi|`` outside it.
    A caller that has ``inner`` cheaper than the sum over phi (the adaptive controller's
    (43): ``<phi_H, dphi_H>`` from Hhat) passes it here."""
    r2 = radius**2
    outward = (n2 >= r2) & (inner > 0.0)
    safe_n2 = jnp.where(n2 > 0.0, n2, 1.0)
    inv = 1.0 / safe_n2
    norm = jnp.sqrt(safe_n2)
    excess = jnp.maximum(norm - radius, 0.0)
    return (jnp.where(outward, inner * inv, 0.0)
            + pull * jnp.where(n2 > r2, excess * norm * inv, 0.0))


def ghat(zeta_G: Array, phi_G: Array) -> Array:
    """Ghat = sum_k zeta_G[k] phi_G[k] (2, 2), eq. (30)."""
    return jnp.einsum("k,kab->ab", zeta_G, phi_G)


def det2(M: Array) -> Array:
    """Determinant () of a 2x2 matrix M (2, 2)."""
    return M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]


def adj2(M: Array) -> Array:
    """Adjugate of a 2x2 matrix: M adj(M) = det(M) I."""
    return jnp.array([[M[1, 1], -M[0, 1]], [-M[1, 0], M[0, 0]]])


def project_det(phi_G: Array, dphi_G: Array, zeta_G: Array, eps: Array) -> Array:
    """Freeze the G update while det Ghat(theta) < eps and the update would lower it.

    d/dt det Ghat = tr(adj(Ghat) dGhat) at fixed theta, dGhat = sum_k zeta_G[k] dphi_G[k].
    The result is ``dphi_G`` unless ``det Ghat < eps`` and that rate is negative; then 0.

    Invariants (tested): at a fixed theta the set {det Ghat >= eps} is forward invariant
    for the ODE; an Euler step of size h from det >= eps ends at
    det >= eps - h |d det/dt| - O(h^2) and the next step cannot go lower. (theta itself
    moves: det Ghat(theta) at a new heading can be below eps; the rule then lets only
    updates that raise it pass.)
    """
    G = ghat(zeta_G, phi_G)
    ddet = jnp.sum(adj2(G).T * ghat(zeta_G, dphi_G))  # tr(adj(G) dG)
    freeze = (det2(G) < eps) & (ddet < 0.0)
    return jnp.where(freeze, jnp.zeros_like(dphi_G), dphi_G)


def damped_solve(G: Array, v: Array) -> Array:
    """G^-1 v (2,) for G (2, 2), as adj(G) v det / (det^2 + DET_DAMP^2).

    Exact unless |det G| ~ DET_DAMP; 0 at G = 0.
    """
    d = det2(G)
    return adj2(G) @ v * (d / (d**2 + DET_DAMP**2))


# --- Nominal start and offline optimum -----------------------------------------------

def theta_grid(n: int = 360) -> np.ndarray:
    """n headings evenly spaced in (-pi, pi]."""
    return np.pi - 2.0 * np.pi * np.arange(n) / n


def _column_fits(g_basis: FuzzyBasis, n_grid: int) -> tuple[Array, Array]:
    """Least-squares fits (n_G, 2, 2) of the two columns' theta patterns of Gamma:
    [[cos, 0], [sin, 0]] (times 1/m) and [[0, -sin], [0, cos]] (times L/J).

    On the host (NumPy) and remembered per process for a concrete basis; in JAX for a
    traced one (a basis passed through ``jit`` as data)."""
    th = theta_grid(n_grid)
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(g_basis)):
        return _fits(jnp, basis_matrix(g_basis, jnp.asarray(th)[:, None]), th)
    key = (_tree_key(g_basis), int(n_grid))
    hit = _COLUMN_FITS.get(key)
    if hit is None:
        hit = _fits(np, basis_matrix_host(g_basis, th[:, None]), th)
        if len(_COLUMN_FITS) >= 64:
            _COLUMN_FITS.clear()
        _COLUMN_FITS[key] = hit
    return hit


def _fits(xp, Z, th: np.ndarray):
    """The two column fits from the basis matrix Z (K, n_G) on the grid th (K,), in xp."""
    pinv = xp.linalg.pinv(Z)  # (n_G, K)
    c, s = xp.asarray(np.cos(th)), xp.asarray(np.sin(th))
    zero = xp.zeros_like(c)
    col_F = xp.stack([xp.stack([c, zero], -1), xp.stack([s, zero], -1)], -2)  # (K, 2, 2)
    col_t = xp.stack([xp.stack([zero, -s], -1), xp.stack([zero, c], -1)], -2)
    return xp.einsum("nk,kab->nab", pinv, col_F), xp.einsum("nk,kab->nab", pinv, col_t)


# fits of _column_fits already made in this process
_COLUMN_FITS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def nominal_phi_G(g_basis: FuzzyBasis, m: Array, J: Array, L: Array, n_grid: int = 360) -> Array:
    """Least-squares fit of Ghat(theta | phi_G) to Gamma(theta; m, J, L) over a theta grid.

    m, J, L: (N,) model values. Returns (N, n_G, 2, 2). Gamma is linear in (1/m, L/J), so
    the fit is ``(1/m) Phi_F + (L/J) Phi_tau`` with two fixed fits of the columns. On the
    host (NumPy out) for concrete inputs, in JAX for traced ones (:func:`_array_module`).
    """
    phi_F, phi_t = _column_fits(g_basis, n_grid)
    xp = _array_module(m, J, L)
    m, J, L = xp.asarray(m), xp.asarray(J), xp.asarray(L)
    return (1.0 / m)[:, None, None, None] * phi_F + (L / J)[:, None, None, None] * phi_t


def _array_module(*arrays):
    """NumPy when every array is concrete (a host computation compiles nothing), else JAX."""
    if any(isinstance(a, jax.core.Tracer) for a in arrays):
        return jnp
    return np


def _ball_lstsq(X: np.ndarray, Y: np.ndarray, radius: float | None) -> np.ndarray:
    """argmin |X phi - Y|_F subject to |phi|_F <= radius.

    A ridge regression whose multiplier is found by bisection. X (K, n), Y (K, q);
    returns (n, q).
    """
    phi = np.linalg.lstsq(X, Y, rcond=None)[0]
    if radius is None or np.linalg.norm(phi) <= radius:
        return phi
    XtX, XtY = X.T @ X, X.T @ Y
    eye = np.eye(X.shape[1])

    def sol(lam):
        return np.linalg.solve(XtX + lam * eye, XtY)

    lo, hi = 0.0, 1.0
    while np.linalg.norm(sol(hi)) > radius:
        hi *= 10.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.linalg.norm(sol(mid)) > radius else (lo, mid)
    return sol(hi)


def true_h(zdot: np.ndarray, theta: np.ndarray, L: float) -> np.ndarray:
    """H = omega (z'_y, -z'_x), omega = (-z'_x sin theta + z'_y cos theta) / L, for (K, 2), (K,)."""
    omega = (-zdot[:, 0] * np.sin(theta) + zdot[:, 1] * np.cos(theta)) / L
    return omega[:, None] * np.stack([zdot[:, 1], -zdot[:, 0]], axis=1)


def optimal_parameters(
    m: Array, J: Array, L: Array, *,
    h_basis: FuzzyBasis | None = None, g_basis: FuzzyBasis | None = None,
    samples: np.ndarray | None = None, n_samples: int = 4000,
    z_range: float = 2.0, zdot_range: float = 0.5, seed: int = 0,
    D_H: float | None = None, D_G: float | None = None, n_grid: int = 360,
) -> tuple[np.ndarray, np.ndarray]:
    """phi_H* (N, n_H, 2) and phi_G* (N, n_G, 2, 2) of (32)-(33), fitted offline to the TRUE H, G.

    For the simulator side (which knows the plant), e.g. to evaluate the H-infinity
    criterion (46). The sup-norm of (32)-(33) is replaced by least squares:
    phi_H* over ``samples`` (K, 5) of (z_x, z_y, z'_x, z'_y, theta) (default: n_samples
    uniform draws, |z| <= z_range, |z'| <= zdot_range per axis, any theta); phi_G* over a
    theta grid. With D_H / D_G given the fit is restricted to the ball |phi_H| <= D_H /
    |phi_G| <= D_G (in phi_G's own units; the controller's Omega_G bounds psi = phi_G S when
    it scales its inputs). m, J, L: (N,) plant values.

    The fits are remembered per process (the same inputs give the same arrays, copied):
    a sweep or a study evaluates (46) for hundreds of runs of the same robots.
    """
    h_basis = paper_h_basis() if h_basis is None else h_basis
    g_basis = paper_g_basis() if g_basis is None else g_basis
    m, J, L = (np.atleast_1d(np.asarray(a, float)) for a in (m, J, L))
    key = (_tree_key(h_basis), _tree_key(g_basis), m.tobytes(), J.tobytes(), L.tobytes(),
           None if samples is None else np.asarray(samples, float).tobytes(), n_samples,
           float(z_range), float(zdot_range), seed, D_H, D_G, n_grid)
    hit = _OPTIMAL.get(key)
    if hit is None:
        hit = _optimal_parameters(m, J, L, h_basis, g_basis, samples, n_samples, z_range,
                                  zdot_range, seed, D_H, D_G, n_grid)
        if len(_OPTIMAL) >= 64:
            _OPTIMAL.clear()
        _OPTIMAL[key] = hit
    return hit[0].copy(), hit[1].copy()


# fits of optimal_parameters already made in this process
_OPTIMAL: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _tree_key(tree) -> tuple:
    """A hashable key of a pytree's structure and leaf values."""
    leaves, structure = pytrees.flatten(tree)
    return (structure,) + tuple((np.shape(a), np.asarray(a).tobytes()) for a in leaves)


def _optimal_parameters(m, J, L, h_basis, g_basis, samples, n_samples, z_range, zdot_range,
                        seed, D_H, D_G, n_grid):
    """:func:`optimal_parameters` without its memory; robots with equal values share one fit."""
    if samples is None:
        rng = np.random.default_rng(seed)
        samples = np.concatenate([
            rng.uniform(-z_range, z_range, (n_samples, 2)),
            rng.uniform(-zdot_range, zdot_range, (n_samples, 2)),
            rng.uniform(-np.pi, np.pi, (n_samples, 1)),
        ], axis=1)
    samples = np.asarray(samples, float)
    X = basis_matrix_host(h_basis, samples)
    fit_H: dict[float, np.ndarray] = {}
    for Li in L:
        if float(Li) not in fit_H:
            fit_H[float(Li)] = _ball_lstsq(X, true_h(samples[:, 2:4], samples[:, 4], Li), D_H)
    phi_H = np.stack([fit_H[float(Li)] for Li in L])
    th = theta_grid(n_grid)
    Z = basis_matrix_host(g_basis, th[:, None])
    c, s = np.cos(th), np.sin(th)
    fit_G: dict[tuple, np.ndarray] = {}
    for mi, Ji, Li in zip(m, J, L, strict=True):
        k = (float(mi), float(Ji), float(Li))
        if k not in fit_G:
            Gs = np.stack([c / mi, -Li * s / Ji, s / mi, Li * c / Ji], axis=1)  # Gamma (13)
            fit_G[k] = _ball_lstsq(Z, Gs, D_G).reshape(-1, 2, 2)
    phi_G = [fit_G[(float(mi), float(Ji), float(Li))] for mi, Ji, Li in zip(m, J, L, strict=True)]
    return phi_H, np.stack(phi_G)


def approximation_error(
    phi_H_star: Array, phi_G_star: Array, meas: Measurement, u: Array, d: Array,
    m: Array, J: Array, L: Array, *,
    h_basis: FuzzyBasis | None = None, g_basis: FuzzyBasis | None = None,
) -> Array:
    """w' = (Hhat(phi_H*) - H) + (G - Ghat(phi_G*)) u + G d, (N, 2), eqs (34) and (41).

    The paper prints (41) as w' = B w + B G d; B belongs outside (it multiplies w' in (38)),
    so w' = w + G d. ``meas`` is the TRUE measurement (simulator side), u the applied
    input (N, 2), d the input disturbance (N, 2), m, J, L (N,) the plant's values.
    """
    h_basis = paper_h_basis() if h_basis is None else h_basis
    g_basis = paper_g_basis() if g_basis is None else g_basis
    return _approximation_error(
        jnp.asarray(phi_H_star), jnp.asarray(phi_G_star), meas, jnp.asarray(u), jnp.asarray(d),
        jnp.asarray(m), jnp.asarray(J), jnp.asarray(L), h_basis, g_basis)


@jax.jit
def _approximation_error(phi_H_star, phi_G_star, meas, u, d, m, J, L, h_basis, g_basis):
    def one(z, zd, th, om, ui, di, pH, pG, mi, Ji, Li):
        zH = basis_vector(h_basis, h_inputs(z, zd, th))
        zG = basis_vector(g_basis, th[None])
        G = input_matrix(th, mi, Ji, Li)
        H = h_term(th, om, zd)
        return (pH.T @ zH - H) + (G - ghat(zG, pG)) @ ui + G @ di

    return jax.vmap(one)(meas.z, meas.zdot, meas.theta, meas.omega, u, d,
                         phi_H_star, phi_G_star, m, J, L)


# --- The controller ------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class AdaptiveFuzzy:
    """Controller (31) with (42)-(44). Build it with :func:`adaptive_fuzzy`.

    k1, k2: gains of (27); gamma1, gamma2: adaptation rates of (43), (44); r: weight of the
    robust term (42); P: (4, 4) solution of (45); m_guess, J_guess, L: (N,) the
    controller's own model [kg, kg m^2, m]; g_margin: (2,) margins (c_F, c_tau) of the
    nominal start (0: the zero start); D_H, D_G: radii of Omega_H (phi_H) and Omega_G
    (psi = phi_G S); eps: lower bound kept on det Ghat [1/(kg^2 m)]; pull: radial pull back
    into the balls [1/s]; leak_H, leak_G: leakage rates [1/s]; s_deadzone: dead-zone on
    |s| for the adaptation (0: none); normalize_g_update, projection, g_scaling: switches
    (boolean arrays, so that every law shares one compiled loop); h_basis, g_basis: fuzzy
    bases. Options (None: off; see the module docstring): gradient_limit [m^3] (N,);
    saturation, the actuator limits the controller is designed for; anti_windup_rate
    [1/s]; chi_rate (2, 3), the auxiliary system's rate per axis, d(e, e') = chi_rate @
    (e, e', Delta a), for a loop that Euler-steps it over a sample period
    (:meth:`for_period`; None: (27) as written). Static: error_start ("paper": e(0) = z(0);
    "zero": e(0) = 0); saturation_aware (the auxiliary system, needs ``saturation``).
    """

    k1: Array
    k2: Array
    gamma1: Array
    gamma2: Array
    r: Array
    P: Array
    m_guess: Array
    J_guess: Array
    L: Array
    g_margin: Array
    D_H: Array
    D_G: Array
    eps: Array
    pull: Array
    leak_H: Array
    leak_G: Array
    s_deadzone: Array
    normalize_g_update: Array
    projection: Array
    g_scaling: Array
    h_basis: FuzzyBasis
    g_basis: FuzzyBasis
    error_start: str = "paper"
    gradient_limit: Array | None = None
    saturation: Actuators | None = None
    anti_windup_rate: Array | None = None
    saturation_aware: bool = False
    chi_rate: Array | None = None
    #: batches of this controller run on lanes (:mod:`phalanx.sim.batch`) 64 members at a
    #: time: its state per robot (the fuzzy parameters) makes the arrays of more members
    #: outgrow the caches (Example II on lanes: 1.3x vmap at 64 members, 0.6-0.9x at 256;
    #: bench/README.md)
    lanes_chunk: ClassVar[int] = 64
    #: batches with the RK4 stages written out compute this controller's state rates once
    #: per stage (:func:`phalanx.sim.field.rates_shared`): XLA otherwise recomputes the
    #: laws (43)-(44) in each kernel that reads a rate (Example II batches 0.85x the time,
    #: Example III's 0.66x; bench/README.md)
    share_rates: ClassVar[bool] = True

    @property
    def g_start(self) -> str:
        """"zero" when phi_G(0) = 0 (g_margin = 0), else "nominal"."""
        try:
            return "zero" if not np.any(np.asarray(self.g_margin)) else "nominal"
        except jax.errors.TracerArrayConversionError:
            return "nominal"

    def initial_parameters(self, n: int) -> tuple[Array, Array]:
        """(phi_H(0) (N, n_H, 2), phi_G(0) (N, n_G, 2, 2)); NumPy arrays when the controller's
        fields are concrete (no compilation), JAX arrays when traced."""
        xp = _array_module(self.P, self.m_guess, self.J_guess, self.L, self.g_margin)
        dtype = xp.asarray(self.P).dtype
        m, J, L = (xp.asarray(a) for a in (self.m_guess, self.J_guess, self.L))
        phi_H = xp.zeros((n, self.h_basis.n_rules, 2), dtype)
        phi_G = nominal_phi_G(self.g_basis, m, J, L).astype(dtype)
        return phi_H, phi_G * xp.broadcast_to(xp.asarray(self.g_margin), (2,))

    def init(self, meas: Measurement, signals: Signals) -> AdaptiveState:
        """The error state (24) and phi_H(0), phi_G(0) (:meth:`initial_parameters`)."""
        n = meas.z.shape[0]
        phi_H, phi_G = (jnp.asarray(a) for a in self.initial_parameters(n))
        chi = jnp.zeros((n, 4), phi_G.dtype) if self.saturation_aware else None
        return AdaptiveState(init_error_state(meas, self.error_start), phi_H, phi_G, phi_G, chi)

    def for_period(self, dt: float) -> AdaptiveFuzzy:
        """This controller for a loop that samples it every ``dt`` [s] and takes one Euler
        step of its state per period: the auxiliary system's rate becomes the one whose
        Euler step is its exact update under the held Delta a (module docstring); the rest
        is unchanged. k1, k2 must be concrete."""
        from scipy.linalg import expm

        k1, k2 = float(np.asarray(self.k1)), float(np.asarray(self.k2))
        M = np.array([[0.0, 1.0, 0.0], [-k2, -k1, 1.0], [0.0, 0.0, 0.0]])
        rate = (expm(M * float(dt))[:2] - np.eye(2, 3)) / float(dt)
        return dataclasses.replace(self, chi_rate=const(rate, np.asarray(self.P).dtype))

    def input_scale(self) -> Array:
        """S = diag(m_guess, J_guess / L) per robot, (N, 2); ones when g_scaling is off
        (NumPy when the fields are concrete, as :meth:`initial_parameters`)."""
        xp = _array_module(self.m_guess, self.J_guess, self.L, self.g_scaling)
        m, J, L = (xp.asarray(a) for a in (self.m_guess, self.J_guess, self.L))
        S = xp.stack([m, J / L], axis=1)
        return xp.where(xp.asarray(self.g_scaling), S, xp.ones_like(S))

    def step(self, t, state: AdaptiveState, meas: Measurement, signals: Signals, applied=None):
        """u of (31) and the rates (43)-(44). See ``Controller.step``.

        applied: None, or a function u -> the command that will reach the actuators (the
        safety filter's output, :class:`~phalanx.controllers.safe.SafeController`); then
        Delta u = sat(applied(u)) - u, so the auxiliary system and the anti-windup see the
        filter's correction as they see the saturation (sat the identity without
        ``saturation``).
        """
        signals = bounded_gradient(signals, self.gradient_limit)
        e, edot = formation_error(state.error, meas, signals)
        BtP = jnp.asarray(self.P)[jnp.array([1, 3]), :]  # B^T P, (2, 4)
        aware = self.saturation_aware
        chi = state.chi if aware else jnp.zeros(e.shape[:1] + (4,), e.dtype)

        # S and 1 / S per robot, 1 / r: constants of the run (XLA takes them out of the loop)
        S = self.input_scale()
        inv_S = 1.0 / S
        inv_r = 1.0 / self.r

        def one(z, zd, th, ei, edi, fdi, pH, pG, pG0, Sd, iSd, ch):
            E = jnp.stack([ei[0], edi[0], ei[1], edi[1]])
            s = BtP @ (E - ch) if aware else BtP @ E   # E - chi: the saturation-aware error
            u_a = -s * inv_r                                                         # (42)
            zH = basis_vector(self.h_basis, h_inputs(z, zd, th))
            zG = basis_vector(self.g_basis, th[None])
            H_hat = pH.T @ zH                                                        # (29)
            G_hat = ghat(zG, pG)                                                     # (30)
            v = H_hat - fdi - self.k1 * edi - self.k2 * ei + u_a
            u = damped_solve(G_hat, v)                                               # (31)
            # dead-zone: the adaptation sees s shrunk by s_deadzone (0: unchanged)
            ns = jnp.sqrt(jnp.sum(s**2))
            sa = s * jnp.maximum(1.0 - self.s_deadzone / jnp.maximum(ns, 1e-300), 0.0)
            # (43) with its projection, dphi_H - alpha phi_H: <phi_H, dphi_H> =
            # -gamma1 sa . Hhat - leak_H |phi_H|^2 (no sum over phi_H's 2 n_H entries)
            nH = jnp.sum(pH**2)
            inner = -self.gamma1 * jnp.sum(sa * H_hat) - self.leak_H * nH
            aH = jnp.where(self.projection, ball_coefficient(nH, inner, self.D_H, self.pull), 0.0)
            dpH = -self.gamma1 * jnp.outer(zH, sa) - (self.leak_H + aH) * pH           # (43)
            us = u * iSd                               # S^-1 u [m/s^2] (u when unscaled)
            inv_norm = jnp.where(self.normalize_g_update, 1.0 / (1.0 + jnp.sum(us**2)), 1.0)
            psi = pG * Sd                              # phi_G S (phi_G when unscaled)
            dpsi = (self.gamma2 * zG[:, None, None] * (jnp.outer(sa, us) * inv_norm)[None]  # (44)
                    - self.leak_G * (psi - pG0 * Sd))
            nG = jnp.sum(psi**2)
            aG = jnp.where(self.projection,
                           ball_coefficient(nG, jnp.sum(psi * dpsi), self.D_G, self.pull), 0.0)
            dpG = (dpsi - aG * psi) * iSd
            dpG = jnp.where(self.projection, project_det(pG, dpG, zG, self.eps), dpG)
            aux = {
                "BtPE": s, "u_a": u_a, "detG": det2(G_hat), "Hhat": H_hat, "Ghat": G_hat,
                "phi_H_norm": jnp.sqrt(nH), "phi_G_norm": jnp.sqrt(nG),
            }
            return u, dpH, dpG, aux

        u, dpH, dpG, aux = jax.vmap(one)(
            meas.z, meas.zdot, meas.theta, e, edot, signals.fdot, state.phi_H, state.phi_G,
            state.phi_G0, S, inv_S, chi,
        )
        rate, dchi = signals.f, None
        limited = self.saturation is not None or applied is not None
        if limited and (aware or self.anti_windup_rate is not None):
            ua = u if applied is None else applied(u)
            du = ua - u
            if self.saturation is not None:
                du = du + saturation_error(ua, self.saturation, meas)
            da = jnp.einsum("nab,nb->na", aux["Ghat"], du)  # Ghat Delta u [m/s^2]
            if self.anti_windup_rate is not None:
                rate = integral_rate(signals.f, da, self.k2, self.anti_windup_rate, e)
            if aware and self.chi_rate is None:  # chi' = A chi + B Delta a, (27) per axis
                dchi = jnp.stack([
                    chi[:, 1], -self.k2 * chi[:, 0] - self.k1 * chi[:, 1] + da[:, 0],
                    chi[:, 3], -self.k2 * chi[:, 2] - self.k1 * chi[:, 3] + da[:, 1],
                ], axis=1)
            elif aware:  # the rate of the exact update over the sample period
                R = jnp.asarray(self.chi_rate)
                c = chi.reshape(chi.shape[0], 2, 2)  # (N, axis, (e, e'))
                dchi = (jnp.einsum("ij,naj->nai", R[:, :2], c)
                        + R[:, 2] * da[:, :, None]).reshape(chi.shape)
            if aware:
                aux["chi"] = chi
            aux["du"] = du
        derr = ErrorState(integral=rate, z_ref=jnp.zeros_like(state.error.z_ref))
        aux = {"e": e, "edot": edot, "integral": state.error.integral, **aux}
        if aware and dchi is None:
            dchi = jnp.zeros_like(chi)
        dstate = AdaptiveState(derr, dpH, dpG, jnp.zeros_like(state.phi_G0),
                               dchi if aware else None)
        return u, dstate, aux


jax.tree_util.register_dataclass(
    AdaptiveFuzzy,
    data_fields=["k1", "k2", "gamma1", "gamma2", "r", "P", "m_guess", "J_guess", "L",
                 "g_margin", "D_H", "D_G", "eps", "pull", "leak_H", "leak_G", "s_deadzone",
                 "normalize_g_update", "projection", "g_scaling", "h_basis", "g_basis",
                 "gradient_limit", "saturation", "anti_windup_rate", "chi_rate"],
    meta_fields=["error_start", "saturation_aware"],
)


def adaptive_fuzzy(
    m_guess, J_guess, L, *, n: int | None = None,
    k1: float = 15.0, k2: float = 4.0, gamma1: float = 15.0, gamma2: float = 15.0,
    Q=None, r: float = 0.05, rho: float = 0.2,
    law: str = "robust", g_start: str | None = None, g_margin=2.0,
    normalize_g_update: bool | None = None, projection: bool | None = None,
    g_scaling: bool | None = None, leak_H: float | None = None, leak_G: float | None = None,
    s_deadzone: float = 0.0, D_H: float = 20.0, D_G: float | None = None,
    eps: float | None = None, pull: float = 10.0, error_start: str = "paper",
    h_basis: FuzzyBasis | None = None, g_basis: FuzzyBasis | None = None,
    gradient_limit=None, saturation: Actuators | None = None,
    anti_windup_rate: float | None = None, saturation_aware: bool = False,
    dtype=jnp.float64,
) -> AdaptiveFuzzy:
    """Build :class:`AdaptiveFuzzy`, solving (45) for P (SciPy, once).

    Parameters
    ----------
    m_guess, J_guess, L : float or array_like, shape (N,)
        The controller's model: mass [kg], inertia [kg m^2], look-ahead distance [m].
    n : int, optional
        Number of robots N (needed when all three are scalars).
    k1, k2 : float
        Gains of the error dynamics (27) [1/s, 1/s^2]; the paper's 15 and 4.
    gamma1, gamma2 : float
        Adaptation rates of (43) and (44); the paper's 15 and 15.
    Q : array_like, shape (4, 4), optional
        Weight of (45) (default the identity).
    r, rho : float
        Attenuation of (42), (45)-(46); ``2 rho^2 >= r`` is checked.
    law : {"robust", "literal"}
        ``"literal"`` is the paper as printed (zero start, W = I, no normalisation, no
        leakage, no projection); ``"robust"`` the module docstring's changes.
    g_start : {"nominal", "zero"}, optional
        phi_G(0): the fit of :func:`nominal_phi_G` or 0 (default by ``law``).
    g_margin : float or (2,)
        Margins (c_F, c_tau) of the nominal start (default 2 for both columns).
    normalize_g_update, projection, g_scaling : bool, optional
        Switches of the robust law (default by ``law``).
    leak_H, leak_G : float, optional
        Leakage rates [1/s] of (43), (44) (default 1 for ``"robust"``, 0 for ``"literal"``).
    s_deadzone : float
        Dead-zone on |s| for the adaptation (0: none).
    D_H : float
        Radius of the ball Omega_H of phi_H: |Hhat| <= D_H |zeta_H| [m/s^2]. The default
        20 holds the offline optimum of H of (32) for |z'| <= 1 m/s.
    D_G : float, optional
        Radius of Omega_G of psi = phi_G S; default 4 |psi(0)| of the largest nominal
        start (it then holds the true psi* for guesses off by up to 4x).
    eps : float, optional
        Lower bound kept on det Ghat [1/(kg^2 m)]; default a quarter of the smallest
        det Ghat(theta) of the nominal start over the theta grid.
    pull : float
        Radial return rate [1/s] into a ball after a discrete step overshoots it.
    error_start : {"paper", "zero"}
        e(0) = z(0) (the centroid is driven to the origin) or e(0) = 0, eq. (24).
    h_basis, g_basis : FuzzyBasis, optional
        Rule bases of (29) and (30) (default Tables 3a and 3b).
    gradient_limit : float or array_like, shape (N,), optional
        f_max [m^3] of the bounded gradient (module docstring); None: off.
    saturation : Actuators, optional
        The actuator limits the controller is designed for ((N,) fields); needed by
        ``anti_windup_rate`` and ``saturation_aware``.
    anti_windup_rate : float, optional
        k_aw [1/s] of the back-calculation of (24); None: off.
    saturation_aware : bool
        The auxiliary system of Chen, Ge and Ren (2011) (module docstring).
    dtype : dtype
        Float type of the controller's arrays.

    Returns
    -------
    AdaptiveFuzzy
        Raises ValueError (one line) for an unknown law, start or basis, sizes that do not
        match, or values out of range.
    """
    if law not in LAWS:
        raise ValueError(f"law={law!r}: use one of {LAWS}")
    if error_start not in ERROR_STARTS:
        raise ValueError(f"error_start={error_start!r}: use one of {ERROR_STARTS}")
    literal = law == "literal"
    g_start = ("zero" if literal else "nominal") if g_start is None else g_start
    if g_start not in G_STARTS:
        raise ValueError(f"g_start={g_start!r}: use one of {G_STARTS}")

    def pick(val, robust_default, literal_default):
        return (literal_default if literal else robust_default) if val is None else val

    normalize_g_update = bool(pick(normalize_g_update, True, False))
    projection = bool(pick(projection, True, False))
    g_scaling = bool(pick(g_scaling, True, False))
    leak_H = float(pick(leak_H, 1.0, 0.0))
    leak_G = float(pick(leak_G, 1.0, 0.0))

    h_basis = paper_h_basis() if h_basis is None else h_basis
    g_basis = paper_g_basis() if g_basis is None else g_basis
    if tuple(g_basis.variables) != ("theta",):
        raise ValueError(f"g_basis must have the single input ('theta',), got {g_basis.variables}")
    if tuple(h_basis.variables) != ("z_x", "z_y", "zdot_x", "zdot_y", "theta"):
        raise ValueError(
            "h_basis inputs must be ('z_x', 'z_y', 'zdot_x', 'zdot_y', 'theta'), "
            f"got {h_basis.variables}"
        )
    arrs = [np.asarray(a, float) for a in (m_guess, J_guess, L)]
    if n is None:
        n = max(a.size for a in arrs)
    try:
        m_guess, J_guess, L = (np.broadcast_to(a, (n,)).copy() for a in arrs)
    except ValueError:
        raise ValueError(
            f"m_guess, J_guess, L have sizes {[a.size for a in arrs]}: give scalars or {n} values"
        ) from None
    for name, a in (("m_guess", m_guess), ("J_guess", J_guess), ("L", L)):
        if np.any(~np.isfinite(a)) or np.any(a <= 0):
            raise ValueError(f"{name}={a.tolist()} must be positive and finite")
    margin = np.broadcast_to(np.asarray(g_margin, float), (2,)).copy()
    if np.any(~np.isfinite(margin)) or np.any(margin <= 0):
        raise ValueError(f"g_margin={g_margin} must be positive (1: the plain fit, 2: the default)")
    for name, val in (("gamma1", gamma1), ("gamma2", gamma2), ("D_H", D_H), ("pull", pull),
                      ("leak_H", leak_H), ("leak_G", leak_G), ("s_deadzone", s_deadzone)):
        if not (np.isfinite(val) and val >= 0):
            raise ValueError(f"{name}={val} must be finite and >= 0")
    P = solve_riccati(k1, k2, Q, r, rho)

    phi0 = np.asarray(nominal_phi_G(g_basis, m_guess, J_guess, L)) * margin  # (N, n_G, 2, 2)
    if D_G is None:
        S = np.stack([m_guess, J_guess / L], 1) if g_scaling else np.ones((n, 2))
        D_G = 4.0 * float(np.sqrt(np.sum((phi0 * S[:, None, None, :]) ** 2, axis=(1, 2, 3))).max())
    if eps is None:
        Z = basis_matrix_host(g_basis, theta_grid()[:, None])
        G = np.einsum("tk,nkab->ntab", Z, phi0)
        eps = 0.25 * float(np.min(G[..., 0, 0] * G[..., 1, 1] - G[..., 0, 1] * G[..., 1, 0]))
    if not (np.isfinite(D_G) and D_G > 0):
        raise ValueError(f"D_G={D_G} must be positive")
    if not (np.isfinite(eps) and eps >= 0):
        raise ValueError(f"eps={eps} must be >= 0 (the nominal start is singular somewhere)")
    if g_start == "zero":
        margin = np.zeros(2)
    if saturation is None and anti_windup_rate is not None:
        raise ValueError(
            "anti_windup_rate needs the actuator limits the controller is designed for: pass "
            "saturation (an Actuators)"
        )
    if anti_windup_rate is not None and not (np.isfinite(anti_windup_rate)
                                             and anti_windup_rate > 0):
        raise ValueError(f"anti_windup_rate={anti_windup_rate} must be finite and > 0")
    if gradient_limit is not None:
        gl = np.broadcast_to(np.asarray(gradient_limit, float), (n,))
        if np.any(~(gl > 0)):
            raise ValueError(f"gradient_limit={gradient_limit} must be > 0 (inf: off)")
        gradient_limit = const(gl, dtype)

    def a(x):
        return const(x, dtype)

    return AdaptiveFuzzy(
        k1=a(k1), k2=a(k2), gamma1=a(gamma1), gamma2=a(gamma2), r=a(r), P=a(P),
        m_guess=a(m_guess), J_guess=a(J_guess), L=a(L), g_margin=a(margin), D_H=a(D_H),
        D_G=a(D_G), eps=a(eps), pull=a(pull), leak_H=a(leak_H), leak_G=a(leak_G),
        s_deadzone=a(s_deadzone), normalize_g_update=jnp.asarray(normalize_g_update),
        projection=jnp.asarray(projection), g_scaling=jnp.asarray(g_scaling),
        h_basis=h_basis, g_basis=g_basis, error_start=error_start,
        gradient_limit=gradient_limit, saturation=saturation,
        anti_windup_rate=None if anti_windup_rate is None else a(anti_windup_rate),
        saturation_aware=bool(saturation_aware),
    )
