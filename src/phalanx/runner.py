"""Run a scenario: build, simulate, measure. The one call behind ``phalanx run``."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from phalanx.config.scenario import BuiltRun, Scenario, build, load_scenario

if TYPE_CHECKING:  # imported when a run ends (see below)
    from phalanx.io.results import Result

# (phalanx.io.results, and with it xarray, is imported when a run ends: the command line
# imports it while XLA compiles the run)

# Extra metrics by controller kind: fn(built, traj) -> dict (e.g. the H-infinity criterion (46)).
EXTRA_METRICS: dict[str, object] = {}


def metrics_of(built: BuiltRun, traj) -> dict:
    from phalanx.analysis.metrics import compute_metrics

    nv = max(int(traj.n_valid), 1)
    cfg = built.cfg
    m = compute_metrics(
        np.asarray(traj.t)[:nv],
        np.asarray(traj.plant)[:nv],
        np.asarray(traj.u)[:nv],
        np.asarray(traj.potential)[:nv],
        np.asarray(built.system.robots.L),
        built.system.formation.shape_pairs(),
        status=int(traj.status),
        t_fail=float(traj.t_fail),
        robot_fail=int(traj.robot_fail),
        loop=cfg.loop,
        dt=cfg.dt,
        substeps=cfg.substeps,
    )
    kind = built.scenario.controller_config().kind
    if kind in EXTRA_METRICS:
        m.update(EXTRA_METRICS[kind](built, traj))
    return m


def once(cfg):
    """The SimConfig of a run compiled to be run once: its RK4 stages looped, which XLA
    compiles in about 60 % of the time (``SimConfig.stages``); a scenario run by
    :func:`run` or ``phalanx run`` spends far longer compiling than running."""
    return cfg._replace(stages="looped")


def simulate_built(built: BuiltRun):
    """Compile (see :func:`once`) and run; returns (Trajectory, wall seconds incl. compilation)."""
    import jax

    from phalanx.sim.core import simulate_jit

    t0 = time.perf_counter()
    traj = simulate_jit(built.system, built.plant0, built.key, once(built.cfg))
    jax.block_until_ready(traj)
    return traj, time.perf_counter() - t0


def run(scenario: Scenario | str) -> Result:
    """Simulate a scenario (object or TOML path) and return its :class:`Result`.

    The result holds the trajectory as an xarray Dataset (``result.dataset``) and the
    metrics dict (``result.metrics``, including ``wall_time_s``).
    """
    s = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
    built = build(s)
    traj, wall = simulate_built(built)
    return result_of(built, traj, wall)


def result_of(built: BuiltRun, traj, wall: float) -> Result:
    """The :class:`Result` of a simulated run: its metrics (with ``wall_time_s``) and dataset."""
    metrics = metrics_of(built, traj)
    metrics["wall_time_s"] = wall
    from phalanx.io.results import Result, trajectory_to_dataset

    ds = trajectory_to_dataset(traj, built, metrics)
    return Result(ds, metrics)


def _hinf(built, traj) -> dict:
    from phalanx.analysis.hinf import hinf_criterion

    return hinf_criterion(built, traj)


EXTRA_METRICS["adaptive_fuzzy_hinf"] = _hinf
