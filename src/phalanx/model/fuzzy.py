"""Fuzzy basis functions: membership functions, rule grids, normalised basis vectors.

A fuzzy logic system with singleton fuzzifier, product inference and centre-average
defuzzifier is linear in its rule consequents (Wang 1997; the paper's (29)-(30)):

    y(x) = phi^T zeta(x),    zeta_l(x) = w_l(x) / sum_{l' in group(l)} w_l'(x),
    w_l(x) = prod_{v in rule l} mu_{A_l^v}(x_v).

This module builds ``zeta``. The pieces, all immutable pytrees (the numeric parameters
are leaves, the names are static):

- :class:`FuzzySet`: one membership function on one input variable, ``kind`` + ``params``.
  Kinds (``x`` the input, parameters in order):

  ============  ===================  =================================================
  kind          params               mu(x)
  ============  ===================  =================================================
  sigmoid       (a, c)               1 / (1 + exp(-a (x - c)))
  gaussian      (c, sigma)           exp(-(x - c)^2 / (2 sigma^2))
  gaussian_k    (c, k)               exp(-k (x - c)^2)             (Table 2 is written so)
  bell          (a, b, c)            1 / (1 + |(x - c) / a|^(2 b))
  triangle      (a, b, c)            max(min((x - a)/(b - a), (c - x)/(c - b)), 0)
  trapezoid     (a, b, c, d)         max(min((x - a)/(b - a), 1, (d - x)/(d - c)), 0)
  custom        any                  ``fn(x, params)``, a JAX function given by the user
  ============  ===================  =================================================

- :class:`RuleGrid`: a group of rules, the Cartesian product of sets over some variables
  ("IF x1 is A AND x2 is B ..."), ordered row-major (the first variable varies slowest).
- :class:`FuzzyBasis`: the input variables (in the order a vector input uses), the sets,
  the groups, which variables are angles (wrapped to (-pi, pi] before evaluation) and
  whether each group is normalised on its own (``normalize=True``, the default: each
  group's entries then sum to 1, so ``y`` stays linear in ``phi``). ``zeta`` is the
  concatenation of the groups.

The paper's Table 2 (13 sets) and Table 3 (rule bases) are :func:`paper_sets`,
:func:`paper_h_basis` (21 entries: 12 rules over (z_x, z_y, theta) normalised among
themselves, then 9 over (zdot_x, zdot_y) normalised among themselves) and
:func:`paper_g_basis` (3 rules over theta). The paper does not say how the 21 are
normalised; normalising each group on its own is the choice of the design notes
(section 4).

Three sets over theta cannot represent sin theta: the least-squares fit of the input
matrix Gamma(theta) with :func:`paper_g_basis` has its determinant fall to about a tenth
of det Gamma near theta = +-pi/2 (see :mod:`phalanx.controllers.adaptive_fuzzy`).
:func:`uniform_angle_basis` (n periodic Gaussians, not in the paper) is a richer
alternative.

:func:`validate_basis` checks a rule base before any evaluation and raises a
``ValueError`` with one line naming the bad set or variable; it runs when a
:class:`FuzzyBasis` is built.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from phalanx.arrays import const
from phalanx.model.robots import wrap_angle

# number of parameters of each built-in kind (None: any)
KINDS: dict[str, int | None] = {
    "sigmoid": 2,
    "gaussian": 2,
    "gaussian_k": 2,
    "bell": 3,
    "triangle": 3,
    "trapezoid": 4,
    "custom": None,
}

# a group sum below this is treated as this (no division by zero far outside all sets)
_TINY = 1e-300


@dataclasses.dataclass(frozen=True)
class FuzzySet:
    """One membership function ``mu(x)`` on the input variable ``variable``.

    name: unique name of the set (referenced by rule grids).
    variable: name of the input variable it is defined on.
    kind: one of :data:`KINDS`.
    params: (p,) parameters, see the module table.
    fn: for ``kind="custom"`` only, a JAX function ``fn(x, params) -> mu`` in [0, 1].
    """

    name: str
    variable: str
    kind: str
    params: Array
    fn: Callable[[Array, Array], Array] | None = None

    def __call__(self, x: Array) -> Array:
        """mu(x) for a scalar (or any shape) x."""
        return membership(self.kind, self.params, x, self.fn)


jax.tree_util.register_dataclass(
    FuzzySet, data_fields=["params"], meta_fields=["name", "variable", "kind", "fn"]
)


def membership(kind: str, p: Array, x: Array, fn: Callable | None = None, xp=jnp) -> Array:
    """Evaluate a membership function of the given kind with parameters p at x.

    ``xp``: the array module, ``jax.numpy`` (default) or ``numpy`` (the built-in kinds on
    the host, :func:`basis_matrix_host`)."""
    if kind == "sigmoid":
        return jax.nn.sigmoid(p[0] * (x - p[1])) if xp is jnp else _expit(p[0] * (x - p[1]))
    if kind == "gaussian":
        return xp.exp(-0.5 * ((x - p[0]) / p[1]) ** 2)
    if kind == "gaussian_k":
        return xp.exp(-p[1] * (x - p[0]) ** 2)
    if kind == "bell":
        return 1.0 / (1.0 + xp.abs((x - p[2]) / p[0]) ** (2.0 * p[1]))
    if kind == "triangle":
        a, b, c = p[0], p[1], p[2]
        return xp.maximum(xp.minimum((x - a) / (b - a), (c - x) / (c - b)), 0.0)
    if kind == "trapezoid":
        a, b, c, d = p[0], p[1], p[2], p[3]
        return xp.maximum(xp.minimum(xp.minimum((x - a) / (b - a), 1.0), (d - x) / (d - c)), 0.0)
    if kind == "custom":
        if fn is None:
            raise ValueError("a 'custom' fuzzy set needs fn(x, params)")
        return fn(x, p)
    raise ValueError(f"unknown membership kind {kind!r}: use one of {sorted(KINDS)}")


def fuzzy_set(name: str, variable: str, kind: str, *params: float, fn=None) -> FuzzySet:
    """Build a :class:`FuzzySet`, e.g. ``fuzzy_set("slow", "v", "gaussian", 0.0, 0.1)``.

    Raises ValueError (one line) for an unknown kind or a wrong number of parameters."""
    if kind not in KINDS:
        raise ValueError(f"fuzzy set {name!r}: unknown kind {kind!r}; use one of {sorted(KINDS)}")
    n_p = KINDS[kind]
    if n_p is not None and len(params) != n_p:
        raise ValueError(
            f"fuzzy set {name!r}: kind {kind!r} takes {n_p} parameters, got {len(params)}"
        )
    if kind == "custom" and fn is None:
        raise ValueError(f"fuzzy set {name!r}: kind 'custom' needs fn(x, params)")
    if jax.config.jax_enable_x64:  # a host conversion and a device_put: nothing to compile
        p = const(np.asarray(params, dtype=np.float64))
    else:
        p = jnp.asarray(params, dtype=float)
    return FuzzySet(name, variable, kind, p, fn)


@dataclasses.dataclass(frozen=True)
class RuleGrid:
    """A group of rules: every combination of one set per variable (product inference).

    variables: the variables of the rule premises, e.g. ``("z_x", "z_y", "theta")``.
    sets: for each variable, the names of its sets used by the rules, e.g.
        ``(("F1_1", "F1_2"), ("F1_3", "F1_4"), ("F3_1", "F3_2", "F3_3"))``.
    The rules are ordered row-major: the first variable varies slowest.
    """

    variables: tuple[str, ...]
    sets: tuple[tuple[str, ...], ...]

    @property
    def n_rules(self) -> int:
        return int(np.prod([len(s) for s in self.sets])) if self.sets else 0


@dataclasses.dataclass(frozen=True)
class FuzzyBasis:
    """A rule base turned into a basis vector ``zeta(x)`` of length :attr:`n_rules`.

    variables: names of the input variables; a vector input lists them in this order.
    sets: the membership functions, :class:`FuzzySet` (unique names).
    groups: the rule groups, :class:`RuleGrid`; zeta is their concatenation.
    angles: variables wrapped to (-pi, pi] before evaluation (e.g. ``("theta",)``).
    normalize: divide each group's firing strengths by their sum (partition of unity
        per group); False gives the raw products.
    """

    variables: tuple[str, ...]
    sets: tuple[FuzzySet, ...]
    groups: tuple[RuleGrid, ...]
    angles: tuple[str, ...] = ()
    normalize: bool = True

    def __post_init__(self):
        # names and kinds only: jax rebuilds this pytree with batched or placeholder leaves
        validate_basis(self, check_params=False)

    @property
    def n_rules(self) -> int:
        return sum(g.n_rules for g in self.groups)

    @property
    def group_slices(self) -> tuple[slice, ...]:
        """Where each group's entries lie in zeta."""
        out, k = [], 0
        for g in self.groups:
            out.append(slice(k, k + g.n_rules))
            k += g.n_rules
        return tuple(out)

    def __call__(self, x: Array | Mapping[str, Array]) -> Array:
        """zeta(x) for one input: a vector (len(variables),) or a mapping name -> scalar."""
        return basis_vector(self, x)


