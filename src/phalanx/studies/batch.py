"""Batched runs: many variants of a scenario in one compiled call (lanes or ``jax.vmap``).

Variants that share a *static signature* (the System pytree's structure and leaf shapes
and dtypes, the initial state's shape and the :class:`~phalanx.sim.SimConfig`: in
scenario terms the robot count, the simulation settings, the controller kind and its
non-numeric options, the formation's type, the dtype) are stacked along a new leading
axis B and run as ``jax.vmap`` of :func:`phalanx.sim.simulate` over every leaf of
the System, the initial state and the PRNG key, as :func:`phalanx.sim.simulate_batch`
does (here over the System's flat leaves, see :class:`StackedRuns`). Numeric differences
(seeds, initial poses, masses, gains, SNR, failure times, model errors) are data, not
shape, so they share one compilation. The loop's features (noise, failures, actuators:
:class:`phalanx.sim.Features`) are those any member of the group needs, so a batch
that happens to need less does not compile another loop.

Batches of 8 or more members run on lanes where they can (the batch on the minor axis of
every array, vectorised across members: :mod:`phalanx.sim._fast.lanes`, the same results to
round-off), else with vmap.

Each member has its own status: a member that diverges is frozen at its last good state
and marked in its metrics; the others run on as if alone (they match their single runs).

>>> from phalanx.studies.batch import run_many
>>> rows = run_many([scenario_a, scenario_b, ...], batch_size=32)   # one metrics dict each

Compilation is the main cost on CPU (seconds to tens of seconds per shape), so batches
are padded to a fixed size (``pad_to``) by repeating their last member: every batch of a
group then has the same shape and the compiled executable is reused. Executables are
kept per process in :data:`_EXECUTABLES`; :func:`enable_compilation_cache` adds JAX's
persistent on-disk cache so that other processes (sweep workers, a resumed sweep) load
them instead of compiling again.

Float64 needs ``jax_enable_x64``: :func:`phalanx.config.scenario.build` turns it on for
float64 scenarios, as :func:`phalanx.run` does.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

# (signature, batch size, config, features) -> compiled batched simulator, per process
_EXECUTABLES: dict[tuple, Any] = {}
_STATS = {"compilations": 0, "lanes": 0}  # compilations; of those on lanes


@dataclass
class BatchResult:
    """The outcome of one batched call.

    metrics: one metrics dict per real member (padding removed), in input order, each with
    ``status`` (``ok``, ``non-finite state`` or ``state out of bound``) and ``wall_time_s``
    (the batch's wall time, compilation included, divided by its members).
    trajectories: the members' :class:`~phalanx.sim.Trajectory` as NumPy pytrees
    (only when asked for with ``keep_trajectories``).
    wall_s: wall time of the whole call [s]; compile_s: of which compilation [s]
    (0 when the executable was reused).
    """

    metrics: list[dict]
    trajectories: list | None
    wall_s: float
    compile_s: float
    batch_size: int
    signature: tuple = field(repr=False, default=())


def enable_compilation_cache(path: str | None) -> None:
    """Use JAX's persistent compilation cache in folder ``path`` (None: leave as is).

    Compiled simulators are then written to disk and loaded by any later process with the
    same JAX version and shapes, instead of compiled again (tens of seconds -> about one).
    Set it before the first compilation of the process.
    """
    if not path:
        return
    import jax

    if jax.config.jax_compilation_cache_dir == str(path):
        return
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def static_signature(built) -> tuple:
    """What forces a separate compilation: pytree structure, leaf shapes and dtypes, config.

    Two :class:`~phalanx.config.scenario.BuiltRun` with equal signatures can be stacked into one
    batch.
    """
    from phalanx import pytrees

    leaves, structure = pytrees.flatten(built.system)
    shapes = tuple((np.shape(a), str(np.asarray(a).dtype)) for a in leaves)
    p0 = np.asarray(built.plant0)
    return (structure, shapes, p0.shape, str(p0.dtype), tuple(np.shape(built.key)), built.cfg)


class StackedRuns(NamedTuple):
    """Runs of one signature stacked along a leading axis B.

    leaves: the System's leaves, each (B, ...) (``jax.tree.flatten`` order);
    treedef: the System's structure; plant0: (B, N, 5); keys: (B, 2) PRNG keys.
    The System is kept flat because some pytrees check their leaves' shapes when built
    (a fuzzy basis wants (n_params,), not (B, n_params)); :func:`batched_simulator`
    rebuilds one member's System inside ``jax.vmap``, where the leaves have their own shapes.
    """

    leaves: list
    treedef: Any
    plant0: np.ndarray
    keys: np.ndarray


def stack_runs(builts: Sequence, pad_to: int | None = None) -> StackedRuns:
    """Stack built runs (same signature) along a new leading axis.

    B = max(len(builts), pad_to); padding repeats the last member.
    """
    import jax

    if not builts:
        raise ValueError("stack_runs needs at least one run")
    members = list(builts)
    if pad_to is not None and pad_to > len(members):
        members = members + [members[-1]] * (pad_to - len(members))
    sig = static_signature(members[0])
    for b in members[1:]:
        if static_signature(b) != sig:
            raise ValueError(
                "runs of different shapes cannot share a batch: group them with group_by_signature"
            )
    flat = [jax.tree.flatten(b.system)[0] for b in members]
    treedef = jax.tree.structure(members[0].system)
    leaves = [np.stack([np.asarray(f[k]) for f in flat]) for k in range(len(flat[0]))]
    plant0 = np.stack([np.asarray(b.plant0) for b in members])
    keys = np.stack([np.asarray(b.key) for b in members])
    return StackedRuns(leaves, treedef, plant0, keys)


def member(tree, i: int):
    """Member ``i`` of a batched pytree (e.g. a Trajectory), as NumPy arrays."""
    import jax

    return jax.tree.map(lambda a: np.asarray(a)[i], tree)


def group_by_signature(builts: Sequence) -> dict[tuple, list[int]]:
    """Indices of ``builts`` grouped by :func:`static_signature`, in first-seen order."""
    groups: dict[tuple, list[int]] = {}
    for i, b in enumerate(builts):
        groups.setdefault(static_signature(b), []).append(i)
    return groups


def features_hint(builts: Sequence) -> dict:
    """The loop features any of ``builts`` needs, name -> bool
    (:func:`phalanx.sim.system_features`)."""
    from phalanx import sim

    out: dict[str, bool] = {}
    for b in builts:
        for k, v in sim.system_features(b.system)._asdict().items():
            out[k] = bool(out.get(k, False) or v)
    return out


def _features(builts: Sequence, hint: dict | None):
    """The loop's Features for these runs, widened by ``hint`` (e.g. a whole sweep group's,
    so that every batch of the group compiles the same loop)."""
    from phalanx import sim

    need = features_hint(builts)
    for k, v in (hint or {}).items():
        if k in need:
            need[k] = bool(need[k] or v)
    return sim.Features(**{k: v for k, v in need.items() if k in sim.Features._fields})


def batched_simulator(treedef, cfg, features=None):
    """``fn(leaves, plant0, keys) -> Trajectory`` with batch axis B: ``jax.vmap`` of
    :func:`phalanx.sim.simulate` over every leaf (not compiled)."""
    import jax

    from phalanx import sim

    if features is not None:
        cfg = cfg._replace(features=features)

    def one(leaves, plant0, key):
        return sim.simulate(jax.tree.unflatten(treedef, leaves), plant0, key, cfg)

    return jax.vmap(one)


def _lanes_executable(stacked: StackedRuns, cfg, features):
    """The batch on lanes (:mod:`phalanx.sim.batch`: members on the minor axis, vectorised
    across them), compiled; None where that path does not apply (then vmap).

    Every leaf counts as batched, so that one executable serves every batch of a group.
    """
    import jax

    from phalanx.sim import batch as sim_batch
    from phalanx.sim._fast import lanes

    if features is None or stacked.plant0.shape[0] < sim_batch.LANES_MIN_BATCH:
        return None
    controller = jax.tree.unflatten(stacked.treedef, stacked.leaves).controller
    if not sim_batch.lanes_supported(features, cfg, controller, stacked.plant0.shape[1]):
        return None
    flags = tuple(True for _ in stacked.leaves)
    treedef = stacked.treedef
    chunk = sim_batch.lanes_chunk(controller)

    B = stacked.plant0.shape[0]
    size = sim_batch.chunk_sizes(B, chunk, sim_batch.LANE_WIDTH)[1]

    after = sim_batch.final_after_loop(controller)

    def fn(leaves, plant0, keys):
        return sim_batch.simulate_lanes(leaves, treedef, plant0, keys, cfg, features, flags,
                                        after)

    def piece(x):
        return jax.ShapeDtypeStruct((size,) + x.shape[1:], x.dtype)

    try:
        exe = jax.jit(fn, compiler_options=_compiler_options(cfg)).lower(
            *jax.tree.map(piece, (stacked.leaves, stacked.plant0, stacked.keys))).compile()
    except lanes.NotLaneable:
        return None
    _STATS["lanes"] += 1
    if size == B:
        return exe
    return functools.partial(_run_chunked, exe, B, chunk)


def _run_chunked(exe, B, chunk, leaves, plant0, keys):
    from phalanx.sim import batch as sim_batch

    return sim_batch.run_in_chunks(exe, (leaves, plant0, keys), B, chunk, sim_batch.LANE_WIDTH)


def _compiler_options(cfg):
    """XLA's options for ``cfg.opt_level`` (:attr:`phalanx.sim.SimConfig.opt_level`)."""
    import jax

    from phalanx.sim.compiled import compiler_options

    return compiler_options(cfg.opt_level if jax.default_backend() == "cpu" else None)


