"""Formation families (distance, displacement, bearing): closed-form gradients against
``jax.grad`` and rates against ``jax.jvp``, what each potential leaves free, the families as
pytrees under jit and vmap, the family-aware shape error, and runs from scenario files that
converge to their targets up to those invariances (the examples in examples/tasks/)."""

import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phalanx.analysis.metrics import shape_error_series
from phalanx.config.scenario import build, scenario_from_dict
from phalanx.model.formations import (
    BearingFormation,
    DisplacementFormation,
    PolynomialFormation,
    autodiff_gradient_rate,
    bearing_formation,
    bearing_laplacian,
    displacement_formation,
    distance_table,
    edge_weights,
    polynomial_formation,
    regular_polygon,
)
from phalanx.runner import run

RNG = np.random.default_rng(1616)
ROOT = Path(__file__).resolve().parents[1]
# the examples of the formation families (other files in examples/tasks/ show other things)
TASKS = [ROOT / "examples" / "tasks" / f"{name}.toml"
         for name in ("bearing", "displacement", "edges_distance")]
FAN6 = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [5, 0], [0, 2], [0, 3], [0, 4]])


def turn(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def make(family: str, graph: str, n: int = 6):
    p = regular_polygon(n, 1.2) + RNG.normal(scale=0.05, size=(n, 2))
    w = None if graph == "complete" else edge_weights(n, FAN6 if n == 6 else FAN6[:0])
    if family == "displacement":
        return displacement_formation(p, weights=w), p
    if family == "bearing":
        return bearing_formation(p, weights=w, scale_edge=(0, 3)), p
    return polynomial_formation(distance_table(p), weights=w), p


CASES = [(f, g) for f in ("distance", "displacement", "bearing") for g in ("complete", "edges")]


@pytest.mark.parametrize("family,graph", CASES)
def test_closed_form_matches_autodiff(family, graph):
    form, _ = make(family, graph)
    for _ in range(3):
        z = jnp.asarray(RNG.normal(size=(6, 2)))
        zd = jnp.asarray(RNG.normal(size=(6, 2)))
        f, fd = form.gradient_rate(z, zd)
        f_ad = jax.grad(form.potential)(z)
        _, fd_ad = jax.jvp(jax.grad(form.potential), (z,), (zd,))
        scale = 1.0 + float(jnp.abs(f_ad).max())
        np.testing.assert_allclose(f, f_ad, atol=1e-12 * scale)
        np.testing.assert_allclose(fd, fd_ad, atol=1e-12 * (1.0 + float(jnp.abs(fd_ad).max())))
        np.testing.assert_allclose(autodiff_gradient_rate(form, z, zd)[1], fd, atol=1e-11)
        # translation invariance: the gradient sums to zero
        assert float(jnp.abs(f.sum(axis=0)).max()) < 1e-11 * scale


def test_what_each_family_leaves_free():
    p = regular_polygon(5, 1.0) + RNG.normal(scale=0.05, size=(5, 2))
    c = p.mean(axis=0)
    moved = p + np.array([2.0, -3.0])
    turned = (p - c) @ turn(0.7).T + c
    half_turn = 2 * c - p  # turned by 180 degrees about the centroid
    bigger = 1.5 * (p - c) + c
    dist = polynomial_formation(distance_table(p))
    disp = displacement_formation(p)
    bear = bearing_formation(p, scale_edge=(1, 3))

    def F(form, z):
        return float(form.potential(jnp.asarray(z)))

    for form in (dist, disp, bear):
        assert F(form, p) < 1e-20 and F(form, moved) < 1e-20
    assert F(dist, turned) < 1e-20 and F(dist, half_turn) < 1e-20
    for form in (disp, bear):
        assert F(form, turned) > 0.1 and F(form, half_turn) > 0.1 and F(form, bigger) > 0.1
    # the bearing term alone leaves the scale free (its kernel: translations and scaling,
    # on a bearing rigid graph) and does not see a half turn (P_g = P_-g); the signed scale
    # term fixes both
    lb = bearing_laplacian(p, np.ones((5, 5)) - np.eye(5))
    ev = np.linalg.eigvalsh(lb)
    assert np.sum(ev < 1e-10) == 3 and ev[3] > 0.1
    for z in (bigger, half_turn):
        y = (z - p).ravel()
        assert abs(y @ lb @ y) < 1e-12
    assert np.sum(np.linalg.eigvalsh(np.asarray(bear.a)) < 1e-10) == 2  # translations only


def test_a_minimally_rigid_graph_holds_distances_only_locally():
    """The hexagon on the fan (ring and [1, 3], [1, 4], [1, 5]) is rigid, but triangle
    [1, 5, 6] folded over edge [1, 5] keeps every edge length: F = 0 and an edge shape error
    of 0 at another shape (what examples/tasks/edges_distance.toml avoids). Displacement
    and bearing targets have no such second shape: their potentials are quadratic."""
    p = regular_polygon(6)
    a, b = p[0], p[4]
    u = (b - a) / np.linalg.norm(b - a)
    folded = p.copy()
    v = p[5] - a
    folded[5] = a + 2 * (v @ u) * u - v  # robot 6 mirrored across the line of robots 1, 5
    w = edge_weights(6, FAN6)
    dist = polynomial_formation(distance_table(p), weights=w)
    assert float(dist.potential(jnp.asarray(folded))) < 1e-20
    assert shape_error_series(folded[None], dist.shape_pairs())[0] < 1e-12
    assert np.abs(distance_table(folded) - distance_table(p)).max() > 1.0
    for form in (displacement_formation(p, weights=w), bearing_formation(p, weights=w)):
        assert float(form.potential(jnp.asarray(folded))) > 0.1


@pytest.mark.parametrize("family", ["displacement", "bearing"])
def test_gradient_flow_reaches_the_target_up_to_translation(family):
    """z' = -f from a random start (explicit Euler in NumPy) ends at p + t, t the start's
    centroid minus p's: the flow keeps the centroid (sum f = 0)."""
    form, p = make(family, "edges")
    z = RNG.uniform(-2, 2, size=(6, 2))
    start = z.mean(axis=0)
    grad = jax.jit(form.gradient)
    for _ in range(3000):
        z = z - 0.02 * np.asarray(grad(jnp.asarray(z)))
    np.testing.assert_allclose(z.mean(axis=0), start, atol=1e-10)
    np.testing.assert_allclose(z - z.mean(axis=0), p - p.mean(axis=0), atol=1e-6)


def test_families_are_pytrees_under_jit_and_vmap():
    forms = [make(f, g)[0] for f, g in CASES]
    z = jnp.asarray(RNG.normal(size=(6, 2)))
    zd = jnp.asarray(RNG.normal(size=(6, 2)))
    step = jax.jit(lambda form, z, zd: form.gradient_rate(z, zd))
    for form in forms:
        leaves, tree = jax.tree.flatten(form)
        assert all(isinstance(x, jax.Array) for x in leaves)
        np.testing.assert_allclose(step(form, z, zd)[0], form.gradient_rate(z, zd)[0],
                                   atol=1e-12)
    for family in ("displacement", "bearing"):
        members = [make(family, "edges")[0] for _ in range(3)]
        batch = jax.tree.map(lambda *x: jnp.stack(x), *members)
        zs = jnp.stack([z, z + 1.0, 2.0 * z])
        f, fd = jax.vmap(lambda form, z: form.gradient_rate(z, zd))(batch, zs)
        for k, m in enumerate(members):
            np.testing.assert_allclose(f[k], m.gradient_rate(zs[k], zd)[0], atol=1e-12)
            np.testing.assert_allclose(fd[k], m.gradient_rate(zs[k], zd)[1], atol=1e-12)


def test_shape_error_measures_what_the_family_fixes():
    p = regular_polygon(6, 1.0)
    turned = p @ turn(0.5).T + 0.3
    for form, at_turn in ((polynomial_formation(distance_table(p)), 0.0),
                          (displacement_formation(p), None), (bearing_formation(p), None)):
        pairs = form.shape_pairs()
        e = shape_error_series(np.stack([p + 1.0, turned]), pairs)
        assert e[0] < 1e-12
        if at_turn is None:  # turned by 0.5 rad: each edge vector is off by 2 sin(0.25) |e|
            lengths = np.linalg.norm(pairs[2], axis=1)
            expect = np.sqrt(np.mean((2 * np.sin(0.25) * lengths) ** 2))
            assert e[1] == pytest.approx(expect, rel=1e-12)
        else:
            assert e[1] < 1e-12


def test_scenario_builds_each_family():
    base = {"robots": {"count": 6, "random": {"seed": 3}}, "simulation": {"duration": 1.0}}
    edges = (FAN6 + 1).tolist()
    want = {"distance": PolynomialFormation, "displacement": DisplacementFormation,
            "bearing": BearingFormation}
    for kind, cls in want.items():
        s = scenario_from_dict({**base, "formation": {
            "shape": "hexagon", "kind": kind, "graph": "edges", "edges": edges}})
        form = build(s).system.formation
        assert isinstance(form, cls)
        i, j, _ = form.shape_pairs()
        pairs = sorted(zip(i.tolist(), j.tolist(), strict=True))
        assert pairs == sorted(map(tuple, np.sort(FAN6, axis=1).tolist()))
    s = scenario_from_dict({**base, "formation": {"shape": "hexagon", "kind": "bearing",
                                                  "scale_edge": [2, 5]}})
    assert build(s).system.formation.scale_edge == (1, 4)


# --- runs from scenario files: the examples of examples/tasks/ ---------------------------


def test_there_is_an_example_per_family():
    for p in TASKS:
        assert p.read_text().startswith("# "), f"{p.name}: begin with a comment on what it shows"


@pytest.mark.parametrize("path", TASKS, ids=[p.stem for p in TASKS])
def test_example_converges_to_its_target_up_to_its_invariances(path):
    data = tomllib.loads(path.read_text())
    s = scenario_from_dict(data, str(path))
    r = run(s)
    m = r.metrics
    assert not m["diverged"]
    z = r.dataset["z"].values[-1]
    p = r.dataset["target_points"].values
    kind = s.formation.kind
    if kind in ("displacement", "bearing"):  # the shape itself, only translated
        np.testing.assert_allclose(z - z.mean(axis=0), p - p.mean(axis=0), atol=2e-3)
    else:  # distance targets on a rigid graph: all distances, not only the edges'
        np.testing.assert_allclose(distance_table(z), distance_table(p), atol=2e-3)
    assert m["shape_error"] < 1e-3
    assert m["settling_time_s"] is not None and m["settling_time_s"] < s.simulation.duration