jax.tree_util.register_dataclass(
    FuzzyBasis, data_fields=["sets"], meta_fields=["variables", "groups", "angles", "normalize"]
)


def validate_basis(basis: FuzzyBasis, check_params: bool = True) -> None:
    """Raise ValueError (one line) if the rule base references a set or variable that
    does not exist, a set sits on another variable than the rule uses it for, a kind is
    unknown, a set name is repeated or (``check_params``) a set has the wrong number of
    parameters. Runs when a :class:`FuzzyBasis` is built (names and kinds only)."""
    variables = tuple(basis.variables)
    if len(set(variables)) != len(variables):
        raise ValueError(f"fuzzy basis: repeated input variable in {variables}")
    for a in basis.angles:
        if a not in variables:
            raise ValueError(
                f"fuzzy basis: angle variable {a!r} is not an input variable; inputs: {variables}"
            )
    by_name: dict[str, FuzzySet] = {}
    for s in basis.sets:
        if not isinstance(s, FuzzySet):
            # jax may rebuild the pytree with placeholder leaves; nothing to check then
            return
        if s.name in by_name:
            raise ValueError(f"fuzzy basis: set name {s.name!r} is defined twice")
        if s.kind not in KINDS:
            raise ValueError(
                f"fuzzy set {s.name!r}: unknown kind {s.kind!r}; use one of {sorted(KINDS)}"
            )
        if s.kind == "custom" and s.fn is None:
            raise ValueError(f"fuzzy set {s.name!r}: kind 'custom' needs fn(x, params)")
        if s.variable not in variables:
            raise ValueError(
                f"fuzzy set {s.name!r} is on variable {s.variable!r}, which is not an input; "
                f"inputs: {variables}"
            )
        n_p = KINDS[s.kind]
        shape = getattr(s.params, "shape", None)
        if check_params and n_p is not None and shape is not None and tuple(shape) != (n_p,):
            raise ValueError(
                f"fuzzy set {s.name!r}: kind {s.kind!r} takes {n_p} parameters, got shape {shape}"
            )
        by_name[s.name] = s
    if not basis.groups:
        raise ValueError("fuzzy basis: no rule groups")
    for gi, g in enumerate(basis.groups):
        if len(g.variables) != len(g.sets) or not g.variables:
            raise ValueError(
                f"rule group {gi}: {len(g.variables)} variables but {len(g.sets)} lists of sets"
            )
        for var, names in zip(g.variables, g.sets, strict=True):
            if var not in variables:
                raise ValueError(
                    f"rule group {gi} uses variable {var!r}, which does not exist; "
                    f"inputs: {variables}"
                )
            if not names:
                raise ValueError(f"rule group {gi}: no sets for variable {var!r}")
            for nm in names:
                if nm not in by_name:
                    raise ValueError(
                        f"rule group {gi} references fuzzy set {nm!r}, which does not exist; "
                        f"defined sets: {sorted(by_name)}"
                    )
                if by_name[nm].variable != var:
                    raise ValueError(
                        f"rule group {gi} uses set {nm!r} for variable {var!r}, but it is "
                        f"defined on {by_name[nm].variable!r}"
                    )


