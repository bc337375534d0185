"""Sparse formations (neighbour lists, O(N k)) and the simulator's specialised fast path."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phalanx.sim as sim
from phalanx.controllers import FeedbackLinearization
from phalanx.model.actuators import ideal_actuators
from phalanx.model.events import Disturbance, Failures, no_disturbance, no_failures
from phalanx.model.formations import (
    SparseFormation,
    autodiff_gradient_rate,
    distance_table,
    lattice_points,
    polynomial_formation,
    regular_polygon,
    sparse_formation,
)
from phalanx.model.robots import RobotParams
from phalanx.model.sensing import draw_noise, measure, sensing_from_snr
from phalanx.sim import field

jax.config.update("jax_enable_x64", True)


def _random_state(n, seed):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.normal(size=(n, 2))), jnp.asarray(rng.normal(size=(n, 2)))


@pytest.mark.parametrize(
    "graph,k,kappa", [("knn", 3, 0.0), ("ring", 2, 0.0), ("knn", 4, 0.7)]
)
def test_closed_form_gradient_and_rate_match_autodiff(graph, k, kappa):
    pts = lattice_points(12, 0.8) if graph == "knn" else regular_polygon(12)
    form = sparse_formation(pts, graph=graph, k=k, kappa=kappa, c=0.5)
    z, zd = _random_state(12, 1)
    f, fd = form.gradient_rate(z, zd)
    fa, fda = autodiff_gradient_rate(form, z, zd)
    np.testing.assert_allclose(f, fa, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fd, fda, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(form.gradient(z), fa, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jax.grad(form.potential)(z), fa, rtol=1e-12, atol=1e-12)


def test_complete_graph_equals_the_dense_potential():
    pts = regular_polygon(7, 1.3, 0.2)
    sparse = sparse_formation(pts, graph="complete", kappa=0.3, c=1.0)
    dense = polynomial_formation(distance_table(pts), kappa=0.3, c=1.0)
    assert sparse.degree == 6 and float(jnp.sum(sparse.mask)) == 7 * 6
    z, zd = _random_state(7, 2)
    np.testing.assert_allclose(sparse.potential(z), dense.potential(z), rtol=1e-13)
    for a, b in zip(sparse.gradient_rate(z, zd), dense.gradient_rate(z, zd), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    i, j, t = sparse.shape_pairs()
    i2, j2, t2 = dense.shape_pairs()
    np.testing.assert_array_equal(i, i2)
    np.testing.assert_array_equal(j, j2)
    np.testing.assert_allclose(t, t2, rtol=1e-13)


def test_sparse_graph_equals_its_dense_weights_and_is_symmetric():
    pts = lattice_points(20)
    sparse = sparse_formation(pts, graph="knn", k=4)
    nbr, mask = np.asarray(sparse.nbr), np.asarray(sparse.mask) > 0
    edges = {(i, int(j)) for i in range(20) for j, m in zip(nbr[i], mask[i], strict=True) if m}
    assert all((j, i) in edges for i, j in edges)
    dense = sparse.to_polynomial()
    z, zd = _random_state(20, 3)
    np.testing.assert_allclose(sparse.potential(z), dense.potential(z), rtol=1e-12)
    for a, b in zip(sparse.gradient_rate(z, zd), dense.gradient_rate(z, zd), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11)


def test_sparse_formation_is_a_pytree_and_vmaps():
    form = sparse_formation(regular_polygon(6), graph="ring", k=2)
    leaves, tree = jax.tree.flatten(form)
    assert isinstance(jax.tree.unflatten(tree, leaves), SparseFormation)
    z = jnp.stack([_random_state(6, s)[0] for s in range(3)])
    batched = jax.vmap(SparseFormation.potential, in_axes=(None, 0))(form, z)
    np.testing.assert_allclose(batched[1], form.potential(z[1]))


def _system(form, n, **kw):
    ones = jnp.ones(n)
    rob = RobotParams(0.2 * ones, 1.0 * ones, 0.1 * ones)
    ctrl = FeedbackLinearization(jnp.asarray(15.0), jnp.asarray(4.0), rob.m, rob.J, rob.L, "zero")
    return sim.System(
        rob, form, ctrl, kw.get("sensing", sensing_from_snr(None)),
        kw.get("disturbance", no_disturbance(n)), kw.get("failures", no_failures(n)),
        kw.get("actuators", ideal_actuators(n)),
    )


def test_sparse_ring_formation_of_a_polygon_converges_to_its_shape():
    n = 10
    target = regular_polygon(n, 1.0)
    form = sparse_formation(target, graph="ring", k=3)
    rng = np.random.default_rng(7)
    poses = np.concatenate([target + rng.uniform(-0.25, 0.25, (n, 2)),
                            rng.uniform(-np.pi, np.pi, (n, 1))], 1)
    plant0 = jnp.asarray(np.concatenate([poses, np.zeros((n, 2))], 1))
    cfg = sim.SimConfig(dt=0.01, n_records=200, record_every=10)
    tr = sim.simulate_jit(_system(form, n), plant0, jax.random.PRNGKey(0), cfg)
    assert int(tr.status) == 0
    pot = np.asarray(tr.potential)
    assert pot[-1] < 1e-8 * pot[0]
    z = np.asarray(tr.plant[-1, :, :2]) + 0.1 * np.stack(
        [np.cos(tr.plant[-1, :, 2]), np.sin(tr.plant[-1, :, 2])], 1
    )
    # every distance of the shape, not only the edges' (the ring of width 3 is rigid)
    np.testing.assert_allclose(distance_table(z), distance_table(target), atol=1e-4)


def _example1(**kw):
    poses = np.array([[0.6, -0.8, 0.3], [0.9, 0.4, 2.0], [-1.0, 1.0, -0.8],
                      [-0.5, -0.2, 1.2], [0.1, 0.9, -2.5], [-0.7, -0.9, 0.5]])
    plant0 = jnp.asarray(np.concatenate([poses, np.zeros((6, 2))], 1))
    return _system(polynomial_formation(distance_table(regular_polygon(6))), 6, **kw), plant0


# one case of each feature in each loop by default, the others with PHALANX_SLOW_TESTS=1
_DEFAULT = {("noise", "continuous"), ("disturbance", "sampled"), ("failure", "continuous"),
            ("failure", "sampled")}


@pytest.mark.parametrize("case, loop", [
    pytest.param(c, lp, marks=() if (c, lp) in _DEFAULT else pytest.mark.slow)
    for c in ["plain", "noise", "disturbance", "failure"] for lp in ["sampled", "continuous"]])
def test_specialised_loop_matches_the_general_loop(case, loop):
    n = 6
    kw = {}
    if case == "noise":
        kw["sensing"] = sensing_from_snr(30.0)
    elif case == "disturbance":
        full = jnp.full((n, 2), 0.1)
        kw["disturbance"] = Disturbance(full, 2 * full, 5 * full, jnp.zeros((n, 2)), 0.5 * full)
    elif case == "failure":
        kw["failures"] = Failures(jnp.array([np.inf, np.inf, 0.0, np.inf, 1.0, np.inf]))
    system, plant0 = _example1(**kw)
    dt = 0.01 if loop == "continuous" else 0.002
    # 2 chunks of drawn-ahead noise; sub-steps in the sampled loop (the plant's RK4 only)
    # both compiled in the plainest form (the property is the features', not the CPU forms')
    cfg = sim.SimConfig(dt=dt, n_records=50, record_every=3,
                        substeps=2 if loop == "sampled" else 1, loop=loop, stages="looped",
                        fast_trig=False, cpu_rewrites=False)
    key = jax.random.PRNGKey(3)
    fast = sim.simulate_jit(system, plant0, key, cfg)
    general = sim.simulate_jit(system, plant0, key, cfg, features=sim.ALL_FEATURES)
    assert sim.system_features(system) != sim.ALL_FEATURES
    for a, b in zip(jax.tree.leaves(fast), jax.tree.leaves(general), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)


def test_noise_drawn_once_per_step_equals_measure():
    """The loop draws a step's noise once and measures every RK4 stage with those draws."""
    system, plant0 = _example1(sensing=sensing_from_snr(20.0))
    key = jax.random.PRNGKey(5)
    draws = draw_noise(key, 6, plant0.dtype)
    a = field._measure(system, plant0, draws)
    b = measure(plant0, system.robots.L, system.sensing, key)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