def compiled_batch(stacked: StackedRuns, cfg, features=None):
    """The compiled batched simulator for this stack's signature, size and features.

    Returns ``(executable, compile seconds)``; reused within the process (0 s).
    """
    import jax

    from phalanx.pytrees import Structure

    shapes = tuple((a.shape, str(a.dtype)) for a in stacked.leaves)
    key = (Structure(stacked.treedef), shapes, stacked.plant0.shape,
           str(stacked.plant0.dtype), stacked.keys.shape, cfg, features)
    exe = _EXECUTABLES.get(key)
    if exe is not None:
        return exe, 0.0
    t0 = time.perf_counter()
    exe = _lanes_executable(stacked, cfg, features)
    if exe is None:
        fn = jax.jit(batched_simulator(stacked.treedef, cfg, features),
                     compiler_options=_compiler_options(cfg))
        exe = fn.lower(stacked.leaves, stacked.plant0, stacked.keys).compile()
    _EXECUTABLES[key] = exe
    _STATS["compilations"] += 1
    return exe, time.perf_counter() - t0


EXTRA_POLICIES = ("ok", "all", "none")


def member_metrics(built, traj, extra_metrics: str = "ok") -> dict:
    """:func:`phalanx.runner.metrics_of` of one run, with the controller's extra metrics
    (:func:`phalanx.analysis.metrics.extra_metrics`, e.g. the H-infinity criterion (46) of
    the adaptive controller) for every run (``"all"``), for runs that did not diverge
    (``"ok"``, the default) or for none (``"none"``).

    The extra metrics can cost a good part of the run: the H-infinity criterion is compiled
    for the run's number of valid records, so every diverged run (its own length) compiles
    afresh, and its bound says little about a run that diverged.
    """
    from phalanx import runner
    from phalanx.sim import STATUS_OK

    if extra_metrics not in EXTRA_POLICIES:
        raise ValueError(
            f"extra_metrics = {extra_metrics!r}: use one of {', '.join(EXTRA_POLICIES)}")
    extra = extra_metrics == "all" or (extra_metrics == "ok" and int(traj.status) == STATUS_OK)
    return runner.metrics_of(built, traj, extra=extra)