def _inputs(basis: FuzzyBasis, x) -> dict[str, Array]:
    if isinstance(x, Mapping):
        missing = [v for v in basis.variables if v not in x]
        if missing:
            raise ValueError(f"fuzzy basis: input misses variables {missing}")
        vals = {v: jnp.asarray(x[v]) for v in basis.variables}
    else:
        x = jnp.asarray(x)
        if x.shape != (len(basis.variables),):
            raise ValueError(
                f"fuzzy basis: input shape {x.shape}, expected ({len(basis.variables)},) "
                f"for {basis.variables}"
            )
        vals = {v: x[i] for i, v in enumerate(basis.variables)}
    for a in basis.angles:
        vals[a] = wrap_angle(vals[a])
    return vals


def _memberships(basis: FuzzyBasis, vals: dict[str, Array]) -> Array:
    """mu of every set at its variable's value, (n_sets,), evaluated one kind at a time
    (a few vectorised operations instead of one per set: a smaller graph to compile)."""
    sets = basis.sets
    x = jnp.stack([vals[s.variable] for s in sets])
    parts, order = [], []
    for kind in KINDS:
        idx = [i for i, s in enumerate(sets) if s.kind == kind]
        if not idx:
            continue
        if kind == "custom":
            parts.append(jnp.stack([sets[i](x[i]) for i in idx]))
        else:
            p = jnp.stack([jnp.asarray(sets[i].params) for i in idx], axis=1)  # (n_p, k)
            parts.append(membership(kind, p, x[np.asarray(idx)]))
        order.extend(idx)
    mu = jnp.concatenate(parts)
    inverse = np.argsort(np.asarray(order))
    return mu[inverse]


