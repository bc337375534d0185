"""Run a scenario: build, simulate, measure. The one call behind ``phalanx run``.

:func:`run` is :func:`simulate_built` of the built scenario followed by
:func:`result_of`, which computes the metrics (:func:`metrics_of`) and the trajectory's
:class:`~phalanx.io.results.Result` (its records as NumPy arrays; xarray is imported only
when its ``dataset`` is asked for).

:func:`chunks` runs a built scenario a chunk of records at a time (one compiled program,
resumed from its carry); :func:`run_streamed` uses it to append every chunk to a
result.nc and fold its metrics, in memory independent of the duration (``[outputs]
stream``).
"""

from __future__ import annotations

import functools
import time
from typing import TYPE_CHECKING

import numpy as np

from phalanx.config.scenario import (
    STREAM_CHUNK_BYTES,
    STREAM_RECORD_BYTES,
    BuiltRun,
    Scenario,
    build,
    load_scenario,
    stream_keep_records,
)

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


#: a run made once compiles at XLA's optimisation level 0 (:func:`once`) when its work,
#: steps x substeps x robots x max(robots, 6) / 6, is at most this: level 0 compiles 2-4x
#: faster and runs about 5x slower (Example III, 54,000: 3.4 s against 10 s from cold;
#: bench/README.md)
QUICK_COMPILE_WORK = 60_000


def once(cfg, robots: int | None = None):
    """The SimConfig of a run compiled to be run once: its RK4 stages looped, and for a
    short run of ``robots`` robots the quick compilation.

    Parameters
    ----------
    cfg : phalanx.sim.SimConfig
        The run's settings.
    robots : int, optional
        The number of robots; with it, a run of at most :data:`QUICK_COMPILE_WORK` is
        compiled at ``opt_level=0`` (unless ``cfg.opt_level`` is set).

    Returns
    -------
    phalanx.sim.SimConfig
        ``cfg`` with ``stages="looped"`` (``SimConfig.stages``): XLA compiles one copy of
        the vector field instead of three, and a run made once spends longer compiling
        than running.
    """
    cfg = cfg._replace(stages="looped")
    if robots is not None and cfg.opt_level is None:
        work = cfg.n_steps * cfg.substeps * robots * max(robots, 6) / 6
        if work <= QUICK_COMPILE_WORK:
            cfg = cfg._replace(opt_level=0)
    return cfg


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
    traj = simulate_jit(built.system, built.plant0, built.key, once(built.cfg, _robots(built)))
    jax.block_until_ready(traj)
    return traj, time.perf_counter() - t0


#: the per-record fields of a Trajectory (leading axis R)
SERIES = ("t", "plant", "u_cmd", "u", "d", "potential", "aux")


def _robots(built: BuiltRun) -> int:
    return int(built.plant0.shape[0])


@functools.cache
def _compiled_loop(opt_level: int | None = None):
    """(init, run) of :mod:`phalanx.sim`, jitted with their config and step count static
    (and XLA's optimisation level, :attr:`phalanx.sim.SimConfig.opt_level`)."""
    import jax

    from phalanx import sim
    from phalanx.sim.compiled import compiler_options

    opts = compiler_options(opt_level)
    return (jax.jit(sim.init, static_argnames="cfg", compiler_options=opts),
            jax.jit(sim.run, static_argnames=("cfg", "steps"), compiler_options=opts))