def _status_name(traj) -> str:
    from phalanx.sim import STATUS_NAMES

    return STATUS_NAMES[int(traj.status)]


def run_batch(
    builts: Sequence,
    *,
    pad_to: int | None = None,
    keep_trajectories: bool = False,
    features_hint: dict | None = None,
    extra_metrics: str = "ok",
) -> BatchResult:
    """Run built runs of one signature in one compiled call; metrics per member.

    pad_to: run a batch of this size (at least ``len(builts)``) so that batches of
    different lengths share one compilation. features_hint: loop features to switch on
    in any case (name -> bool, e.g. :func:`features_hint` of the whole group), so that the
    batches of a group share one compilation even when one needs less (no noise, no failure).
    extra_metrics: which members get the controller's extra metrics, see :func:`member_metrics`.
    """
    import jax

    builts = list(builts)
    n = len(builts)
    size = max(n, pad_to or 0)
    t0 = time.perf_counter()
    stacked = stack_runs(builts, pad_to=size)
    feats = _features(builts, features_hint)
    exe, compile_s = compiled_batch(stacked, builts[0].cfg, feats)
    traj = jax.device_get(exe(stacked.leaves, stacked.plant0, stacked.keys))
    wall = time.perf_counter() - t0
    from phalanx.analysis.hinf import for_many_runs

    metrics, trajs = [], []
    with for_many_runs():  # the criterion (46) compiled for runs in numbers
        for i, b in enumerate(builts):
            tr = member(traj, i)
            m = member_metrics(b, tr, extra_metrics)
            m["status"] = _status_name(tr)
            m["wall_time_s"] = wall / n
            metrics.append(m)
            if keep_trajectories:
                trajs.append(tr)
    return BatchResult(metrics, trajs if keep_trajectories else None, wall, compile_s, size,
                       static_signature(builts[0]))


def run_many(
    scenarios: Sequence, *, batch_size: int = 32, keep_trajectories: bool = False,
    extra_metrics: str = "ok",
) -> list:
    """Simulate many scenarios, batched by signature; one metrics dict per scenario, in order.

    With ``keep_trajectories`` returns ``(metrics, trajectories)``. Batches are padded to
    ``min(batch_size, group size)`` so that each signature compiles once. extra_metrics:
    see :func:`member_metrics`.
    """
    from phalanx.config.scenario import Scenario, build, scenario_from_dict

    scen = [s if isinstance(s, Scenario) else scenario_from_dict(s) for s in scenarios]
    builts = [build(s) for s in scen]
    metrics: list[dict | None] = [None] * len(builts)
    trajs: list = [None] * len(builts)
    for idx in group_by_signature(builts).values():
        size = min(batch_size, len(idx))
        hint = features_hint([builts[i] for i in idx])
        for k in range(0, len(idx), size):
            chunk = idx[k:k + size]
            r = run_batch([builts[i] for i in chunk], pad_to=size,
                          keep_trajectories=keep_trajectories, features_hint=hint,
                          extra_metrics=extra_metrics)
            for j, i in enumerate(chunk):
                metrics[i] = r.metrics[j]
                if keep_trajectories:
                    trajs[i] = r.trajectories[j]
    return (metrics, trajs) if keep_trajectories else metrics


def compilations() -> int:
    """How many batched executables this process has compiled (for tests and logs)."""
    return _STATS["compilations"]
