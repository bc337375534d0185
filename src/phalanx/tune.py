"""Gains tuned by gradient: the derivative of an objective of a run with respect to named
scenario parameters, and a projected descent on it with optax.

Parameters are dotted scenario fields, written as in sweep files (``controller.k1``,
``controller.model.m_error``, ``robots.m``, ``formation.radius``, ``robots.poses.0.1``) and
resolved as a sweep resolves its axes (:func:`phalanx.studies.sweep.plan.resolved_settings`
gives every field's value with the defaults filled in, :func:`~phalanx.studies.sweep.plan.
set_field` sets one). A parameter must hold a float; ``simulation.*`` settings choose the
program (step, steps, loop) rather than a value in it and have no gradient.

How the derivative is taken. The simulation is JAX; a scenario's build is not (validation,
NumPy, SciPy's solve of the Riccati-like equation (45) for the adaptive controller's P).
About a point p0 the run's differentiable inputs X (every float leaf of the built
:class:`~phalanx.sim.types.System`, the initial plant state and the objective's constants:
the shape pairs' targets, the settling threshold, the body radii, the obstacles) are written
as their first-order expansion in the parameters,

    X(p) = X(p0) + sum_k (p_k - p0_k) dX/dp_k,

so that the parameters are traced floats of the System that :func:`phalanx.sim.run` runs,
X(p0) is exactly the build of p0, and dJ/dp_k is the forward-mode derivative (``jax.jvp``)
of the run and its objective J along dX/dp_k: exact automatic differentiation through
every RK4 step, controller and actuator. dX/dp_k, the build's own derivative, is taken by
central differences of two builds (step h = :data:`BUILD_STEP` |p0_k|; one-sided, three
points, where p0_k -/+ h is outside the field's range). It is exact up to round-off (about
1e-11 relative) for leaves that are the parameter or linear in it (gains, masses, model
guesses, poses), and O(h^2), about 1e-8 relative, for what the build derives nonlinearly
(P of (45) from k1, k2, r, rho and Q; the adaptive controller's default D_G and eps from
g_margin). A parameter whose change alters anything but float values (a branch of the
build, the loop's shape) is refused. Forward mode costs one run per parameter and compiles
in a fraction of the time reverse mode takes (docs/differentiability.md).

Objectives, functions of the records (t_0 ... t_R) of the run, named alone or as a weighted
sum (``"final_potential+0.1*effort"``, ``"settling + 2*min_clearance"``):

- ``final_potential``: F(z(T)), eq. (3); the metric ``final_potential``.
- ``effort``: the integral of |u|^2 over the run, u = (F, tau) reaching the plant, summed
  over the robots (trapezoid on the records) [N^2 s, N^2 m^2 s]; the metric
  ``control_effort``.
- ``settling``: a smooth surrogate of the settling time [s],
  S = integral over the run of sigma(ln(e(t) / e*) / w) dt, with e(t) the shape error
  (the metric ``shape_error`` at every record), e* the settling threshold (2 % of the
  largest target length, as ``settling_time_s``), w = :data:`SETTLING_WIDTH` and sigma the
  logistic function. It is the time the shape error spends above e*, with a soft edge: when
  ln e falls through ln e* once, at the settling time T_s, at a steady rate, the integral
  of the symmetric edge is exactly T_s (for T_s and T - T_s long against w over that
  rate); it is smooth where the settling time jumps from record to record, and it keeps a
  gradient before the run settles at all.
- ``min_clearance``: a penalty on close approach [s], integral over the run of
  sum_c max(0, 1 - c(t) / delta)^2 dt over the clearances c of every pair of bodies, body
  and obstacle, body and wall (those of the metric ``min_clearance``), delta =
  :data:`CLEARANCE_MARGIN`: zero while every clearance stays at least delta, growing
  smoothly (continuous first derivative) as one falls below it.

Shapes: N robots, R records; plant (R, N, 5), u (R, N, 2), potential (R,), t (R,) [s].
:func:`gradient` returns dJ/dp; :func:`tune` runs the descent (optax's Adam on the
parameters relative to their start, p_k / |p0_k|, each step projected onto the bounds);
:func:`value` is J of :func:`phalanx.run`'s result (the reference of the tests' finite
differences). Needs the ``tune`` extra (optax) for :func:`tune` only.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from phalanx.errors import PhalanxError, ScenarioError


class TuneError(PhalanxError, ValueError):
    """A tuning request that cannot be carried out as given (one line: the parameter, the
    objective or the setting, and the fix)."""


OBJECTIVES = {
    "final_potential": "F(z(T)), eq. (3)",
    "settling": "smooth surrogate of the settling time [s]",
    "effort": "integral of |u|^2 dt over the run",
    "min_clearance": "penalty on clearances below the margin [s]",
}
"""The objectives' names and what each is (module docstring)."""
SETTLING_WIDTH = 0.25
"""w of the ``settling`` surrogate: the edge's width in ln(e / e*) (e 28 % above e* counts
as 0.73 of the time, e 28 % below as 0.27)."""
CLEARANCE_MARGIN = 0.05
"""delta of the ``min_clearance`` penalty [m]."""
SETTLING_FRACTION = 0.02
"""The settling threshold as a fraction of the largest target length (as the metrics')."""
BUILD_STEP = 1e-4
"""Relative step of the central differences of the build (module docstring)."""
OPTIMIZERS = ("adam", "sgd")


