"""The H-infinity criterion (46), evaluated on a run of the adaptive fuzzy controller.

    sum_i int_0^T E_i^T Q E_i dt
        <= sum_i [E_i(0)^T P E_i(0) + |phi~_Hi(0)|^2 / gamma1 + |phi~_Gi(0)|^2 / gamma2]
           + rho^2 sum_i int_0^T |w'_i|^2 dt                                          (46)

(the paper's stray "tr" dropped). The simulator knows the plant, so it evaluates both sides:

- E_i = [e1, e1', e2, e2'] from the TRUE states: e = z - z_ref + int f, e' = z' + f(z).
- phi* (32)-(33) is fitted offline by least squares to the true H and G
  (:func:`phalanx.controllers.adaptive_fuzzy.optimal_parameters`).
- w' is the whole unmodelled input of the error dynamics (38),

      B w' = E' - A E - B u_a(E) - B [(Hhat_t - Hhat*) - (Ghat_t - Ghat*) u],

  with E'' computed from the plant, z'' = Gamma (u + d) + omega (-z'_y, z'_x). Without noise or
  input nonlinearity this is exactly (34) + (41), w' = (Hhat* - H) + (G - Ghat*) u + G d; with
  noise, saturation or a dead-zone their effect is in w' too, as the paper's d_i is meant to hold.
- The G term of the right side uses the metric of the implemented law: the adaptation runs on
  psi = phi_G S with S = diag(m, J/L) of the guess (when the controller scales its inputs), so
  |phi~_G S|^2 / gamma2 is the term that (47) with that law makes decrease.

Failed robots are not controlled and are left out of both sides (``hinf_robots`` says which
were counted). The paper's proof assumes the literal law (44); with the normalised G update
and the projection the bound is not guaranteed by the proof, so it is checked, not assumed:
``hinf_ratio`` = lhs / rhs <= 1 when it holds.
"""

from __future__ import annotations

import contextlib
import contextvars

import jax
import jax.numpy as jnp
import numpy as np


def _trapz(y: np.ndarray, t: np.ndarray) -> float:
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t))) if len(t) > 1 else 0.0


def _record_terms(*args):
    """:func:`_record_terms_jit`, compiled at XLA's optimisation level 0 on CPU: it runs
    once per run, and compiles about 2x faster so (the same values to round-off)."""
    fn = _RECORD_TERMS.get(jax.default_backend())
    if fn is None:
        opts = {"xla_backend_optimization_level": 0} if jax.default_backend() == "cpu" else None
        fn = _RECORD_TERMS[jax.default_backend()] = jax.jit(_record_terms_jit,
                                                             compiler_options=opts)
    return fn(*args)


_RECORD_TERMS: dict = {}
_RECORD_TERMS_MANY: dict = {}
# True inside for_many_runs(): the criterion is compiled for runs in numbers
_MANY = contextvars.ContextVar("phalanx_hinf_many", default=False)


@contextlib.contextmanager
def for_many_runs():
    """Within this context the criterion is evaluated for runs in numbers (a batch's or a
    sweep's members): one program compiled at XLA's default level, the fuzzy bases inside
    it, instead of level 0 and the bases on the host (which a single run's cold start
    prefers). About 0.1 s more to compile once, about 20 ms less per run of 9000 records
    (bench/README.md); the same values to round-off."""
    token = _MANY.set(True)
    try:
        yield
    finally:
        _MANY.reset(token)


def _record_terms_many_jit(h_basis, g_basis, formation, m, J, L, plant, u, d):
    """:func:`_record_terms_jit` and the bases zeta_H (R, N, n_H), zeta_G (R, N, n_G) at
    the true states, in one compiled call."""
    from phalanx.model.fuzzy import basis_vector

    z, zd, theta, f, fdot, zdd = _record_terms_jit(formation, m, J, L, plant, u, d)
    shape = theta.shape
    xs = jnp.concatenate([z, zd, theta[..., None]], axis=-1).reshape(-1, 5)  # h_inputs
    zeta_H = jax.vmap(lambda x: basis_vector(h_basis, x))(xs).reshape(shape + (-1,))
    zeta_G = jax.vmap(lambda x: basis_vector(g_basis, x))(theta.reshape(-1, 1)).reshape(
        shape + (-1,))
    return z, zd, theta, f, fdot, zdd, zeta_H, zeta_G


