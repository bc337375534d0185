"""Fuzzy basis functions: Table 2 memberships, Table 3 rule bases, normalisation, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phalanx.model.fuzzy import (
    FuzzyBasis,
    RuleGrid,
    basis_matrix,
    basis_matrix_host,
    basis_vector,
    describe,
    fuzzy_set,
    membership,
    paper_g_basis,
    paper_h_basis,
    paper_sets,
    uniform_angle_basis,
    validate_basis,
)

jax.config.update("jax_enable_x64", True)

PI = np.pi


def _wrap(t):
    return np.pi - np.mod(np.pi - t, 2 * np.pi)


def table2(zx, zy, vx, vy, th):
    """Table 2 written out by hand (numpy), theta wrapped to (-pi, pi]."""
    th = _wrap(th)
    F11 = 1 / (1 + np.exp(3 * (zx + 0.5)))
    F12 = 1 / (1 + np.exp(-3 * (zx - 0.5)))
    F13 = 1 / (1 + np.exp(3 * (zy + 0.5)))
    F14 = 1 / (1 + np.exp(-3 * (zy - 0.5)))
    F21 = 1 / (1 + np.exp(30 * (vx + 0.15)))
    F22 = np.exp(-30 * vx**2)
    F23 = 1 / (1 + np.exp(-30 * (vx - 0.15)))
    F24 = 1 / (1 + np.exp(30 * (vy + 0.15)))
    F25 = np.exp(-30 * vy**2)
    F26 = 1 / (1 + np.exp(-30 * (vy - 0.15)))
    F31 = 1 / (1 + np.exp(6 * (th + 0.6 * PI)))
    F32 = np.exp(-0.9 * th**2)
    F33 = 1 / (1 + np.exp(-6 * (th - 0.6 * PI)))
    return {"F11": F11, "F12": F12, "F13": F13, "F14": F14, "F21": F21, "F22": F22,
            "F23": F23, "F24": F24, "F25": F25, "F26": F26, "F31": F31, "F32": F32, "F33": F33}


def zeta_h_by_hand(x):
    m = table2(*x)
    g1 = np.array([m[a] * m[b] * m[c] for a in ("F11", "F12") for b in ("F13", "F14")
                   for c in ("F31", "F32", "F33")])
    g2 = np.array([m[a] * m[b] for a in ("F21", "F22", "F23") for b in ("F24", "F25", "F26")])
    return np.concatenate([g1 / g1.sum(), g2 / g2.sum()])


def zeta_g_by_hand(th):
    m = table2(0, 0, 0, 0, th)
    g = np.array([m["F31"], m["F32"], m["F33"]])
    return g / g.sum()


def random_inputs(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.concatenate([
        rng.uniform(-2, 2, (n, 2)), rng.uniform(-0.6, 0.6, (n, 2)),
        rng.uniform(-3 * PI, 3 * PI, (n, 1)),  # outside (-pi, pi]: wrapping is tested too
    ], axis=1)


def test_paper_h_basis_matches_table2_by_hand():
    basis = paper_h_basis()
    assert basis.n_rules == 21
    xs = random_inputs(200)
    got = np.asarray(basis_matrix(basis, jnp.asarray(xs)))
    want = np.stack([zeta_h_by_hand(x) for x in xs])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
    # a hand-checked point: z = 0, z' = 0, theta = 0
    z0 = np.asarray(basis_vector(basis, jnp.zeros(5)))
    s = 1 / (1 + np.exp(1.5))  # F1^1(0) = F1^2(0) ... = 1/(1 + e^1.5)
    th = np.array([1 / (1 + np.exp(6 * 0.6 * PI)), 1.0, 1 / (1 + np.exp(6 * 0.6 * PI))])
    np.testing.assert_allclose(z0[:12], np.tile(th / th.sum(), 4) / 4, rtol=1e-12)
    v = np.array([1 / (1 + np.exp(4.5)), 1.0, 1 / (1 + np.exp(4.5))])
    np.testing.assert_allclose(z0[12:], np.outer(v, v).ravel() / v.sum() ** 2, rtol=1e-12)
    assert s > 0


def test_paper_g_basis_matches_table2_by_hand():
    basis = paper_g_basis()
    assert basis.n_rules == 3
    ths = np.linspace(-3 * PI, 3 * PI, 301)
    got = np.asarray(basis_matrix(basis, jnp.asarray(ths)[:, None]))
    want = np.stack([zeta_g_by_hand(t) for t in ths])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


def test_host_basis_matches_the_compiled_one():
    """basis_matrix_host (NumPy, no compilation) against basis_matrix for every built-in
    kind, the paper's bases (theta far outside (-pi, pi]), an unnormalised basis, and a
    basis with a custom set (evaluated through JAX)."""
    rng = np.random.default_rng(3)
    kinds = (
        fuzzy_set("a", "x", "sigmoid", 40.0, 0.2), fuzzy_set("b", "x", "gaussian", 0.1, 0.3),
        fuzzy_set("c", "x", "gaussian_k", -0.2, 9.0), fuzzy_set("d", "y", "bell", 0.5, 2.0, 0.1),
        fuzzy_set("e", "y", "triangle", -1.0, 0.0, 2.0),
        fuzzy_set("f", "y", "trapezoid", -1.0, 0.0, 1.0, 3.0),
    )
    grid = (RuleGrid(("x", "y"), (("a", "b", "c"), ("d", "e", "f"))),)
    bump = fuzzy_set("f", "y", "custom", 2.0, fn=lambda x, p: jnp.exp(-p[0] * x**2))
    custom = kinds[:5] + (bump,)
    for basis in (paper_h_basis(), paper_g_basis(), paper_h_basis(normalize=False),
                  FuzzyBasis(("x", "y"), kinds, grid), FuzzyBasis(("x", "y"), custom, grid)):
        xs = rng.uniform(-3.0, 3.0, (400, len(basis.variables)))
        if "theta" in basis.variables:
            xs[:, basis.variables.index("theta")] *= 4.0
        got = basis_matrix_host(basis, xs)
        want = np.asarray(basis_matrix(basis, jnp.asarray(xs)))
        assert got.shape == want.shape == (400, basis.n_rules)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    # far on a sigmoid's flat side, where 1 / (1 + exp(-z)) would overflow
    big = basis_matrix_host(FuzzyBasis(("x", "y"), kinds, grid), np.array([[-1e3, 0.0]]))
    assert np.all(np.isfinite(big))


def test_partition_of_unity_per_group():
    hb = paper_h_basis()
    xs = random_inputs(300, seed=1)
    Z = np.asarray(basis_matrix(hb, jnp.asarray(xs)))
    sl = hb.group_slices
    assert [(s.start, s.stop) for s in sl] == [(0, 12), (12, 21)]
    np.testing.assert_allclose(Z[:, sl[0]].sum(1), 1.0, rtol=1e-13)
    np.testing.assert_allclose(Z[:, sl[1]].sum(1), 1.0, rtol=1e-13)
    assert np.all(Z >= 0)
    Zg = np.asarray(basis_matrix(paper_g_basis(), jnp.asarray(xs[:, 4:5])))
    np.testing.assert_allclose(Zg.sum(1), 1.0, rtol=1e-13)


def test_unnormalised_basis_gives_the_products():
    hb = paper_h_basis(normalize=False)
    x = np.array([0.3, -0.7, 0.1, -0.05, 2.0])
    m = table2(*x)
    got = np.asarray(basis_vector(hb, jnp.asarray(x)))
    assert got[0] == pytest.approx(m["F11"] * m["F13"] * m["F31"], rel=1e-12)
    assert got[11] == pytest.approx(m["F12"] * m["F14"] * m["F33"], rel=1e-12)
    assert got[12] == pytest.approx(m["F21"] * m["F24"], rel=1e-12)
    assert got[20] == pytest.approx(m["F23"] * m["F26"], rel=1e-12)


def test_rule_order_is_row_major_as_table3():
    rows = describe(paper_h_basis())
    assert rows[0] == {"group": 0, "z_x": "F1_1", "z_y": "F1_3", "theta": "F3_1"}
    assert rows[2] == {"group": 0, "z_x": "F1_1", "z_y": "F1_3", "theta": "F3_3"}
    assert rows[3] == {"group": 0, "z_x": "F1_1", "z_y": "F1_4", "theta": "F3_1"}
    assert rows[12] == {"group": 1, "zdot_x": "F2_1", "zdot_y": "F2_4"}
    assert rows[20] == {"group": 1, "zdot_x": "F2_3", "zdot_y": "F2_6"}


def test_theta_is_wrapped():
    gb = paper_g_basis()
    for t in (-2.0, 0.5, 3.0):
        a = np.asarray(gb(jnp.array([t])))
        b = np.asarray(gb(jnp.array([t + 2 * PI])))
        c = np.asarray(gb(jnp.array([t - 4 * PI])))
        np.testing.assert_allclose(a, b, rtol=1e-12)
        np.testing.assert_allclose(a, c, rtol=1e-12)


def test_mapping_input_and_jit_vmap():
    hb = paper_h_basis()
    x = np.array([0.3, -0.7, 0.1, -0.05, 2.0])
    named = dict(zip(hb.variables, x, strict=True))
    np.testing.assert_allclose(basis_vector(hb, named), basis_vector(hb, jnp.asarray(x)))
    f = jax.jit(jax.vmap(lambda xi: basis_vector(hb, xi)))
    np.testing.assert_allclose(f(jnp.asarray(x)[None]), basis_vector(hb, jnp.asarray(x))[None])


@pytest.mark.parametrize(
    "kind,params,fn",
    [
        ("sigmoid", (2.0, 0.5), lambda x: 1 / (1 + np.exp(-2 * (x - 0.5)))),
        ("gaussian", (0.2, 0.3), lambda x: np.exp(-((x - 0.2) ** 2) / (2 * 0.09))),
        ("gaussian_k", (0.1, 30.0), lambda x: np.exp(-30 * (x - 0.1) ** 2)),
        ("bell", (0.5, 2.0, 0.1), lambda x: 1 / (1 + np.abs((x - 0.1) / 0.5) ** 4)),
        ("triangle", (-1.0, 0.0, 2.0), lambda x: np.maximum(np.minimum((x + 1), (2 - x) / 2), 0)),
        ("trapezoid", (-1.0, 0.0, 1.0, 3.0),
         lambda x: np.maximum(np.minimum(np.minimum(x + 1, 1.0), (3 - x) / 2), 0)),
    ],
)
def test_membership_kinds(kind, params, fn):
    x = np.linspace(-3, 3, 61)
    got = np.asarray(membership(kind, jnp.asarray(params), jnp.asarray(x)))
    np.testing.assert_allclose(got, fn(x), rtol=1e-12, atol=1e-15)


def test_user_rule_base_with_custom_set():
    sets = (
        fuzzy_set("slow", "v", "gaussian", 0.0, 0.1),
        fuzzy_set("fast", "v", "custom", 0.1, fn=lambda x, p: 1 - jnp.exp(-(x / p[0]) ** 2)),
        fuzzy_set("left", "w", "sigmoid", -5.0, 0.0),
        fuzzy_set("right", "w", "sigmoid", 5.0, 0.0),
    )
    b = FuzzyBasis(("v", "w"), sets, (RuleGrid(("v", "w"), (("slow", "fast"), ("left", "right"))),))
    z = np.asarray(b(jnp.array([0.05, 0.2])))
    slow, fast = np.exp(-0.125), 1 - np.exp(-0.25)
    left, right = 1 / (1 + np.exp(1.0)), 1 / (1 + np.exp(-1.0))
    w = np.array([slow * left, slow * right, fast * left, fast * right])
    np.testing.assert_allclose(z, w / w.sum(), rtol=1e-12)


def test_uniform_angle_basis_partition_and_continuity():
    b = uniform_angle_basis(8)
    ths = np.linspace(-PI, PI, 101)
    Z = np.asarray(basis_matrix(b, jnp.asarray(ths)[:, None]))
    np.testing.assert_allclose(Z.sum(1), 1.0, rtol=1e-13)
    np.testing.assert_allclose(Z[0], Z[-1], atol=1e-12)  # -pi and pi are the same heading


def _one_line_error(fn, *words):
    with pytest.raises(ValueError) as info:
        fn()
    msg = str(info.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg
    return msg


def test_validation_errors_name_the_culprit():
    sets = paper_sets()
    vars_ = ("z_x", "z_y", "zdot_x", "zdot_y", "theta")
    _one_line_error(lambda: FuzzyBasis(vars_, sets, (RuleGrid(("z_x",), (("F1_9",),)),)),
                    "'F1_9'", "does not exist")
    _one_line_error(lambda: FuzzyBasis(vars_, sets, (RuleGrid(("speed",), (("F1_1",),)),)),
                    "'speed'", "does not exist")
    _one_line_error(lambda: FuzzyBasis(vars_, sets, (RuleGrid(("z_y",), (("F1_1",),)),)),
                    "'F1_1'", "'z_x'")
    _one_line_error(lambda: FuzzyBasis(("theta",), sets, (RuleGrid(("theta",), (("F3_1",),)),)),
                    "'F1_1'", "not an input")
    _one_line_error(lambda: FuzzyBasis(vars_, sets + sets[:1], (RuleGrid(("z_x",), (("F1_1",),)),)),
                    "'F1_1'", "twice")
    _one_line_error(lambda: FuzzyBasis(vars_, sets, (RuleGrid(("z_x", "z_y"), (("F1_1",),)),)),
                    "rule group 0")
    _one_line_error(lambda: FuzzyBasis(vars_, sets, ()), "no rule groups")
    _one_line_error(lambda: FuzzyBasis(vars_, sets, (RuleGrid(("z_x",), (("F1_1",),)),),
                                       angles=("phi",)), "'phi'")
    _one_line_error(lambda: fuzzy_set("a", "x", "cauchy", 1.0), "'cauchy'", "unknown kind")
    _one_line_error(lambda: fuzzy_set("a", "x", "sigmoid", 1.0), "takes 2 parameters")
    _one_line_error(lambda: fuzzy_set("a", "x", "custom", 1.0), "needs fn")
    # an explicit validation also checks the parameter count of sets built by hand
    from phalanx.model.fuzzy import FuzzySet

    bad = FuzzyBasis(("x",), (FuzzySet("a", "x", "sigmoid", jnp.ones(3)),),
                     (RuleGrid(("x",), (("a",),)),))
    _one_line_error(lambda: validate_basis(bad), "takes 2 parameters")