def _group_index(basis: FuzzyBasis, g: RuleGrid) -> np.ndarray:
    """(n_rules_g, n_vars_g) indices into basis.sets of each rule's premises, row-major."""
    pos = {s.name: i for i, s in enumerate(basis.sets)}
    grids = np.meshgrid(*[np.arange(len(names)) for names in g.sets], indexing="ij")
    combos = np.stack([a.reshape(-1) for a in grids], axis=1)
    table = [[pos[nm] for nm in names] for names in g.sets]
    return np.array([[table[v][c] for v, c in enumerate(row)] for row in combos], dtype=int)


def firing_strengths(basis: FuzzyBasis, x) -> list[Array]:
    """Unnormalised product firing strengths, one (n_rules_g,) array per group."""
    mu = _memberships(basis, _inputs(basis, x))
    return [jnp.prod(mu[_group_index(basis, g)], axis=1) for g in basis.groups]


def basis_vector(basis: FuzzyBasis, x) -> Array:
    """zeta(x), (n_rules,): the groups' (normalised) firing strengths, concatenated."""
    ws = firing_strengths(basis, x)
    if basis.normalize:
        ws = [w * (1.0 / jnp.maximum(jnp.sum(w), _TINY)) for w in ws]
    return jnp.concatenate(ws)


# --- The paper's Tables 2 and 3 ------------------------------------------------------

H_VARIABLES = ("z_x", "z_y", "zdot_x", "zdot_y", "theta")
G_VARIABLES = ("theta",)