def _record_terms_many(*args):
    fn = _RECORD_TERMS_MANY.get(jax.default_backend())
    if fn is None:
        fn = _RECORD_TERMS_MANY[jax.default_backend()] = jax.jit(_record_terms_many_jit)
    return fn(*args)


def _record_terms_jit(formation, m, J, L, plant, u, d):
    """Per record (R,) and robot (N,): the true z, z' (R, N, 2), f, f' of the formation and
    the plant's z'' = Gamma (u + d) + drift (R, N, 2); one compiled call."""
    from phalanx.model.lookahead import drift, input_matrix
    from phalanx.model.sensing import true_measurement

    meas = jax.vmap(lambda p: true_measurement(p, L))(plant)
    f, fdot = jax.vmap(formation.gradient_rate)(meas.z, meas.zdot)
    shape = plant.shape[:2]
    Gam = jax.vmap(jax.vmap(input_matrix))(
        plant[..., 2], *(jnp.broadcast_to(a, shape) for a in (m, J, L)))
    drift_ = jax.vmap(jax.vmap(drift))(plant, jnp.broadcast_to(L, shape))
    zdd = jnp.einsum("tnab,tnb->tna", Gam, u + d) + drift_
    return meas.z, meas.zdot, meas.theta, f, fdot, zdd


def _bases(h_basis, g_basis, z, zd, theta) -> tuple[np.ndarray, np.ndarray]:
    """The bases zeta_H (R, N, n_H) and zeta_G (R, N, n_G) at the true states, on the host
    (:func:`phalanx.model.fuzzy.basis_matrix_host`: no compilation)."""
    from phalanx.model.fuzzy import basis_matrix_host

    shape = theta.shape
    xs = np.concatenate([z, zd, theta[..., None]], axis=-1).reshape(-1, 5)  # h_inputs
    zeta_H = basis_matrix_host(h_basis, xs).reshape(shape + (-1,))
    zeta_G = basis_matrix_host(g_basis, theta.reshape(-1, 1)).reshape(shape + (-1,))
    return zeta_H, zeta_G