def chunks(built: BuiltRun, length: int):
    """The run of a built scenario, ``length`` records at a time.

    Every chunk is one call of one compiled :func:`phalanx.sim.run` program (see
    :func:`once`), resuming from the carry the previous call returned; the chunks together
    are the one-call run (the random inputs of step k come from ``fold_in(key, k)``).

    Parameters
    ----------
    built : BuiltRun
        The run as built from its scenario.
    length : int
        Records per chunk; it must divide ``built.cfg.n_records``.

    Yields
    ------
    phalanx.sim.Trajectory
        As NumPy arrays: ``length + 1`` records, the last of which is the next chunk's
        first, and ``n_valid`` counting this chunk's records before a divergence. After a
        chunk in which the run diverged no more are made (the loop would stay frozen).
    """
    import jax

    from phalanx import sim
    from phalanx.sim._fast import executables
    from phalanx.sim.types import STATUS_OK

    cfg = built.cfg
    if length < 1 or cfg.n_records % length:
        raise ValueError(f"length={length}: use a divisor of the run's {cfg.n_records} records")
    run_cfg = once(cfg, _robots(built))
    if run_cfg.features is None:
        run_cfg = run_cfg._replace(features=sim.system_features(built.system))
    init, run = _compiled_loop(run_cfg.opt_level if jax.default_backend() == "cpu" else None)
    static = {"cfg": run_cfg, "steps": length * cfg.record_every}
    carry = executables.call("phalanx.sim.init", init, (built.system, built.plant0, built.key),
                             {"cfg": run_cfg})
    for _ in range(cfg.n_records // length):
        carry, traj = executables.call("phalanx.sim.run", run, (built.system, carry), static)
        traj = jax.tree.map(np.asarray, traj)
        yield traj._replace(n_valid=np.int32(np.sum(traj.t < traj.t_fail)))
        if int(traj.status) != STATUS_OK:
            return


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
        (:func:`phalanx.io.results.trajectory_records`; ``result.dataset`` makes the
        xarray Dataset when first asked for).
    """
    metrics = metrics_of(built, traj)
    metrics["wall_time_s"] = wall
    from phalanx.io.results import Result, trajectory_records

    return Result(trajectory_records(traj, built, metrics), metrics)


def stream_chunk(built: BuiltRun, max_bytes: int = STREAM_CHUNK_BYTES) -> int:
    """Records per chunk of a streamed run: the largest divisor of the run's record count
    whose records take at most ``max_bytes`` (about ``STREAM_RECORD_BYTES`` per robot and
    record: plant, look-ahead point and velocity, inputs, disturbances, diagnostics, and
    the chunk's dataset)."""
    n_rec = built.cfg.n_records
    per_record = STREAM_RECORD_BYTES * int(built.plant0.shape[0])
    most = max(1, min(n_rec, max_bytes // per_record))
    return max(c for c in range(1, most + 1) if n_rec % c == 0)


def run_streamed(scenario: Scenario | str, path, *, chunk_records: int | None = None,
                 keep_records: int | None = None, on_progress=None, formation=None
                 ) -> Result:
    """Simulate a scenario with its records streamed into ``path`` (a result.nc), in
    memory independent of the duration.

    The run is :func:`chunks` of one compiled program; each chunk's records are appended
    to the file (:class:`~phalanx.io.results.ResultAppender`) and its metrics folded into
    the run's (:class:`~phalanx.analysis.chunked.MetricsFold`), so neither the records nor
    the metrics' work grow with the run. The file holds every record, as the result.nc
    of :func:`run` would; the returned Result holds at most ``keep_records`` of them,
    evenly spaced, and the final one (its attribute ``streamed_every`` says the spacing in
    records), for the figures and the report.

    Not streamed (``ScenarioError``): formations whose target changes in time or that
    move (their metrics need the whole run). The controller kind's extra metrics (the
    adaptive controller's H-infinity criterion (46)) are left out.

    Parameters
    ----------
    scenario : Scenario or str
        A scenario, or the path of its TOML file.
    path : str or Path
        The result.nc to write (replaced).
    chunk_records : int or None
        Records per chunk, a divisor of the run's records; None: :func:`stream_chunk`.
    keep_records : int or None
        Records kept in memory, at most (plus the final one); None:
        :func:`~phalanx.config.scenario.stream_keep_records` (5000, fewer for large swarms:
        at most 32 MB of them).
    on_progress : callable or None
        ``on_progress(t_sim [s], steps, wall [s])`` after each chunk.
    formation : formation object, optional
        As for :func:`run`.

    Returns
    -------
    Result
        The metrics of the whole run (with ``wall_time_s``) and the kept records.
    """
    s = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
    return stream_built(build(s, formation=formation), path, chunk_records=chunk_records,
                        keep_records=keep_records, on_progress=on_progress)


def stream_built(built: BuiltRun, path, *, chunk_records: int | None = None,
                 keep_records: int | None = None, on_progress=None) -> Result:
    """:func:`run_streamed` of a built scenario (the same parameters, ``built`` for the
    scenario)."""
    from pathlib import Path

    from phalanx.analysis.chunked import MetricsFold
    from phalanx.analysis.metrics import lookahead_points
    from phalanx.errors import ScenarioError
    from phalanx.io.results import Result, ResultAppender, trajectory_to_dataset

    form = built.system.formation
    if hasattr(form, "segment_pairs") or hasattr(form, "reference"):
        raise ScenarioError("a formation whose target changes in time or moves is not "
                            "streamed (its metrics need the whole run): run it with "
                            "phalanx.run (outputs.stream = false)")
    cfg = built.cfg
    length = stream_chunk(built) if chunk_records is None else int(chunk_records)
    if length < 1 or cfg.n_records % length:
        raise ScenarioError(f"chunk_records = {length}: use a divisor of the run's "
                            f"{cfg.n_records} records")
    if keep_records is None:
        keep_records = stream_keep_records(int(built.plant0.shape[0]))
    if keep_records < 1:
        raise ValueError(f"keep_records={keep_records}: keep at least one record")
    every = -(-cfg.n_records // keep_records)  # kept: records 0, every, 2 every, ... and the end
    L = np.asarray(built.system.robots.L)
    out = ResultAppender(Path(path))
    try:
        fold, kept, done, part = None, [], 0, None
        t0 = time.perf_counter()
        for part in chunks(built, length):
            nv = int(part.n_valid)
            if fold is None:
                fold = MetricsFold(lookahead_points(part.plant[:1], L)[0].mean(0))
            fold.add(metrics_of(built, part, extra=False), t0=float(part.t[0]))
            new = min(nv, length)  # the chunk's own records: its last is the next one's first
            out.append(trajectory_to_dataset(part._replace(n_valid=np.int32(new)), built, {}))
            g = done + np.arange(new)
            pick = np.nonzero(g % every == 0)[0]
            kept.append(_take(part, pick))
            done += length
            if on_progress is not None:
                on_progress(float(part.t[min(nv, length)]), done * cfg.record_every,
                            time.perf_counter() - t0)
        nv = int(part.n_valid)
        if nv == length + 1:  # the final record
            last = _take(part, np.array([length]))
            out.append(trajectory_to_dataset(last._replace(n_valid=np.int32(1)), built, {}))
            kept.append(last)
        metrics = fold.result(lookahead_points(part.plant[nv - 1:nv], L)[0].mean(0))
        metrics["wall_time_s"] = time.perf_counter() - t0
        out.close(metrics, int(part.status))
    finally:
        out.close()
    traj = part._replace(**{f: _concat([getattr(k, f) for k in kept]) for f in SERIES})
    traj = traj._replace(n_valid=np.int32(len(traj.t)))
    ds = trajectory_to_dataset(traj, built, metrics, extra_attrs={"streamed_every": every})
    return Result(ds, metrics)


def _take(traj, idx: np.ndarray):
    """The records ``idx`` of a NumPy Trajectory (its per-record fields indexed)."""
    import jax

    return traj._replace(**{f: jax.tree.map(lambda a: a[idx], getattr(traj, f))
                            for f in SERIES})


def _concat(parts):
    import jax

    return jax.tree.map(lambda *a: np.concatenate(a, axis=0), *parts)
