"""Formations: closed-form gradient and rate against autodiff; the literal (51) minimum."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from phalanx.model.formations import (
    PotentialFormation,
    autodiff_gradient_rate,
    distance_table,
    fit_similarity,
    knn_graph,
    points_from_distances,
    polynomial_formation,
    regular_polygon,
    table1_hexagon,
)

RNG = np.random.default_rng(7)


@pytest.mark.parametrize("n,graph,kappa", [(6, None, 0.0), (7, "knn", 0.0), (5, None, 0.3)])
def test_closed_form_matches_autodiff(n, graph, kappa):
    pts = regular_polygon(n, 1.3)
    w = knn_graph(pts, 2) if graph else None
    form = polynomial_formation(distance_table(pts), weights=w, kappa=kappa, c=0.5)
    z = jnp.asarray(RNG.normal(size=(n, 2)))
    zd = jnp.asarray(RNG.normal(size=(n, 2)))
    f, fd = form.gradient_rate(z, zd)
    f_ad, fd_ad = autodiff_gradient_rate(form, z, zd)
    np.testing.assert_allclose(f, f_ad, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(fd, fd_ad, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(form.gradient(z), f, atol=1e-12)


def test_gradient_matches_finite_difference():
    form = polynomial_formation(distance_table(regular_polygon(6)))
    z = RNG.normal(size=(6, 2))
    f = np.asarray(form.gradient(jnp.asarray(z)))
    h = 1e-6
    for i in range(6):
        for k in range(2):
            zp, zm = z.copy(), z.copy()
            zp[i, k] += h
            zm[i, k] -= h
            fd = (form.potential(jnp.asarray(zp)) - form.potential(jnp.asarray(zm))) / (2 * h)
            assert abs(fd - f[i, k]) < 1e-6 * max(1.0, abs(f[i, k]))


def test_potential_zero_at_target_and_invariant():
    pts = regular_polygon(6)
    form = polynomial_formation(distance_table(pts))
    assert float(form.potential(jnp.asarray(pts))) < 1e-24
    z = RNG.normal(size=(6, 2))
    a = 0.83
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    moved = z @ rot.T + np.array([3.0, -1.0])
    np.testing.assert_allclose(form.potential(jnp.asarray(moved)), form.potential(jnp.asarray(z)),
                               rtol=1e-12)
    # sum of gradients vanishes: translation invariance
    np.testing.assert_allclose(np.sum(np.asarray(form.gradient(jnp.asarray(z))), axis=0), 0.0,
                               atol=1e-10)


def test_literal_table1_minimum_is_a_smaller_hexagon():
    """(51) as printed: minimum is a regular hexagon of side about 0.749 with F about 1.337."""
    form = polynomial_formation(
        distance_table(regular_polygon(6)), distance_mode="literal", literal_table=table1_hexagon()
    )
    res = minimize(
        lambda x: float(form.potential(jnp.asarray(x.reshape(6, 2)))),
        regular_polygon(6).ravel(),
        jac=lambda x: np.asarray(form.gradient(jnp.asarray(x.reshape(6, 2)))).ravel(),
        method="BFGS", options={"gtol": 1e-12},
    )
    z = res.x.reshape(6, 2)
    sides = np.linalg.norm(z - np.roll(z, -1, axis=0), axis=1)
    np.testing.assert_allclose(res.fun, 1.337, atol=2e-3)
    np.testing.assert_allclose(sides, 0.749, atol=2e-3)


def test_user_potential_through_autodiff():
    pts = regular_polygon(5)
    poly = polynomial_formation(distance_table(pts))

    def fn(z, d):
        zij = z[:, None, :] - z[None, :, :]
        return 0.5 * jnp.sum((jnp.sum(zij**2, -1) - d) ** 2 * (1 - jnp.eye(5)))

    user = PotentialFormation(fn=fn, params=poly.d, target_distance=poly.target_distance)
    z = jnp.asarray(RNG.normal(size=(5, 2)))
    zd = jnp.asarray(RNG.normal(size=(5, 2)))
    for a, b in zip(user.gradient_rate(z, zd), poly.gradient_rate(z, zd), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11)


def test_mds_and_similarity_fit_recover_shape():
    pts = regular_polygon(6, 2.0, 0.3)
    rec = points_from_distances(distance_table(pts))
    np.testing.assert_allclose(distance_table(rec), distance_table(pts), atol=1e-9)
    a = 1.1
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    z = pts @ rot.T + 0.5
    np.testing.assert_allclose(fit_similarity(z, pts), z, atol=1e-9)