def hinf_criterion(built, traj, *, series: bool = False) -> dict:
    """Left and right side of (46) and their ratio, for a run of the adaptive controller.

    Parameters
    ----------
    built : phalanx.config.scenario.BuiltRun
        The run as built (its controller an adaptive fuzzy H-infinity controller).
    traj : phalanx.sim.core.Trajectory
        Its recorded trajectory (valid records only are used).
    series : bool
        Also return the arrays ``t`` (R,) [s], ``E`` (R, N, 4) and ``w_prime`` (R, N, 2).

    Returns
    -------
    dict
        ``hinf_lhs``, ``hinf_rhs`` (with its parts ``hinf_rhs_initial`` and
        ``hinf_rhs_disturbance``), ``hinf_ratio`` = lhs / rhs, ``hinf_holds``,
        ``hinf_w_rms`` and ``hinf_robots`` (the robots counted, 1-based)."""
    from phalanx.controllers.adaptive_fuzzy import optimal_parameters
    from phalanx.controllers.base import innermost
    from phalanx.model.riccati import error_matrices

    cfg = built.scenario.controller_config()
    ctrl = innermost(built.system.controller)
    nv = max(int(traj.n_valid), 2)
    t = np.asarray(traj.t)[:nv]
    plant = jnp.asarray(np.asarray(traj.plant)[:nv])
    u_cmd = np.asarray(traj.u_cmd)[:nv]
    u = jnp.asarray(np.asarray(traj.u)[:nv])
    d = jnp.asarray(np.asarray(traj.d)[:nv])
    aux = {k: np.asarray(v)[:nv] for k, v in traj.aux.items()}
    rob = built.system.robots
    m, J, L = (np.asarray(a) for a in (rob.m, rob.J, rob.L))
    n = m.shape[0]

    if _MANY.get():
        z, zd, theta, f, fdot, zdd, zeta_H, zeta_G = (np.asarray(a) for a in _record_terms_many(
            ctrl.h_basis, ctrl.g_basis, built.system.formation, rob.m, rob.J, rob.L, plant,
            u, d))
    else:
        z, zd, theta, f, fdot, zdd = (np.asarray(a) for a in _record_terms(
            built.system.formation, rob.m, rob.J, rob.L, plant, u, d))
        zeta_H, zeta_G = _bases(ctrl.h_basis, ctrl.g_basis, z, zd, theta)
    z_ref = np.zeros_like(z[0]) if ctrl.error_start == "paper" else z[0]
    e = z - z_ref + aux["integral"]
    ed = zd + f
    edd = zdd + fdot

    E = np.stack([e[..., 0], ed[..., 0], e[..., 1], ed[..., 1]], axis=-1)  # (R, N, 4)
    Q = cfg.Q_matrix()
    P = np.asarray(ctrl.P)
    _, B = error_matrices(cfg.k1, cfg.k2)
    s = E @ (P @ B)  # (R, N, 2) = B^T P E
    u_a = -s / cfg.r

    phi_H_star, phi_G_star = optimal_parameters(m, J, L, h_basis=ctrl.h_basis, g_basis=ctrl.g_basis)
    # the products as per-robot matrix products (BLAS): np.einsum loops over every index
    H_star = np.matmul(zeta_H.transpose(1, 0, 2), phi_H_star).transpose(1, 0, 2)
    nG = phi_G_star.shape[1]
    G_star = np.matmul(zeta_G.transpose(1, 0, 2), phi_G_star.reshape(n, nG, 4)).transpose(
        1, 0, 2).reshape(zeta_G.shape[:2] + (2, 2))
    w = (
        edd
        + cfg.k1 * ed
        + cfg.k2 * e
        - u_a
        - (aux["Hhat"] - H_star)
        + np.sum((aux["Ghat"] - G_star) * u_cmd[..., None, :], axis=-1)
    )

    fail = np.asarray(built.system.failures.fail_time)
    alive = fail > t[-1]
    EQE = np.sum((E @ Q) * E, axis=-1)  # (R, N): E^T Q E
    lhs_i = np.array([_trapz(EQE[:, i], t) for i in range(n)])
    w2_i = np.array([_trapz(np.sum(w[:, i] ** 2, axis=-1), t) for i in range(n)])
    phi_H0, phi_G0 = (np.asarray(a) for a in ctrl.initial_parameters(n))
    S = np.asarray(ctrl.input_scale())
    tH = (
        np.sum((phi_H0 - phi_H_star) ** 2, axis=(1, 2)) / float(cfg.gamma1)
        if cfg.gamma1 > 0
        else np.zeros(n)
    )
    tG = (
        np.sum(((phi_G0 - phi_G_star) * S[:, None, None, :]) ** 2, axis=(1, 2, 3))
        / float(cfg.gamma2)
        if cfg.gamma2 > 0
        else np.zeros(n)
    )
    e0 = np.sum((E[0] @ P) * E[0], axis=-1)
    lhs = float(np.sum(lhs_i[alive]))
    init = float(np.sum((e0 + tH + tG)[alive]))
    dist = float(cfg.rho**2 * np.sum(w2_i[alive]))
    rhs = init + dist
    out = {
        "hinf_lhs": lhs,
        "hinf_rhs": rhs,
        "hinf_ratio": lhs / rhs if rhs > 0 else float("inf"),
        "hinf_rhs_initial": init,
        "hinf_rhs_disturbance": dist,
        "hinf_w_rms": float(np.sqrt(np.sum(w2_i[alive]) / max(t[-1], 1e-12) / max(alive.sum(), 1))),
        "hinf_robots": [int(i) + 1 for i in np.nonzero(alive)[0]],
        "hinf_holds": bool(lhs <= rhs),
    }
    if series:
        out.update(t=t, E=E, w_prime=w)
    return out