# the paper's sets per float width (JAX's default float type follows jax_enable_x64): the
# sets are immutable, so every controller shares them (a sweep builds hundreds)
_PAPER_SETS: dict[bool, tuple[FuzzySet, ...]] = {}


def paper_sets() -> tuple[FuzzySet, ...]:
    """The 13 membership functions of Table 2, named ``F{a}_{b}`` for F_a^b.

    F1_1, F1_2 on z_x; F1_3, F1_4 on z_y; F2_1..F2_3 on zdot_x; F2_4..F2_6 on zdot_y;
    F3_1..F3_3 on theta. E.g. F1_1: 1/(1 + exp(3 (z_x + 0.5))) = sigmoid(a=-3, c=-0.5).
    """
    x64 = bool(jax.config.jax_enable_x64)
    if x64 not in _PAPER_SETS:
        _PAPER_SETS[x64] = _make_paper_sets()
    return _PAPER_SETS[x64]


def _make_paper_sets() -> tuple[FuzzySet, ...]:
    pi = float(np.pi)
    return (
        fuzzy_set("F1_1", "z_x", "sigmoid", -3.0, -0.5),
        fuzzy_set("F1_2", "z_x", "sigmoid", 3.0, 0.5),
        fuzzy_set("F1_3", "z_y", "sigmoid", -3.0, -0.5),
        fuzzy_set("F1_4", "z_y", "sigmoid", 3.0, 0.5),
        fuzzy_set("F2_1", "zdot_x", "sigmoid", -30.0, -0.15),
        fuzzy_set("F2_2", "zdot_x", "gaussian_k", 0.0, 30.0),
        fuzzy_set("F2_3", "zdot_x", "sigmoid", 30.0, 0.15),
        fuzzy_set("F2_4", "zdot_y", "sigmoid", -30.0, -0.15),
        fuzzy_set("F2_5", "zdot_y", "gaussian_k", 0.0, 30.0),
        fuzzy_set("F2_6", "zdot_y", "sigmoid", 30.0, 0.15),
        fuzzy_set("F3_1", "theta", "sigmoid", -6.0, -0.6 * pi),
        fuzzy_set("F3_2", "theta", "gaussian_k", 0.0, 0.9),
        fuzzy_set("F3_3", "theta", "sigmoid", 6.0, 0.6 * pi),
    )


def paper_h_basis(normalize: bool = True) -> FuzzyBasis:
    """zeta_H of Table 3a: 21 entries over inputs (z_x, z_y, zdot_x, zdot_y, theta).

    Entries 0-11: IF z_x is F1^i AND z_y is F1^j AND theta is F3^k (i = 1, 2; j = 3, 4;
    k = 1, 2, 3; k fastest), normalised among themselves. Entries 12-20: IF zdot_x is
    F2^i AND zdot_y is F2^j (i = 1, 2, 3; j = 4, 5, 6), normalised among themselves.
    """
    sets = tuple(s for s in paper_sets())
    return FuzzyBasis(
        variables=H_VARIABLES,
        sets=sets,
        groups=(
            RuleGrid(("z_x", "z_y", "theta"),
                     (("F1_1", "F1_2"), ("F1_3", "F1_4"), ("F3_1", "F3_2", "F3_3"))),
            RuleGrid(("zdot_x", "zdot_y"), (("F2_1", "F2_2", "F2_3"), ("F2_4", "F2_5", "F2_6"))),
        ),
        angles=("theta",),
        normalize=normalize,
    )


def paper_g_basis(normalize: bool = True) -> FuzzyBasis:
    """zeta_G of Table 3b: 3 entries, IF theta is F3^k (k = 1, 2, 3), normalised."""
    sets = tuple(s for s in paper_sets() if s.variable == "theta")
    return FuzzyBasis(
        variables=G_VARIABLES,
        sets=sets,
        groups=(RuleGrid(("theta",), (("F3_1", "F3_2", "F3_3"),)),),
        angles=("theta",),
        normalize=normalize,
    )


