"""Adaptive fuzzy H-infinity controller (31), (42)-(44): laws by hand, projection, Examples
II/III."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phalanx.controllers.adaptive_fuzzy import (
    AdaptiveFuzzy,
    AdaptiveState,
    adaptive_fuzzy,
    approximation_error,
    det2,
    ghat,
    nominal_phi_G,
    optimal_parameters,
    project_ball,
    project_det,
    theta_grid,
)
from phalanx.controllers.base import Signals
from phalanx.controllers.feedback_linearization import ErrorState
from phalanx.model.actuators import ideal_actuators
from phalanx.model.events import Failures, no_disturbance, no_failures
from phalanx.model.formations import distance_table, polynomial_formation, regular_polygon
from phalanx.model.fuzzy import basis_matrix, paper_g_basis
from phalanx.model.lookahead import input_matrix
from phalanx.model.robots import RobotParams
from phalanx.model.sensing import Measurement, sensing_from_snr, true_measurement
from phalanx.sim import SimConfig, System, simulate_jit

jax.config.update("jax_enable_x64", True)

PI = np.pi
POSES = np.array([[0.6, -0.8, 0.3], [0.9, 0.4, 2.0], [-1.0, 1.0, -0.8],
                  [-0.5, -0.2, 1.2], [0.1, 0.9, -2.5], [-0.7, -0.9, 0.5]])
N = 6
PLANT0 = jnp.asarray(np.concatenate([POSES, np.zeros((N, 2))], axis=1))
FORM = polynomial_formation(distance_table(regular_polygon(6)))
CFG30 = SimConfig(dt=0.01, n_records=300, record_every=10, loop="continuous")


def robots(m=0.2, J=1.0, L=0.1):
    one = jnp.ones(N)
    return RobotParams(m * one, J * one, L * one)


def run(ctrl, rob=None, cfg=CFG30, snr=None, failures=None, seed=0):
    rob = robots() if rob is None else rob
    sys_ = System(rob, FORM, ctrl, sensing_from_snr(snr), no_disturbance(N),
                  no_failures(N) if failures is None else failures, ideal_actuators(N))
    return simulate_jit(sys_, PLANT0, jax.random.PRNGKey(seed), cfg)


def shape_error(z):
    """RMS over pairs of | |z_i - z_j| - target |, unit hexagon."""
    i, j = np.triu_indices(N, 1)
    d = np.linalg.norm(z[:, None] - z[None], axis=-1)
    return np.sqrt(np.mean((d[i, j] - np.asarray(FORM.target_distance)[i, j]) ** 2))


def shape_series(tr):
    zs = np.asarray(jax.vmap(lambda p: true_measurement(p, robots().L).z)(tr.plant))
    return np.array([shape_error(z) for z in zs])


# --- hand computations ---------------------------------------------------------------

def _sig(a, c, x):
    return 1.0 / (1.0 + np.exp(-a * (x - c)))


def zeta_by_hand(z, zd, th):
    """Table 2 / 3 evaluated directly (group-normalised), theta already in (-pi, pi]."""
    F1x = [_sig(-3, -0.5, z[0]), _sig(3, 0.5, z[0])]
    F1y = [_sig(-3, -0.5, z[1]), _sig(3, 0.5, z[1])]
    F3 = [_sig(-6, -0.6 * PI, th), np.exp(-0.9 * th**2), _sig(6, 0.6 * PI, th)]
    F2x = [_sig(-30, -0.15, zd[0]), np.exp(-30 * zd[0] ** 2), _sig(30, 0.15, zd[0])]
    F2y = [_sig(-30, -0.15, zd[1]), np.exp(-30 * zd[1] ** 2), _sig(30, 0.15, zd[1])]
    g1 = np.array([a * b * c for a in F1x for b in F1y for c in F3])
    g2 = np.array([a * b for a in F2x for b in F2y])
    zH = np.concatenate([g1 / g1.sum(), g2 / g2.sum()])
    zG = np.array(F3) / np.sum(F3)
    return zH, zG


def one_robot_case():
    """One robot, signals given by hand (no formation needed)."""
    th = 0.4
    z, zd = np.array([0.2, 0.1]), np.array([0.05, -0.02])
    L = 0.1
    omega = (-zd[0] * np.sin(th) + zd[1] * np.cos(th)) / L
    meas = Measurement(z=jnp.asarray(z[None]), zdot=jnp.asarray(zd[None]), theta=jnp.array([th]),
                       v=jnp.array([zd[0] * np.cos(th) + zd[1] * np.sin(th)]),
                       omega=jnp.array([omega]))
    sig = Signals(f=jnp.array([[0.1, -0.2]]), fdot=jnp.array([[0.3, 0.1]]))
    integral = np.array([0.01, 0.02])
    return meas, sig, integral, (z, zd, th)


def by_hand(ctrl, state, meas, sig, integral, zzt, robust):
    z, zd, th = zzt
    P = np.asarray(ctrl.P)
    e = z - 0.0 + integral                      # paper start: z_ref = 0
    ed = zd + np.asarray(sig.f[0])
    E = np.array([e[0], ed[0], e[1], ed[1]])
    s = P[[1, 3]] @ E                           # B^T P E
    zH, zG = zeta_by_hand(z, zd, th)
    pH, pG, pG0 = (np.asarray(a[0]) for a in (state.phi_H, state.phi_G, state.phi_G0))
    Hh = pH.T @ zH
    Gh = np.einsum("k,kab->ab", zG, pG)
    k1, k2, r = 15.0, 4.0, 0.05
    u = np.linalg.solve(Gh, Hh - np.asarray(sig.fdot[0]) - k1 * ed - k2 * e - s / r)
    g1 = g2 = 15.0
    dpH = -g1 * np.outer(zH, s)
    if robust:
        S = np.array([float(ctrl.m_guess[0]), float(ctrl.J_guess[0] / ctrl.L[0])])
        us = u / S
        dpG = g2 * zG[:, None, None] * np.outer(s, us)[None] / S / (1 + us @ us)
        dpH = dpH - 1.0 * pH
        dpG = dpG - 1.0 * (pG - pG0)
    else:
        dpG = g2 * zG[:, None, None] * np.outer(s, u)[None]
    return u, dpH, dpG, s


@pytest.mark.parametrize("law", ["literal", "robust"])
def test_one_step_against_the_equations_by_hand(law):
    meas, sig, integral, zzt = one_robot_case()
    ctrl = adaptive_fuzzy(0.3, 2.0, 0.1, n=1, law=law, g_start="nominal")
    st = ctrl.init(meas, sig)
    rng = np.random.default_rng(3)
    st = AdaptiveState(ErrorState(jnp.asarray(integral[None]), jnp.zeros((1, 2))),
                       jnp.asarray(0.3 * rng.normal(size=(1, 21, 2))), st.phi_G * 1.1, st.phi_G)
    u, dst, aux = jax.jit(ctrl.step)(0.0, st, meas, sig)
    u_h, dpH_h, dpG_h, s_h = by_hand(ctrl, st, meas, sig, integral, zzt, law == "robust")
    if law == "robust":  # projection must be inactive here for the plain formulas to apply
        assert float(jnp.sqrt(jnp.sum(st.phi_H**2))) < float(ctrl.D_H)
        assert float(aux["detG"][0]) > float(ctrl.eps)
    np.testing.assert_allclose(np.asarray(aux["BtPE"][0]), s_h, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(aux["u_a"][0]), -s_h / 0.05, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(u[0]), u_h, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(dst.phi_H[0]), dpH_h, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(np.asarray(dst.phi_G[0]), dpG_h, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(np.asarray(dst.error.integral[0]), [0.1, -0.2])
    np.testing.assert_array_equal(np.asarray(dst.phi_G0), 0.0)
    # one Euler step of h by hand
    h = 0.01
    np.testing.assert_allclose(np.asarray(st.phi_G[0] + h * dst.phi_G[0]),
                               np.asarray(st.phi_G[0]) + h * dpG_h, rtol=1e-12)


@pytest.mark.parametrize("leak", [0.0, 1.0])
def test_projected_rates_are_the_projections_of_the_laws(leak):
    """With phi_H and psi = phi_G S outside their balls, the controller's rates are
    project_ball of (43) and project_det(project_ball of (44) / S), as the module docstring
    writes them: the step takes <phi_H, dphi_H> from Hhat instead of summing over phi_H. No
    leakage: phi_H is pushed outward (the tangent projection and the pull act); with it,
    inward (the pull alone)."""
    meas, sig, integral, (z, zd, th) = one_robot_case()
    ctrl = adaptive_fuzzy(0.3, 2.0, 0.1, n=1, leak_H=leak, leak_G=leak)
    st0 = ctrl.init(meas, sig)
    err = ErrorState(jnp.asarray(integral[None]), jnp.zeros((1, 2)))
    _, _, aux0 = ctrl.step(0.0, AdaptiveState(err, st0.phi_H, st0.phi_G, st0.phi_G0), meas, sig)
    s = np.asarray(aux0["BtPE"][0])  # B^T P E does not depend on phi
    zH, zG = zeta_by_hand(z, zd, th)
    D_H, D_G, pull = float(ctrl.D_H), float(ctrl.D_G), float(ctrl.pull)
    out = -np.outer(zH, s)
    pH = 1.2 * D_H * out / np.linalg.norm(out)
    S = np.array([float(ctrl.m_guess[0]), float(ctrl.J_guess[0] / ctrl.L[0])])
    psi0 = np.asarray(st0.phi_G[0]) * S
    pG = np.asarray(st0.phi_G[0]) * (1.5 * D_G / np.linalg.norm(psi0))
    st = AdaptiveState(err, jnp.asarray(pH[None]), jnp.asarray(pG[None]), st0.phi_G0)
    u, dst, _ = jax.jit(ctrl.step)(0.0, st, meas, sig)
    dpH = -15.0 * np.outer(zH, s) - leak * pH
    assert (np.sum(pH * dpH) > 0) == (leak == 0.0)
    want_H = np.asarray(project_ball(jnp.asarray(pH), jnp.asarray(dpH), D_H, pull))
    us = np.asarray(u[0]) / S
    psi, pG0 = pG * S, np.asarray(st0.phi_G0[0])
    dpsi = 15.0 * zG[:, None, None] * np.outer(s, us)[None] / (1 + us @ us) - leak * (psi - pG0 * S)
    want_G = np.asarray(project_det(jnp.asarray(pG), project_ball(
        jnp.asarray(psi), jnp.asarray(dpsi), D_G, pull) / S, jnp.asarray(zG), ctrl.eps))
    assert np.linalg.norm(want_H - dpH) > 1e-3 * np.linalg.norm(dpH)  # the projection acted
    assert np.linalg.norm(want_G * S - dpsi) > 1e-3 * np.linalg.norm(dpsi)
    np.testing.assert_allclose(np.asarray(dst.phi_H[0]), want_H, rtol=1e-10,
                               atol=1e-12 * np.abs(want_H).max())
    np.testing.assert_allclose(np.asarray(dst.phi_G[0]), want_G, rtol=1e-10,
                               atol=1e-12 * np.abs(want_G).max())


def test_literal_law_numbers():
    """(43)-(44) as printed, on round numbers: phi = 0 except phi_G, s and u read off aux."""
    meas, sig, integral, zzt = one_robot_case()
    ctrl = adaptive_fuzzy(0.2, 1.0, 0.1, n=1, law="literal", g_start="nominal")
    st = ctrl.init(meas, sig)
    st = st._replace(error=ErrorState(jnp.asarray(integral[None]), jnp.zeros((1, 2))))
    u, dst, aux = jax.jit(ctrl.step)(0.0, st, meas, sig)
    s, uu = np.asarray(aux["BtPE"][0]), np.asarray(u[0])
    zH, zG = zeta_by_hand(*zzt)
    # dphi_H[k, a] = -15 zeta_H[k] s[a];  dphi_G[k, a, b] = 15 zeta_G[k] s[a] u[b]
    assert float(dst.phi_H[0, 4, 1]) == pytest.approx(-15 * zH[4] * s[1], rel=1e-12)
    assert float(dst.phi_G[0, 1, 0, 1]) == pytest.approx(15 * zG[1] * s[0] * uu[1], rel=1e-12)
    assert float(dst.phi_G[0, 2, 1, 0]) == pytest.approx(15 * zG[2] * s[1] * uu[0], rel=1e-12)


def test_aux_and_state_shapes():
    ctrl = adaptive_fuzzy(0.3, 0.5, 0.1, n=N)
    meas = true_measurement(PLANT0, robots().L)
    sig = Signals(*FORM.gradient_rate(meas.z, meas.zdot))
    st = ctrl.init(meas, sig)
    for leaf in jax.tree.leaves(st):
        assert leaf.shape[0] == N
    assert st.phi_H.shape == (N, 21, 2) and st.phi_G.shape == (N, 3, 2, 2)
    u, dst, aux = jax.jit(ctrl.step)(0.0, st, meas, sig)
    assert u.shape == (N, 2)
    assert jax.tree.structure(dst) == jax.tree.structure(st)
    shapes = {"e": (N, 2), "edot": (N, 2), "integral": (N, 2), "BtPE": (N, 2), "detG": (N,),
              "u_a": (N, 2), "Hhat": (N, 2), "Ghat": (N, 2, 2)}
    for k, shp in shapes.items():
        assert aux[k].shape == shp, k
    # the paper's error start: e(0) = z(0)
    np.testing.assert_allclose(aux["e"], meas.z)
    z0 = adaptive_fuzzy(0.3, 0.5, 0.1, n=N, error_start="zero")
    _, _, aux0 = jax.jit(z0.step)(0.0, z0.init(meas, sig), meas, sig)
    np.testing.assert_allclose(aux0["e"], 0.0, atol=1e-15)


# --- projection ------------------------------------------------------------------------

def test_project_ball_invariants():
    rng = np.random.default_rng(0)
    D, h = 2.0, 0.01
    for _ in range(200):
        phi = rng.normal(size=(3, 2, 2))
        phi *= rng.uniform(0.5, 1.5) * D / np.linalg.norm(phi)
        dphi = rng.normal(size=phi.shape) * rng.uniform(0.1, 50)
        out = np.asarray(project_ball(jnp.asarray(phi), jnp.asarray(dphi), D))
        n = np.linalg.norm(phi)
        if n < D:
            np.testing.assert_array_equal(out, dphi)
        else:
            assert np.sum(phi * out) <= 1e-9 * np.linalg.norm(dphi) * n
        assert np.linalg.norm(out) <= np.linalg.norm(dphi) * (1 + 1e-12)
        # an Euler step from the boundary overshoots by the tangent step's h^2 term only
        on = phi * (D / n) * (1 + 1e-12)  # on (not a rounding error inside) the boundary
        new = on + h * np.asarray(project_ball(jnp.asarray(on), jnp.asarray(dphi), D))
        assert np.sum(new**2) <= D**2 * (1 + 3e-12) + h**2 * np.sum(dphi**2) * (1 + 1e-9)
    # on the boundary and pushed straight out: frozen exactly
    phi = np.ones((2, 2)) * D / 2
    np.testing.assert_allclose(project_ball(jnp.asarray(phi), jnp.asarray(3 * phi), D), 0.0,
                               atol=1e-14)


def test_projected_euler_steps_stay_in_the_ball():
    """Many projected Euler steps (h = 0.01, |dphi| ~ 5) with outward updates: |phi| exceeds
    D only by what one step can add (h |dphi|) and the tangent steps' second-order excess,
    which the pull (10 1/s) keeps at about h |dphi|^2 / (2 D pull)."""
    rng = np.random.default_rng(1)
    D, h, pull = 1.0, 0.01, 10.0
    phi = jnp.asarray(rng.normal(size=(21, 2)) * 0.01)
    norms = []
    pball = jax.jit(project_ball)
    for _ in range(3000):
        dphi = jnp.asarray(rng.normal(size=(21, 2)) * 0.5) + 3.0 * phi / jnp.linalg.norm(phi)
        phi = phi + h * pball(phi, dphi, D, pull)
        norms.append(float(jnp.linalg.norm(phi)))
    norms = np.array(norms)
    assert norms.max() <= D + h * 6.0
    assert np.all(norms[-1000:] <= D * 1.02)
    assert norms[-1] >= 0.99 * D  # it did reach the boundary


def test_project_det_keeps_det_above_eps():
    zG = jnp.asarray(np.asarray(paper_g_basis()(jnp.array([0.7]))))
    phi = nominal_phi_G(paper_g_basis(), jnp.array([0.2]), jnp.array([1.0]), jnp.array([0.1]))[0]
    d0 = float(det2(ghat(zG, phi)))
    eps, h = 0.5 * d0, 0.01
    dets = []
    pdet = jax.jit(project_det)
    for _ in range(300):  # shrink Ghat: det falls at rate 2 det until the switch freezes it
        dphi = pdet(phi, -phi, zG, eps)
        phi = phi + h * dphi
        dets.append(float(det2(ghat(zG, phi))))
    dets = np.array(dets)
    assert dets.min() >= eps * (1 - h) ** 2 * (1 - 1e-12)
    assert dets[-1] == dets[-2]  # frozen
    # below eps an update that raises det passes unchanged
    up = project_det(phi, phi, zG, 2 * d0)
    np.testing.assert_array_equal(np.asarray(up), np.asarray(phi))
    # and one that lowers it is stopped
    np.testing.assert_array_equal(np.asarray(project_det(phi, -phi, zG, 2 * d0)), 0.0)


# --- offline fits ----------------------------------------------------------------------

def test_nominal_phi_G_is_the_least_squares_fit():
    gb = paper_g_basis()
    th = theta_grid(360)
    Z = np.asarray(basis_matrix(gb, jnp.asarray(th)[:, None]))
    m, J, L = 0.3, 2.0, 0.1
    Gs = np.stack([np.asarray(input_matrix(t, m, J, L)) for t in th]).reshape(-1, 4)
    want = np.linalg.lstsq(Z, Gs, rcond=None)[0].reshape(3, 2, 2)
    got = np.asarray(nominal_phi_G(gb, jnp.array([m]), jnp.array([J]), jnp.array([L])))[0]
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    # the corrected Gamma is used: at theta = 0 the fit has det > 0 (L/(mJ) > 0)
    assert float(det2(ghat(jnp.asarray(Z[180]), jnp.asarray(got)))) > 0


def test_optimal_parameters_and_w_prime():
    m, J, L = np.full(N, 0.2), np.full(N, 1.0), np.full(N, 0.1)
    pH, pG = optimal_parameters(m, J, L, n_samples=2000)
    assert pH.shape == (N, 21, 2) and pG.shape == (N, 3, 2, 2)
    np.testing.assert_allclose(pG[0], np.asarray(nominal_phi_G(
        paper_g_basis(), jnp.array([0.2]), jnp.array([1.0]), jnp.array([0.1])))[0], rtol=1e-9)
    pHb, pGb = optimal_parameters(m, J, L, n_samples=2000, D_H=0.5, D_G=3.0)
    assert np.linalg.norm(pHb[0]) <= 0.5 * (1 + 1e-9)
    assert np.linalg.norm(pGb[0]) <= 3.0 * (1 + 1e-9)
    # w' = (Hhat* - H) + (G - Ghat*) u + G d, by hand for one state
    rng = np.random.default_rng(2)
    plant = jnp.asarray(np.concatenate([POSES, rng.normal(size=(N, 2)) * 0.3], axis=1))
    meas = true_measurement(plant, jnp.asarray(L))
    u, d = rng.normal(size=(N, 2)), rng.normal(size=(N, 2))
    w = np.asarray(approximation_error(pH, pG, meas, jnp.asarray(u), jnp.asarray(d),
                                       jnp.asarray(m), jnp.asarray(J), jnp.asarray(L)))
    for i in range(N):
        z, zd, th, om = (np.asarray(a[i]) for a in (meas.z, meas.zdot, meas.theta, meas.omega))
        zH, zG = zeta_by_hand(z, zd, float(np.pi - np.mod(np.pi - th, 2 * np.pi)))
        H = om * np.array([zd[1], -zd[0]])
        G = np.asarray(input_matrix(th, 0.2, 1.0, 0.1))
        Gs = np.einsum("k,kab->ab", zG, pG[i])
        np.testing.assert_allclose(w[i], (pH[i].T @ zH - H) + (G - Gs) @ u[i] + G @ d[i],
                                   rtol=1e-9, atol=1e-12)


# --- builder -------------------------------------------------------------------------

def test_builder_checks():
    def one_line(fn, *words):
        with pytest.raises(ValueError) as info:
            fn()
        assert "\n" not in str(info.value)
        for w in words:
            assert w in str(info.value)

    one_line(lambda: adaptive_fuzzy(0.3, 0.5, 0.1, n=N, law="paper"), "law='paper'")
    one_line(lambda: adaptive_fuzzy(0.3, 0.5, 0.1, n=N, rho=0.1), "rho=0.1 is too small")
    one_line(lambda: adaptive_fuzzy(0.3, 0.5, 0.1, n=N, g_margin=0.0), "g_margin")
    one_line(lambda: adaptive_fuzzy(-0.3, 0.5, 0.1, n=N), "m_guess")
    one_line(lambda: adaptive_fuzzy(np.ones(4), 0.5, 0.1, n=N), "sizes")
    one_line(lambda: adaptive_fuzzy(0.3, 0.5, 0.1, n=N, g_start="one"), "g_start")
    one_line(lambda: adaptive_fuzzy(0.3, 0.5, 0.1, n=N, h_basis=paper_g_basis()), "h_basis")


def test_controller_cannot_see_the_plant():
    """Built from a guess only; its output is a function of the measurement alone."""
    names = {f.name for f in dataclasses.fields(AdaptiveFuzzy)}
    assert {"m_guess", "J_guess"} <= names and not names & {"m", "J", "robots", "plant"}
    ctrl = adaptive_fuzzy(0.3, 2.0, 0.1, n=N)
    state = PLANT0.at[:, 3:].set(jnp.asarray(np.random.default_rng(0).normal(size=(N, 2))))
    outs = []
    for m, J in [(0.2, 1.0), (0.05, 7.0)]:
        rob = robots(m, J)
        meas = true_measurement(state, rob.L)  # what is measured does not depend on m, J
        sig = Signals(*FORM.gradient_rate(meas.z, meas.zdot))
        outs.append(jax.jit(ctrl.step)(0.0, ctrl.init(meas, sig), meas, sig))
    for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# --- closed loop -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def example2_runs():
    """Example II: plant m = 0.2, J = 1, L = 0.1; guesses 50 % or more off; dt = 0.01 s, 30 s."""
    out = {}
    for mg, Jg in [(0.3, 2.0), (0.1, 0.5)]:
        out[(mg, Jg)] = run(adaptive_fuzzy(mg, Jg, 0.1, n=N))
    return out


def test_example2_converges(example2_runs):
    for guess, tr in example2_runs.items():
        assert int(tr.status) == 0, guess
        t, F = np.asarray(tr.t), np.asarray(tr.potential)
        assert F[0] > 40
        assert F[-1] < 1e-10, (guess, F[-1])          # measured ~2e-19 to 4e-19
        assert np.all(F[t >= 8.0] < 1e-3), guess       # measured: below 1e-3 from ~5 s on
        se = shape_series(tr)
        assert np.all(se[t >= 15.0] < 1e-3), guess     # the shape has settled
        assert se[-1] < 1e-6


def test_example2_controller_output_does_not_depend_on_the_plant(example2_runs):
    """Same controller, another plant: the first command is the same (same measurement),
    the runs then differ because the plants respond differently."""
    tr0 = example2_runs[(0.3, 2.0)]
    tr1 = run(adaptive_fuzzy(0.3, 2.0, 0.1, n=N), rob=robots(0.25, 1.3))
    np.testing.assert_array_equal(np.asarray(tr0.u_cmd[0]), np.asarray(tr1.u_cmd[0]))
    assert np.abs(np.asarray(tr0.plant[10]) - np.asarray(tr1.plant[10])).max() > 1e-3


def test_literal_zero_start_leaves_the_robots_where_they_are(example2_runs):
    tr = run(adaptive_fuzzy(0.3, 2.0, 0.1, n=N, law="literal"))
    assert int(tr.status) == 0
    np.testing.assert_array_equal(np.asarray(tr.u_cmd), 0.0)       # u = 0 for all t
    np.testing.assert_array_equal(np.asarray(tr.plant), np.asarray(PLANT0)[None].repeat(
        tr.plant.shape[0], 0))                                       # nothing moved
    np.testing.assert_array_equal(np.asarray(tr.cstate.phi_G), 0.0)  # (44) ~ u^T = 0
    assert float(tr.potential[-1]) == pytest.approx(float(tr.potential[0]))


def test_literal_law_with_a_nominal_start_diverges(example2_runs):
    """(44) as printed (unnormalised, no projection) blows phi_G up even from a good start."""
    tr = run(adaptive_fuzzy(0.3, 2.0, 0.1, n=N, law="literal", g_start="nominal"))
    assert int(tr.status) != 0
    assert float(tr.t_fail) < 5.0


def test_without_the_margin_the_fixed_step_loop_diverges(example2_runs):
    """g_margin = 1 with J_guess = 2 J: K = G Ghat^-1 ~ 2 pushes the fast mode out of RK4's
    stability region at dt = 0.01 s (the reason for the default margin of 2)."""
    tr = run(adaptive_fuzzy(0.3, 2.0, 0.1, n=N, g_margin=1.0))
    assert int(tr.status) != 0


@pytest.mark.skipif(not os.environ.get("PHALANX_SLOW_TESTS"),
                    reason="Example III (90 s, noise): set PHALANX_SLOW_TESTS=1")
def test_example3_noise_and_failure():
    cfg = SimConfig(dt=0.01, n_records=900, record_every=10, loop="continuous")
    fail = Failures(jnp.asarray([np.inf, np.inf, 0.0, np.inf, np.inf, np.inf]))
    for seed in range(3):
        tr = run(adaptive_fuzzy(0.3, 0.5, 0.1, n=N), cfg=cfg, snr=20.0, failures=fail, seed=seed)
        assert int(tr.status) == 0
        se = shape_series(tr)
        assert se[-1] < 0.1, (seed, se[-1])            # measured 0.017-0.047 over 32 seeds
        np.testing.assert_allclose(np.asarray(tr.plant[:, 2, :3]), POSES[2][None].repeat(
            tr.plant.shape[0], 0))                       # robot 3 never moved