# --- Objectives ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Objective:
    """A weighted sum of named objectives: ``terms`` = ((weight, name), ...)."""

    terms: tuple[tuple[float, str], ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(name for _, name in self.terms)

    def __str__(self) -> str:
        return " + ".join(name if w == 1.0 else f"{w:g}*{name}" for w, name in self.terms)


def parse_objective(objective: str | Objective) -> Objective:
    """An objective from its text: a name of :data:`OBJECTIVES` or a weighted sum of them,
    ``"final_potential+0.1*effort"`` (weights finite and > 0, before or after ``*``).

    Raises ValueError (one line, with the nearest name) otherwise.
    """
    if isinstance(objective, Objective):
        return objective
    names = ", ".join(OBJECTIVES)
    if not isinstance(objective, str) or not objective.strip():
        raise TuneError(
            f"objective {objective!r}: give one of {names} or a weighted sum, "
            "e.g. 'final_potential+0.1*effort'"
        )
    terms: list[tuple[float, str]] = []
    for raw in objective.replace(" ", "").split("+"):
        if not raw:
            raise TuneError(
                f"objective {objective!r} has an empty term: write terms joined "
                "by '+', e.g. 'final_potential+0.1*effort'"
            )
        weight, name = 1.0, raw
        if "*" in raw:
            a, b = raw.split("*", 1)
            try:
                weight, name = float(a), b
            except ValueError:
                try:
                    weight, name = float(b), a
                except ValueError:
                    raise TuneError(
                        f"objective term {raw!r}: write it as WEIGHT*NAME, e.g. 0.1*effort"
                    ) from None
        if name not in OBJECTIVES:
            close = difflib.get_close_matches(name, list(OBJECTIVES), n=2, cutoff=0.4)
            hint = f"did you mean {' or '.join(close)}? " if close else ""
            raise TuneError(f"unknown objective {name!r}: {hint}use one of {names}")
        if not (math.isfinite(weight) and weight > 0):
            raise TuneError(f"objective term {raw!r}: the weight must be a finite number > 0")
        if name in (n for _, n in terms):
            raise TuneError(f"objective {objective!r} names {name!r} twice: give each once")
        terms.append((weight, name))
    return Objective(tuple(terms))


def _trapezoid(y, t):
    import jax.numpy as jnp

    return jnp.sum(0.5 * (y[1:] + y[:-1]) * jnp.diff(t))


def objective_terms(
    names: Iterable[str], t, plant, u, potential, L, consts: dict, static: dict
) -> dict:
    """The named objectives of a run's records (JAX; module docstring).

    Parameters
    ----------
    names
        Names of :data:`OBJECTIVES`.
    t, plant, u, potential
        The records: (R,) [s], (R, N, 5), (R, N, 2) [N, N m], (R,).
    L
        (N,) look-ahead distances [m].
    consts, static
        The objective's constants (:func:`objective_constants`): float arrays (targets,
        threshold, radii, obstacles; differentiated) and the rest (pair indices).

    Returns
    -------
    dict
        name -> () value.
    """
    import jax
    import jax.numpy as jnp

    out = {}
    for name in names:
        if name == "final_potential":
            out[name] = potential[-1]
        elif name == "effort":
            out[name] = _trapezoid(jnp.sum(u**2, axis=(1, 2)), t)
        elif name == "settling":
            th = plant[..., 2]
            z = jnp.stack([plant[..., 0] + L * jnp.cos(th), plant[..., 1] + L * jnp.sin(th)], -1)
            i, j = static["pair_i"], static["pair_j"]
            target = consts["targets"]
            if target.ndim == 2:  # displacement targets: the shape up to translation
                err = jnp.sqrt(jnp.sum((z[:, j] - z[:, i] - target) ** 2, axis=-1))
            else:
                err = jnp.abs(jnp.sqrt(jnp.sum((z[:, i] - z[:, j]) ** 2, axis=-1)) - target)
            e = jnp.sqrt(jnp.mean(err**2, axis=-1))
            above = jax.nn.sigmoid(jnp.log(e / consts["threshold"]) / SETTLING_WIDTH)
            out[name] = _trapezoid(above, t)
        elif name == "min_clearance":
            out[name] = _trapezoid(_clearance_penalty(plant[..., :2], consts, static), t)
        else:  # parse_objective refuses it first
            raise TuneError(f"unknown objective {name!r}")
    return out


def _clearance_penalty(xy, consts: dict, static: dict):
    """(R,) sum over all clearances c of max(0, 1 - c / delta)^2, xy (R, N, 2) [m]."""
    import jax
    import jax.numpy as jnp

    from phalanx.model.safety import polygon_nearest

    rho = consts["radius"]
    parts = []
    i, j = static["pair_i_all"], static["pair_j_all"]
    if len(i):
        d = jnp.sqrt(jnp.sum((xy[:, i] - xy[:, j]) ** 2, axis=-1))
        parts.append(d - rho[i] - rho[j])
    if consts["circles"].shape[0]:
        c = consts["circles"]
        d = jnp.sqrt(jnp.sum((xy[:, :, None, :] - c[:, :2]) ** 2, axis=-1))
        parts.append((d - c[:, 2] - rho[:, None]).reshape(xy.shape[0], -1))
    if consts["polygons"].shape[0]:

        def signed(p, verts):
            return polygon_nearest(p, verts)[0]

        s = jax.vmap(jax.vmap(jax.vmap(signed, (None, 0)), (0, None)), (0, None))(
            xy, consts["polygons"]
        )  # (R, N, P)
        parts.append((s - rho[:, None]).reshape(xy.shape[0], -1))
    if "arena" in consts:
        x0, x1, y0, y1 = (consts["arena"][k] for k in range(4))
        x, y = xy[..., 0], xy[..., 1]
        parts.append(
            jnp.concatenate([x - x0 - rho, x1 - x - rho, y - y0 - rho, y1 - y - rho], axis=-1)
        )
    if not parts:
        return jnp.zeros(xy.shape[:1], xy.dtype)
    c = jnp.concatenate(parts, axis=-1)
    return jnp.sum(jnp.maximum(0.0, 1.0 - c / CLEARANCE_MARGIN) ** 2, axis=-1)


def objective_constants(built, names: Iterable[str]) -> tuple[dict, dict]:
    """The constants an objective reads from a built run: (float arrays, the rest).

    Float arrays (differentiated with the System): ``targets`` (P,) target distances or
    (P, 2) displacements of the shape pairs, ``threshold`` () the settling threshold [m],
    ``radius`` (N,) body radii, ``circles`` (K, 3), ``polygons`` (Q, M, 2), ``arena`` (4,)
    where there is one [m]. The rest: pair indices.
    """
    import jax.numpy as jnp

    from phalanx.analysis.metrics import target_lengths
    from phalanx.model.safety import pad_polygons

    names = tuple(names)
    dtype = jnp.asarray(built.plant0).dtype
    formation = built.system.formation
    if "settling" in names and hasattr(formation, "segment_pairs"):
        raise TuneError(
            "objective 'settling' is for one target shape, and formation.schedule changes it: "
            "use final_potential (the last segment's) or remove the schedule"
        )
    i, j, target = formation.shape_pairs()
    target = np.asarray(target, float)
    largest = float(np.max(target_lengths((i, j, target)))) if len(target) else 1.0
    scene = built.scene
    n = int(np.shape(built.plant0)[0])
    ai, aj = np.triu_indices(n, k=1)
    consts = {
        "targets": jnp.asarray(target, dtype),
        "threshold": jnp.asarray(SETTLING_FRACTION * largest, dtype),
        "radius": jnp.asarray(np.asarray(scene.radius, float), dtype),
        "circles": jnp.asarray(np.asarray(scene.circles, float).reshape(-1, 3), dtype),
        "polygons": (
            pad_polygons(list(scene.polygons), dtype)
            if scene.polygons
            else jnp.zeros((0, 3, 2), dtype)
        ),
    }
    if scene.arena is not None:
        consts["arena"] = jnp.asarray(np.asarray(scene.arena, float), dtype)
    static = {"pair_i": np.asarray(i), "pair_j": np.asarray(j), "pair_i_all": ai, "pair_j_all": aj}
    return consts, static


def _records_of_traj(traj):
    return traj.t, traj.plant, traj.u, traj.potential


def value(scenario, objective: str | Objective = "final_potential", *, terms: bool = False):
    """The objective of :func:`phalanx.run`'s result (its records), without derivatives.

    Parameters
    ----------
    scenario
        A :class:`~phalanx.config.scenario.Scenario` or the path of its file.
    objective
        See :func:`parse_objective`.
    terms
        Also return each named term.

    Returns
    -------
    float, or (float, dict) with ``terms``
    """
    import jax.numpy as jnp

    from phalanx.runner import run

    s, _, _ = _as_scenario(scenario)
    obj = parse_objective(objective)
    result = run(s)
    if result.metrics.get("diverged"):
        raise TuneError(
            f"{s.name}: the run diverges ({result.metrics['divergence']['cause']} "
            f"at t = {result.metrics['divergence']['time_s']:g} s): no objective"
        )
    ds = result.dataset
    plant = np.stack([ds[k].values for k in ("x", "y", "theta", "v", "omega")], axis=-1)
    from phalanx.config.scenario import build

    b = build(s)
    consts, static = objective_constants(b, obj.names)
    vals = objective_terms(
        obj.names,
        jnp.asarray(ds["time"].values),
        jnp.asarray(plant),
        jnp.asarray(ds["u"].values),
        jnp.asarray(ds["potential"].values),
        jnp.asarray(b.system.robots.L),
        consts,
        static,
    )
    vals = {k: float(v) for k, v in vals.items()}
    total = float(sum(w * vals[name] for w, name in obj.terms))
    return (total, vals) if terms else total


# --- Parameters -----------------------------------------------------------------------------


def _lists(obj):
    """A model_dump with tuples as lists (so that set_field can change their entries)."""
    if isinstance(obj, dict):
        return {k: _lists(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_lists(v) for v in obj]
    return obj


def _as_scenario(scenario) -> tuple[Any, dict, str]:
    """(Scenario, its tables as a dict, where it comes from)."""
    from phalanx.config.scenario import Scenario, load_scenario, load_scenario_dict

    if isinstance(scenario, Scenario):
        return scenario, _lists(scenario.model_dump()), scenario.name
    if isinstance(scenario, (str, Path)):
        s = load_scenario(scenario)
        return s, load_scenario_dict(scenario), str(scenario)
    raise TuneError(f"scenario {scenario!r}: give a Scenario or the path of a scenario file")


def parameter_paths(params) -> list[str]:
    """``"controller.k1,controller.k2"`` or a sequence of paths -> the list of paths."""
    if isinstance(params, str):
        params = params.split(",")
    try:
        out = [str(p).strip() for p in params]
    except TypeError:
        raise TuneError(
            f"params {params!r}: give dotted scenario fields, e.g. 'controller.k1,controller.k2'"
        ) from None
    out = [p for p in out if p]
    if not out:
        raise TuneError(
            "no parameters: give dotted scenario fields, e.g. 'controller.k1,controller.k2'"
        )
    for p in out:
        if out.count(p) > 1:
            raise TuneError(f"parameter '{p}' is named twice: give each once")
    return out


def resolve_parameters(scenario, params) -> dict[str, float]:
    """The current value of each named parameter.

    Parameters
    ----------
    scenario
        A Scenario or the path of its file.
    params
        Dotted fields (a list, or one string joined by commas).

    Returns
    -------
    dict
        path -> float. Raises ValueError (one line) for an unknown path (naming the nearest
        float fields), a field that is unset, not a float, or a simulation setting.
    """
    from phalanx.studies.sweep.plan import resolved_settings

    s, _, _ = _as_scenario(scenario)
    flat = resolved_settings(s)
    floats = [
        k
        for k, v in flat.items()
        if isinstance(v, float) and not isinstance(v, bool) and not k.startswith("simulation.")
    ]
    out = {}
    for p in parameter_paths(params):
        if p.startswith("simulation."):
            raise TuneError(
                f"parameter '{p}': a simulation setting chooses the program (its step, steps "
                "and loop), not a value in it, and has no gradient: compare values with "
                "phalanx sweep"
            )
        if p not in flat:
            close = difflib.get_close_matches(p, floats, n=3, cutoff=0.5)
            hint = (
                f"did you mean {', '.join(close)}?"
                if close
                else "give a dotted scenario field that holds a float, e.g. controller.k1"
            )
            raise TuneError(f"unknown parameter '{p}' for this scenario: {hint}")
        v = flat[p]
        if v is None:
            raise TuneError(
                f"parameter '{p}' is not set in the scenario (none): give it a "
                "value there to tune it"
            )
        if isinstance(v, bool) or not isinstance(v, float):
            what = "true/false" if isinstance(v, bool) else type(v).__name__
            raise TuneError(
                f"parameter '{p}' = {v!r} is not a float ({what}): only float "
                "fields have a gradient"
            )
        out[p] = float(v)
    return out


def _variant(base: dict, values: Mapping[str, float], source: str):
    """The scenario of ``base`` with ``values`` set (validated: ScenarioError, one line)."""
    from phalanx.config.scenario import scenario_from_dict
    from phalanx.studies.sweep.plan import set_field

    d = copy.deepcopy(base)
    for p, v in values.items():
        set_field(d, p, float(v))
    return scenario_from_dict(d, source)


def field_bounds(scenario, path: str) -> tuple[float, float]:
    """The range a float field allows, from its schema: (lower, upper), -inf/inf where open.

    An exclusive bound b (``> b``) becomes b + 1e-3 |value - b| (never closer than 0.1 % of
    the distance the value starts at), so that a projected step stays valid.
    """
    import annotated_types as at
    from pydantic import BaseModel

    from phalanx.config.scenario import Scenario

    s, _, _ = _as_scenario(scenario)
    node: Any = Scenario
    info = None
    for part in path.split("."):
        if part.isdigit():
            continue
        if node is Scenario and part == "controller":
            node = type(s.controller_config())
            continue
        if not (isinstance(node, type) and issubclass(node, BaseModel)):
            break
        info = node.model_fields.get(part)
        if info is None:
            return -math.inf, math.inf
        node = _model_class(info.annotation)
    value0 = resolve_parameters(s, [path])[path]
    lo, hi = -math.inf, math.inf
    for m in _metadata(info):
        if isinstance(m, at.Ge):
            lo = max(lo, float(m.ge))
        elif isinstance(m, at.Gt):
            lo = max(lo, float(m.gt) + 1e-3 * abs(value0 - float(m.gt)))
        elif isinstance(m, at.Le):
            hi = min(hi, float(m.le))
        elif isinstance(m, at.Lt):
            hi = min(hi, float(m.lt) - 1e-3 * abs(float(m.lt) - value0))
    return lo, hi


def _model_class(annotation):
    import typing

    from pydantic import BaseModel

    args = typing.get_args(annotation)
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for a in args:
        c = _model_class(a)
        if c is not None:
            return c
    return None


def _metadata(info) -> list:
    """The constraints of a field, through unions and lists (its float branch)."""
    import typing

    if info is None:
        return []
    out = list(info.metadata)

    def walk(ann):
        origin = typing.get_origin(ann)
        if origin is typing.Annotated:
            args = typing.get_args(ann)
            for m in args[1:]:
                out.extend(getattr(m, "metadata", [m]))
            walk(args[0])
        else:
            for a in typing.get_args(ann):
                walk(a)

    walk(info.annotation)
    return out


# --- The differentiable run -----------------------------------------------------------------


def _is_float(x) -> bool:
    return np.issubdtype(np.asarray(x).dtype, np.floating)


@dataclasses.dataclass
class _Point:
    """A built run at one point of the parameters, split into what is differentiated
    (``inputs``: float leaves of the System, plant0, the objective's float constants) and
    what is not (``static``)."""

    scenario: Any
    built: Any
    inputs: tuple
    treedef: Any
    mask: tuple
    others: list
    static: dict
    features: Any = None


def _point(s, names) -> _Point:
    import jax
    import jax.numpy as jnp

    from phalanx.config.scenario import build
    from phalanx.sim import system_features

    b = build(s)
    leaves, treedef = jax.tree.flatten(b.system)
    mask = tuple(_is_float(x) for x in leaves)
    floats = [jnp.asarray(x) for x, f in zip(leaves, mask, strict=True) if f]
    others = [x for x, f in zip(leaves, mask, strict=True) if not f]
    consts, static = objective_constants(b, names)
    inputs = (floats, jnp.asarray(b.plant0), consts)
    return _Point(s, b, inputs, treedef, mask, others, static, system_features(b.system))


def _same_structure(a: _Point, b: _Point) -> str:
    """'' when two points differ in float values only, else what differs."""
    import jax

    from phalanx.pytrees import Structure

    if Structure(a.treedef) != Structure(b.treedef) or a.mask != b.mask:
        return "the System's structure"
    if a.built.cfg != b.built.cfg:
        return "the simulation settings"
    if a.features != b.features:
        return "which parts of the loop run (noise, disturbances, failures, actuators)"
    for x, y in zip(a.others, b.others, strict=True):
        if np.shape(x) != np.shape(y) or not np.array_equal(np.asarray(x), np.asarray(y)):
            return "a whole-number or boolean setting of the built run"
    sa, sb = jax.tree.structure(a.inputs), jax.tree.structure(b.inputs)
    if sa != sb or any(
        np.shape(x) != np.shape(y)
        for x, y in zip(jax.tree.leaves(a.inputs), jax.tree.leaves(b.inputs), strict=True)
    ):
        return "the shapes of the run"
    for k in a.static:
        if not np.array_equal(a.static[k], b.static[k]):
            return "the formation's pairs"
    return ""


class _Program:
    """The compiled run and objective of one structure, and its forward derivative."""

    def __init__(self, point: _Point, objective: Objective):
        import jax

        from phalanx import sim
        from phalanx.runner import once

        b = point.built
        # the System is traced under jvp: its features are found now, from the concrete one;
        # otherwise the program of phalanx.run (runner.once): the same values as its run
        cfg = once(b.cfg)._replace(features=point.features)
        steps = b.cfg.n_steps
        key, treedef, mask, others = b.key, point.treedef, point.mask, point.others
        static, obj = point.static, objective

        def run(inputs):
            floats, plant0, consts = inputs
            it, ot = iter(floats), iter(others)
            leaves = [next(it) if f else next(ot) for f in mask]
            system = jax.tree.unflatten(treedef, leaves)
            _, traj = sim.run(system, sim.init(system, plant0, key, cfg), cfg, steps)
            terms = objective_terms(
                obj.names, *_records_of_traj(traj), system.robots.L, consts, static
            )
            total = sum(w * terms[name] for w, name in obj.terms)
            return total, (terms, traj.status)

        self.point = point
        self._jvp = jax.jit(lambda x, tx: jax.jvp(run, (x,), (tx,), has_aux=True))

    def derivatives(self, point: _Point, tangents: Mapping[str, tuple]):
        """(J, terms, status, {path: dJ/dp}) at ``point`` along each tangent."""
        import jax

        out, value, terms, status = {}, None, None, None
        for path, t in tangents.items():
            (v, dv, (terms, status)) = self._jvp(point.inputs, t)
            value = float(v)
            out[path] = float(dv)
        terms = {k: float(x) for k, x in jax.device_get(terms).items()}
        return value, terms, int(status), out


def _tangents(base: dict, values: dict[str, float], point: _Point, names, source: str) -> dict:
    """dX/dp of every parameter at ``point`` (module docstring), each an inputs pytree."""
    return {path: _tangent(base, values, path, point, names, source) for path in values}


def _tangent(base: dict, values: dict[str, float], path: str, point: _Point, names, source: str):
    """dX/dp of one parameter (see :func:`_tangents`)."""
    import functools

    import jax
    import jax.numpy as jnp

    v = values[path]
    h = BUILD_STEP * (abs(v) if v != 0 else 1.0)

    def at(x):
        vals = dict(values)
        vals[path] = x
        try:
            p = _point(_variant(base, vals, source), names)
        except ScenarioError:
            return None
        why = _same_structure(point, p)
        if why:
            raise TuneError(
                f"parameter '{path}': changing it from {v:g} to {x:g} changes {why}, not "
                "only values: it has no gradient here"
            )
        return p.inputs

    def diff(weights, *points):
        # a leaf the same at every point (an infinite limit included) does not move
        def one(*a):
            same = functools.reduce(jnp.logical_and, [x == a[0] for x in a[1:]])
            d = sum(w * x for w, x in zip(weights, a, strict=True)) / (2 * h)
            return jnp.where(same, jnp.zeros_like(d), d)

        return jax.tree.map(one, *points)

    x0 = point.inputs
    plus, minus = at(v + h), at(v - h)
    if plus is not None and minus is not None:
        return diff((1.0, -1.0), plus, minus)
    if plus is not None and (plus2 := at(v + 2 * h)) is not None:
        return diff((-3.0, 4.0, -1.0), x0, plus, plus2)
    if minus is not None and (minus2 := at(v - 2 * h)) is not None:
        return diff((3.0, -4.0, 1.0), x0, minus, minus2)
    raise TuneError(
        f"parameter '{path}' = {v:g}: the scenario is not valid on either side of it "
        f"(+/- {h:.3g}): move it inside its range"
    )


def _start(scenario, params, objective):
    s, base, source = _as_scenario(scenario)
    obj = parse_objective(objective)
    values = resolve_parameters(s, params)
    return s, base, source, obj, values


_PROGRAMS: dict = {}
_MAX_PROGRAMS = 8


def _program(point: _Point, objective: Objective) -> _Program:
    """The compiled program of a point's structure (cached: the same structure, settings,
    whole-number leaves and objective share one compilation)."""
    others = tuple(
        (np.shape(x), str(np.asarray(x).dtype), np.asarray(x).tobytes()) for x in point.others
    )
    static = tuple((k, np.asarray(v).tobytes()) for k, v in sorted(point.static.items()))
    key = (
        str(objective),
        point.treedef,
        point.mask,
        others,
        point.built.cfg,
        static,
        point.features,
        np.asarray(point.built.key).tobytes(),
    )
    prog = _PROGRAMS.get(key)
    if prog is None:
        if len(_PROGRAMS) >= _MAX_PROGRAMS:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
        prog = _PROGRAMS[key] = _Program(point, objective)
    return prog


def value_and_gradient(
    scenario, params, objective: str | Objective = "final_potential"
) -> tuple[float, dict[str, float]]:
    """J and dJ/dp at the scenario's values (see :func:`gradient`)."""
    s, base, source, obj, values = _start(scenario, params, objective)
    point = _point(s, obj.names)
    prog = _program(point, obj)
    tangents = _tangents(base, values, point, obj.names, source)
    v, _, status, grads = prog.derivatives(point, tangents)
    _check_status(status, s.name)
    _check_gradient(grads, values, s.name, v)
    return v, grads


def gradient(scenario, params, objective: str | Objective = "final_potential") -> dict[str, float]:
    """The gradient of an objective of the run with respect to named scenario parameters.

    Parameters
    ----------
    scenario
        A :class:`~phalanx.config.scenario.Scenario` or the path of its file.
    params
        Dotted float fields (a list, or one string joined by commas), e.g.
        ``["controller.k1", "controller.k2"]``.
    objective
        A name of :data:`OBJECTIVES` or a weighted sum (:func:`parse_objective`).

    Returns
    -------
    dict
        path -> dJ/dp at the scenario's values (module docstring: forward-mode AD through
        :func:`phalanx.sim.run`). ValueError (one line) for unknown or non-float
        parameters, an unknown objective, or a run that diverges.
    """
    return value_and_gradient(scenario, params, objective)[1]


GRADIENT_LIMIT = 1e12
"""|dJ/dp| |p| / max(|J|, 1) beyond this is refused: the run's sensitivity to small changes has
grown without bound (see :func:`_check_gradient`)."""


def _check_gradient(
    grads: Mapping[str, float], values: Mapping[str, float], name: str, objective: float = 1.0
) -> None:
    """Refuse a gradient that is not finite or absurdly large: a discrete map whose tangents
    grow exponentially (a loop chattering at an actuator limit, a step too long for a stiff
    part of the plant) has no useful gradient, only its exact, meaningless derivative."""
    for p, g in grads.items():
        size = abs(g) * max(abs(values[p]), 1e-12) / max(abs(objective), 1.0)
        if not math.isfinite(g) or size > GRADIENT_LIMIT:
            raise TuneError(
                f"{name}: dJ/d{p} = {g:.3g}: the run's sensitivity to small changes grows "
                "without bound (a loop chattering at an actuator limit, or a step too long for "
                "a stiff part such as a wheel at its speed limit): lower simulation.dt (e.g. "
                "to 0.002 s) or start from gentler gains"
            )


def _check_status(status: int, name: str) -> None:
    from phalanx.sim.types import STATUS_NAMES, STATUS_OK

    if status != STATUS_OK:
        raise TuneError(
            f"{name}: the run diverges ({STATUS_NAMES[status]}): its gradient is that of the "
            "frozen state, not of the run; start from values with which it converges"
        )


# --- Tuning ---------------------------------------------------------------------------------


@dataclasses.dataclass
class TuneResult:
    """What :func:`tune` did.

    objective: its text; params: the paths; initial, best: path -> value at the start and
    at the best iterate; history: one dict per evaluated point (``step``, ``values``,
    ``objective``, ``terms``, ``gradient``); before, after: the run's metrics at the start
    and at the best point; scenario: the tuned Scenario; tables: its tables (the file's
    with the tuned values set), for :meth:`toml`.
    """

    objective: str
    params: list[str]
    initial: dict
    best: dict
    history: list[dict]
    before: dict
    after: dict
    scenario: Any
    tables: dict
    settings: dict

    @property
    def objective_start(self) -> float:
        return self.history[0]["objective"]

    @property
    def objective_best(self) -> float:
        return min(h["objective"] for h in self.history)

    def toml(self) -> str:
        """The tuned scenario as a TOML file (comments lost; the tuned values set)."""
        from phalanx.io.report import scenario_toml

        head = [
            f"# tuned by phalanx tune: objective {self.objective}, "
            f"{self.objective_start:.6g} -> {self.objective_best:.6g}"
        ]
        head += [f"# {p}: {self.initial[p]:.6g} -> {self.best[p]:.6g}" for p in self.params]
        return "\n".join(head) + "\n" + scenario_toml(self.tables)

    def to_dict(self) -> dict:
        return {
            "objective": self.objective,
            "params": self.params,
            "settings": self.settings,
            "initial": self.initial,
            "best": self.best,
            "objective_start": self.objective_start,
            "objective_best": self.objective_best,
            "iterations": self.history,
            "metrics_before": self.before,
            "metrics_after": self.after,
        }

    def markdown(
        self,
        keys: Iterable[str] = (
            "final_potential",
            "settling_time_s",
            "shape_error",
            "control_effort",
            "peak_force",
            "peak_torque",
            "min_clearance",
            "peak_wheel_speed_ratio",
            "peak_wheel_torque_ratio",
        ),
    ) -> str:
        """The iterations and the before/after metrics as markdown tables."""
        from phalanx.io.numbers import format_number

        lines = [
            f"# phalanx tune: {self.scenario.name}",
            "",
            f"objective: `{self.objective}`, {self.objective_start:.6g} -> "
            f"{self.objective_best:.6g}",
            "",
            "| step | "
            + " | ".join(self.params)
            + " | objective | "
            + " | ".join(f"d/d {p}" for p in self.params)
            + " |",
            "|" + "---|" * (2 * len(self.params) + 2),
        ]
        for h in self.history:
            cells = [str(h["step"])] + [format_number(h["values"][p]) for p in self.params]
            cells.append(format_number(h["objective"]))
            cells += [format_number(h["gradient"].get(p)) for p in self.params]
            lines.append("| " + " | ".join(cells) + " |")
        lines += ["", "| metric | before | after |", "|---|---|---|"]
        for p in self.params:
            lines.append(
                f"| {p} | {format_number(self.initial[p])} | {format_number(self.best[p])} |"
            )
        for k in keys:
            if k in self.before or k in self.after:
                lines.append(
                    f"| {k} | {format_number(self.before.get(k))} | "
                    f"{format_number(self.after.get(k))} |"
                )
        return "\n".join(lines) + "\n"


def _metrics(s) -> dict:
    from phalanx.config.scenario import build
    from phalanx.runner import metrics_of, simulate_built

    b = build(s)
    traj, _ = simulate_built(b)
    m = metrics_of(b, traj, extra=False)
    return {k: v for k, v in m.items() if not isinstance(v, dict)}


def _optax():
    try:
        import optax
    except ImportError:
        raise ImportError(
            "phalanx.tune needs optax: pip install 'phalanx[tune]' (or pip install optax)"
        ) from None
    return optax


def tune(
    scenario,
    params,
    objective: str | Objective = "final_potential",
    *,
    steps: int = 20,
    learning_rate: float = 0.05,
    optimizer: str = "adam",
    bounds: Mapping[str, tuple[float | None, float | None]] | None = None,
    metrics: bool = True,
    on_step: Callable[[dict], None] | None = None,
) -> TuneResult:
    """Minimise an objective of the run over named scenario parameters.

    Each step: J and dJ/dp at the current point (:func:`gradient`), an optax update of the
    parameters relative to their start (x_k = p_k / |p0_k|, so that the learning rate is
    a relative step for every parameter whatever its units), the projection of the new
    point onto the bounds, and, where the scenario is not valid there (a check across
    fields, e.g. 2 rho^2 >= r) or its run diverges, the step halved back towards the last
    point (up to 8 times). The best point evaluated is the result.

    Parameters
    ----------
    scenario
        A Scenario or the path of its file.
    params
        Dotted float fields (list, or a string joined by commas).
    objective
        See :func:`parse_objective`.
    steps
        Optimiser steps (the objective is evaluated steps + 1 times).
    learning_rate
        optax's learning rate (> 0), a relative step (0.05: about 5 % per step for Adam).
    optimizer
        ``adam`` or ``sgd``.
    bounds
        path -> (lower, upper) (None: open), intersected with the field's own range
        (:func:`field_bounds`).
    metrics
        Also run the scenario at the start and at the best point for the metrics.
    on_step
        Called with each history entry as it is made.

    Returns
    -------
    TuneResult
        ValueError (one line) for bad input (parameters, objective, learning rate, steps,
        bounds, optimizer).
    """
    import jax.numpy as jnp

    if not (
        isinstance(learning_rate, (int, float))
        and math.isfinite(learning_rate)
        and learning_rate > 0
    ):
        raise TuneError(f"learning rate {learning_rate!r}: give a number > 0, e.g. 0.05")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise TuneError(f"steps {steps!r}: give a whole number >= 0, e.g. 20")
    if optimizer not in OPTIMIZERS:
        raise TuneError(f"optimizer {optimizer!r}: use one of {', '.join(OPTIMIZERS)}")
    s, base, source, obj, values = _start(scenario, params, objective)
    paths = list(values)
    box = {}
    for p in paths:
        lo, hi = field_bounds(s, p)
        given = (bounds or {}).get(p)
        if given is not None:
            glo, ghi = given
            lo = lo if glo is None else max(lo, float(glo))
            hi = hi if ghi is None else min(hi, float(ghi))
        if not lo <= values[p] <= hi:
            raise TuneError(
                f"parameter '{p}' = {values[p]:g} is outside its bounds "
                f"[{lo:g}, {hi:g}]: widen them or start inside"
            )
        box[p] = (lo, hi)
    for p in bounds or {}:
        if p not in values:
            raise TuneError(
                f"bounds for '{p}', which is not a tuned parameter: name it in "
                "params or remove its bounds"
            )
    optax = _optax()
    point = _point(s, obj.names)  # (the build sets float64 where the scenario asks for it)
    prog = _program(point, obj)
    scale = {p: abs(v) if v != 0 else 1.0 for p, v in values.items()}
    opt = (optax.adam if optimizer == "adam" else optax.sgd)(learning_rate)
    x = jnp.asarray([values[p] / scale[p] for p in paths])
    state = opt.init(x)
    history: list[dict] = []

    def evaluate(point, vals, k):
        tangents = _tangents(base, vals, point, obj.names, source)
        v, terms, status, grads = prog.derivatives(point, tangents)
        entry = {
            "step": k,
            "values": dict(vals),
            "objective": v,
            "terms": terms,
            "gradient": grads,
            "status": status,
        }
        return entry

    entry = evaluate(point, values, 0)
    _check_status(entry["status"], s.name)
    _check_gradient(entry["gradient"], values, s.name, entry["objective"])
    history.append(entry)
    if on_step:
        on_step(entry)
    current = values
    for k in range(1, steps + 1):
        g = jnp.asarray([entry["gradient"][p] * scale[p] for p in paths])
        upd, state = opt.update(g, state, x)
        target = {
            p: float(np.clip((x[i] + upd[i]) * scale[p], *box[p])) for i, p in enumerate(paths)
        }
        for _ in range(9):
            try:
                cand_s = _variant(base, target, source)
                cand = _point(cand_s, obj.names)
                why = _same_structure(point, cand)
                if why:
                    raise TuneError(f"the step to {target} changes {why}: stopping there")
                cand_entry = evaluate(cand, target, k)
                if cand_entry["status"] == 0:
                    _check_gradient(cand_entry["gradient"], target, s.name, cand_entry["objective"])
                    break
            except ScenarioError:  # not a valid scenario there
                pass
            except TuneError:  # a gradient that means nothing there
                pass
            target = {p: 0.5 * (current[p] + target[p]) for p in paths}
        else:
            break  # no valid point along the step: keep the best so far
        entry, current = cand_entry, target
        x = jnp.asarray([current[p] / scale[p] for p in paths])
        history.append(entry)
        if on_step:
            on_step(entry)
    best_entry = min(history, key=lambda h: h["objective"])
    best = best_entry["values"]
    tuned = _variant(base, best, source)
    from phalanx.studies.sweep.plan import set_field

    tables = copy.deepcopy(base)
    for p, v in best.items():
        set_field(tables, p, float(v))
    settings = {
        "steps": steps,
        "learning_rate": learning_rate,
        "optimizer": optimizer,
        "bounds": {p: list(box[p]) for p in paths},
    }
    return TuneResult(
        objective=str(obj),
        params=paths,
        initial=dict(values),
        best=dict(best),
        history=history,
        before=_metrics(s) if metrics else {},
        after=_metrics(tuned) if metrics else {},
        scenario=tuned,
        tables=tables,
        settings=settings,
    )


def plot_objective(result: TuneResult, path: str | Path) -> Path:
    """The objective over the steps, the best point marked, as a figure file (a log scale
    where it is positive and spans more than a factor 10)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [h["step"] for h in result.history]
    vals = [h["objective"] for h in result.history]
    fig, ax = plt.subplots(figsize=(6, 3.6), constrained_layout=True)
    ax.plot(steps, vals, "o-", ms=3)
    best = min(range(len(vals)), key=vals.__getitem__)
    ax.plot([steps[best]], [vals[best]], "o", ms=7, mfc="none", label="best")
    ax.legend(loc="upper right")
    if all(v > 0 for v in vals) and max(vals) > 10 * min(vals):
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel(result.objective)
    ax.set_title(f"{result.scenario.name}: {result.objective}")
    ax.grid(True, alpha=0.3)
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