def uniform_angle_basis(n: int, width: float | None = None) -> FuzzyBasis:
    """n periodic Gaussian sets evenly spaced on the circle, one group over ``theta``.

    Not in the paper: a richer alternative to Table 3b (with n >= 4 the normalised basis
    can follow cos and sin much better than three sets). Distances are taken on the
    circle, so the basis is continuous at theta = +-pi. width: sigma [rad], default
    spacing / 1.5.
    """
    if n < 2:
        raise ValueError(f"uniform_angle_basis: n={n}, need n >= 2")
    spacing = 2.0 * np.pi / n
    sigma = spacing / 1.5 if width is None else float(width)

    def periodic_gauss(x, p):
        d = wrap_angle(x - p[0])
        return jnp.exp(-0.5 * (d / p[1]) ** 2)

    centres = -np.pi + spacing * (np.arange(n) + 0.5)
    sets = tuple(
        fuzzy_set(f"A{i}", "theta", "custom", float(c), sigma, fn=periodic_gauss)
        for i, c in enumerate(centres)
    )
    return FuzzyBasis(
        variables=("theta",), sets=sets,
        groups=(RuleGrid(("theta",), (tuple(s.name for s in sets),)),),
        angles=("theta",),
    )


def h_inputs(z: Array, zdot: Array, theta: Array) -> Array:
    """The input vector of :func:`paper_h_basis` for one robot: (z_x, z_y, zdot_x, zdot_y,
    theta)."""
    return jnp.stack([z[0], z[1], zdot[0], zdot[1], theta])


@jax.jit
def basis_matrix(basis: FuzzyBasis, xs: Array) -> Array:
    """zeta at many inputs: xs (K, n_vars) -> (K, n_rules) (compiled)."""
    return jax.vmap(lambda x: basis_vector(basis, x))(jnp.asarray(xs))


def _expit(z: np.ndarray) -> np.ndarray:
    """1 / (1 + exp(-z)) without overflow."""
    e = np.exp(-np.abs(z))
    return np.where(z >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


def basis_matrix_host(basis: FuzzyBasis, xs) -> np.ndarray:
    """:func:`basis_matrix` evaluated on the host: xs (K, n_vars) -> (K, n_rules), float64.

    In NumPy for the built-in kinds (no compilation: for fits made once, when a controller
    is built or a run's criterion evaluated); a basis with a ``custom`` set goes through
    :func:`basis_matrix`. The same values to round-off.
    """
    xs = np.asarray(xs, np.float64)
    if any(s.kind == "custom" for s in basis.sets):
        return np.asarray(basis_matrix(basis, jnp.asarray(xs)), np.float64)
    cols = {v: xs[:, i] for i, v in enumerate(basis.variables)}
    for a in basis.angles:
        cols[a] = np.pi - np.mod(np.pi - cols[a], 2.0 * np.pi)  # robots.wrap_angle
    mu = np.stack([membership(s.kind, np.asarray(s.params, np.float64), cols[s.variable], xp=np)
                   for s in basis.sets], axis=1)  # (K, n_sets)
    ws = [np.prod(mu[:, _group_index(basis, g)], axis=2) for g in basis.groups]
    if basis.normalize:
        ws = [w / np.maximum(np.sum(w, axis=1, keepdims=True), _TINY) for w in ws]
    return np.concatenate(ws, axis=1)


def describe(basis: FuzzyBasis) -> list[dict[str, Any]]:
    """One dict per rule: its group, and the set used for each variable (for reports)."""
    rows = []
    for gi, g in enumerate(basis.groups):
        for combo in np.ndindex(*[len(s) for s in g.sets]):
            rows.append({"group": gi, **{v: g.sets[a][i] for a, (v, i) in
                                         enumerate(zip(g.variables, combo, strict=True))}})
    return rows
