"""User formation potentials: a plain JAX function F(z) made into a formation a run can use.

A formation potential is a scalar function ``F(z)`` of the swarm's look-ahead points
``z: (N, 2)`` [m], eq. (3). The controllers need its gradient ``f = dF/dz`` (5) and the
rate ``f'`` along the motion (26); for a user potential both come from ``jax.grad`` and
``jax.jvp`` (:class:`phalanx.model.formations.PotentialFormation`), so only F is written.

:func:`potential_formation` wraps F with the target shape (for the shape metrics and the
plots); :func:`check_formation` checks any formation object against a swarm of N robots
before a run (one-line :class:`phalanx.errors.ScenarioError`), and brings its arrays to the
run's dtype. A run takes a formation object in place of its ``[formation]`` table through
``build(scenario, formation=...)`` / ``run(scenario, formation=...)``. User controllers
plug in through :mod:`phalanx.config.controllers` (``register_controller``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from phalanx.arrays import const
from phalanx.errors import ScenarioError
from phalanx.model.formations import PotentialFormation, distance_table

__all__ = ["check_formation", "potential_formation"]

FORMATION_METHODS = ("potential", "gradient_rate", "shape_pairs")


@dataclasses.dataclass(frozen=True)
class _PositionsOnly:
    """``F(z, params) = fn(z)``: a potential without parameters in the (z, params) signature.

    Frozen, so two wrappers of one function are equal and a compiled run is reused.
    """

    fn: Callable

    def __call__(self, z, params):
        return self.fn(z)


def potential_formation(
    potential: Callable,
    target_points: np.ndarray | None = None,
    *,
    target_distance: np.ndarray | None = None,
    params: Any = None,
    dtype: Any = np.float64,
) -> PotentialFormation:
    """A formation from a user potential; its gradient (5) and rate (26) by autodiff.

    Parameters
    ----------
    potential : callable
        ``F(z) -> scalar`` (or ``F(z, params) -> scalar`` when ``params`` is given), a
        JAX-traceable function of the look-ahead points ``z: (N, 2)`` [m]. It is a static
        part of the run: pass the same function object to reuse a compiled run.
    target_points : array_like, shape (N, 2), optional
        The target shape [m], for the shape metrics (``shape_error``, settling time) and
        plots; its rotation and position do not matter.
    target_distance : array_like, shape (N, N), optional
        The target distances [m] instead of ``target_points``.
    params : pytree of arrays, optional
        Parameters passed to ``potential`` (data of the run: changing them does not
        recompile).
    dtype : dtype
        The float type of the arrays (the scenario's ``simulation.dtype``; a run converts
        them to its own).

    Returns
    -------
    PotentialFormation
        Raises ValueError (one line) unless exactly one of ``target_points`` and
        ``target_distance`` is given, with the right shape.
    """
    if (target_points is None) == (target_distance is None):
        raise ValueError("give the target shape as target_points (N, 2) or target_distance (N, N)")
    if target_points is not None:
        p = np.asarray(target_points, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"target_points has shape {p.shape}: give (N, 2) points [m]")
        d = distance_table(p)
    else:
        d = np.asarray(target_distance, dtype=float)
        if d.ndim != 2 or d.shape[0] != d.shape[1]:
            raise ValueError(f"target_distance has shape {d.shape}: give an N x N table [m]")
    fn = potential if params is not None else _PositionsOnly(potential)
    leaves = jax.tree.map(lambda a: const(a, dtype), params) if params is not None else ()
    return PotentialFormation(fn=fn, params=leaves, target_distance=const(d, dtype))


def _float_leaves_to(tree, dtype):
    def cast(a):
        if hasattr(a, "dtype") and np.issubdtype(a.dtype, np.floating) and a.dtype != dtype:
            return const(a, dtype)
        return a

    return jax.tree.map(cast, tree)


def check_formation(formation, n: int, dtype: Any = np.float64):
    """Check a formation object for a swarm of ``n`` robots; its float arrays in ``dtype``.

    Parameters
    ----------
    formation : object
        A pytree with ``potential(z)``, ``gradient_rate(z, zdot)``, ``shape_pairs()`` and
        ``target_distance`` (N, N) [m], e.g. from :func:`potential_formation` or
        :mod:`phalanx.model.formations`.
    n : int
        Number of robots N of the run.
    dtype : dtype
        The run's float type.

    Returns
    -------
    formation
        The same formation, its float arrays converted to ``dtype``. Raises ScenarioError
        (one line) when a method is missing, the target is not N x N, or the potential is
        not a scalar function of z (N, 2) (checked by tracing, without running it).
    """
    missing = [m for m in (*FORMATION_METHODS, "target_distance") if not hasattr(formation, m)]
    if missing:
        raise ScenarioError(
            f"formation = {type(formation).__name__}: has no {', '.join(missing)}: use "
            "phalanx.config.plugins.potential_formation(F, target_points)"
        )
    shape = tuple(np.shape(formation.target_distance))
    if shape != (n, n):
        raise ScenarioError(
            f"formation: its target_distance is {shape} for {n} robots: give a target of "
            f"{n} points (robots.count = {n})"
        )
    formation = _float_leaves_to(formation, np.dtype(dtype))
    z = jax.ShapeDtypeStruct((n, 2), np.dtype(dtype))
    try:
        out = jax.eval_shape(formation.potential, z)
    except Exception as e:  # anything the user's function raises while tracing
        line = (str(e).strip().splitlines() or [""])[0][:120]
        raise ScenarioError(
            f"formation: the potential fails on z of shape ({n}, 2) ({type(e).__name__}: "
            f"{line}): make it a JAX function of the (N, 2) look-ahead points"
        ) from None
    if getattr(out, "shape", None) != ():
        raise ScenarioError(
            f"formation: the potential returns shape {getattr(out, 'shape', type(out))}, not a "
            "scalar: sum its terms (F(z) -> scalar)"
        )
    return formation
