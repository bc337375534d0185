"""Run a scenario: build, simulate, measure. The one call behind ``phalanx run``.

:func:`run` is :func:`simulate_built` of the built scenario followed by
:func:`result_of`, which computes the metrics (:func:`metrics_of`) and the trajectory's
:class:`~phalanx.io.results.Result`. :mod:`phalanx.io.results` (and xarray with it) is
imported only by :func:`result_of`, so that a caller can import it while the run compiles.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from phalanx.config.scenario import BuiltRun, Scenario, build, load_scenario

if TYPE_CHECKING:
    from phalanx.io.results import Result


def metrics_of(built: BuiltRun, traj, *, extra: bool = True) -> dict:
    """The metrics of a simulated run (its valid records only).

    Parameters
    ----------
    built : BuiltRun
        The run as built from its scenario.
    traj : phalanx.sim.Trajectory
        Its recorded trajectory.
    extra : bool
        Add the metrics of the run's controller kind
        (:func:`phalanx.analysis.metrics.extra_metrics`, e.g. the H-infinity criterion
        (46) of the adaptive controller).

    Returns
    -------
    dict
        Metric name -> value, as in ``metrics.json`` (see :mod:`phalanx.analysis.metrics`):
        the wheel ratios against each robot's own preset, and for a formation whose target
        changes in time (``segment_pairs``, ``start_times``) the ``segments`` entries.
    """
    from phalanx.analysis.metrics import compute_metrics, extra_metrics

    nv = max(int(traj.n_valid), 1)
    cfg = built.cfg
    scene = getattr(built, "scene", None)
    formation = built.system.formation
    schedule = None
    if hasattr(formation, "segment_pairs"):  # a target that changes in time: per segment
        schedule = list(zip(formation.start_times(), formation.segment_pairs(), strict=True))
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
        system=built.system,
        target_points=built.target_points,
        scene=scene if scene is not None else built.scenario.scene(),
        preset=built.scenario.robots.presets(),
        cstate=traj.cstate,
        schedule=schedule,
        end_s=built.scenario.simulation.duration,
    )
    m.update(task_metrics(built, traj, m))
    if extra:
        m.update(extra_metrics(built.scenario.controller_config().kind, built, traj))
    return m


def task_metrics(built: BuiltRun, traj, m: dict) -> dict:
    """``tracking_error`` of a moving formation and the message counts of a run with
    ``[communication]`` (:mod:`phalanx.analysis.metrics`); empty for a run with neither.
    m: the run's other metrics (for ``settling_time_s``)."""
    import jax

    from phalanx.analysis.metrics import lookahead_points, message_counts, tracking_metrics

    out = message_counts(traj.cstate)
    formation = built.system.formation
    if hasattr(formation, "reference"):
        nv = max(int(traj.n_valid), 1)
        t = np.asarray(traj.t)[:nv]
        z = lookahead_points(np.asarray(traj.plant)[:nv], np.asarray(built.system.robots.L))
        tt = jax.numpy.asarray(t, formation.gain.dtype)
        c = np.asarray(jax.vmap(lambda s: formation.motion.at(s)[0])(tt))
        p = np.asarray(jax.vmap(lambda s: formation.reference(s)[0])(tt))
        out.update(tracking_metrics(t, z, c, p, m.get("settling_time_s"),
                                    m["settling_threshold_m"]))
    return out


def once(cfg):
    """The SimConfig of a run compiled to be run once: its RK4 stages looped.

    Parameters
    ----------
    cfg : phalanx.sim.SimConfig
        The run's settings.

    Returns
    -------
    phalanx.sim.SimConfig
        ``cfg`` with ``stages="looped"`` (``SimConfig.stages``): XLA compiles one copy of
        the vector field instead of three, and a run made once spends longer compiling
        than running.
    """
    return cfg._replace(stages="looped")


def simulate_built(built: BuiltRun):
    """Compile (see :func:`once`) and run a built scenario.

    Parameters
    ----------
    built : BuiltRun
        The run as built from its scenario.

    Returns
    -------
    tuple
        ``(Trajectory, wall seconds)``, the wall time including the compilation.
    """
    import jax

    from phalanx.sim import simulate_jit

    t0 = time.perf_counter()
    traj = simulate_jit(built.system, built.plant0, built.key, once(built.cfg))
    jax.block_until_ready(traj)
    return traj, time.perf_counter() - t0


def run(scenario: Scenario | str, *, formation=None) -> Result:
    """Simulate a scenario and return its result.

    Parameters
    ----------
    scenario : Scenario or str
        A scenario, or the path of its TOML file.
    formation : formation object, optional
        Used instead of the scenario's ``[formation]`` table
        (:func:`phalanx.config.plugins.potential_formation`).

    Returns
    -------
    Result
        The trajectory as an xarray Dataset (``result.dataset``) and the metrics dict
        (``result.metrics``, including ``wall_time_s``).
    """
    s = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
    built = build(s, formation=formation)
    traj, wall = simulate_built(built)
    return result_of(built, traj, wall)


def result_of(built: BuiltRun, traj, wall: float) -> Result:
    """The result of a simulated run.

    Parameters
    ----------
    built : BuiltRun
        The run as built from its scenario.
    traj : phalanx.sim.Trajectory
        Its recorded trajectory.
    wall : float
        Wall time of the simulation [s], stored as the metric ``wall_time_s``.

    Returns
    -------
    Result
        Its metrics (:func:`metrics_of`, with ``wall_time_s``) and its dataset
        (:func:`phalanx.io.results.trajectory_to_dataset`).
    """
    metrics = metrics_of(built, traj)
    metrics["wall_time_s"] = wall
    from phalanx.io.results import Result, trajectory_to_dataset

    ds = trajectory_to_dataset(traj, built, metrics)
    return Result(ds, metrics)
