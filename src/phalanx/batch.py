"""Batched runs: many variants of a scenario in one compiled call (``jax.vmap``).

Variants that share a *static signature* (the System pytree's structure and leaf shapes
and dtypes, the initial state's shape and the :class:`~phalanx.simulate.SimConfig`: in
scenario terms the robot count, the simulation settings, the controller kind and its
non-numeric options, the formation's type, the dtype) are stacked along a new leading
axis B and run with :func:`phalanx.simulate.simulate_batch`. Numeric differences (seeds,
initial poses, masses, gains, SNR, failure times, model errors) are data, not shape, so
they share one compilation.

Each member has its own status: a member that diverges is frozen at its last good state
and marked in its metrics; the others run on as if alone (they match their single runs).

>>> from phalanx.batch import run_many
>>> rows = run_many([scenario_a, scenario_b, ...], batch_size=32)   # one metrics dict each

Compilation is the main cost on CPU (seconds to tens of seconds per shape), so batches
are padded to a fixed size (``pad_to``) by repeating their last member: every batch of a
group then has the same shape and the compiled executable is reused. Executables are
kept per process in :data:`_EXECUTABLES`; :func:`enable_compilation_cache` adds JAX's
persistent on-disk cache so that other processes (sweep workers, a resumed sweep) load
them instead of compiling again.

Float64 needs ``jax_enable_x64``: :func:`phalanx.scenario.build` turns it on for
float64 scenarios, as :func:`phalanx.run` does.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# (signature, batch size) -> compiled executable of simulate_batch, per process
_EXECUTABLES: dict[tuple, Any] = {}
_STATS = {"compilations": 0}


@dataclass
class BatchResult:
    """The outcome of one batched call.

    metrics: one metrics dict per real member (padding removed), in input order, each with
    ``status`` (``ok``, ``non-finite state`` or ``state out of bound``) and ``wall_time_s``
    (the batch's wall time, compilation included, divided by its members).
    trajectories: the members' :class:`~phalanx.simulate.Trajectory` as NumPy pytrees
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

    Two :class:`~phalanx.scenario.BuiltRun` with equal signatures can be stacked into one batch.
    """
    import jax

    leaves, treedef = jax.tree.flatten(built.system)
    shapes = tuple((np.shape(a), str(np.asarray(a).dtype)) for a in leaves)
    p0 = np.asarray(built.plant0)
    return (treedef, shapes, p0.shape, str(p0.dtype), tuple(np.shape(built.key)), built.cfg)


def stack_runs(builts: Sequence, pad_to: int | None = None):
    """Stack built runs (same signature) along a new leading axis.

    Returns ``(system, plant0, keys)`` with leading axis B = max(len(builts), pad_to);
    padding repeats the last member.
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
    system = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *[b.system for b in members])
    plant0 = np.stack([np.asarray(b.plant0) for b in members])
    keys = np.stack([np.asarray(b.key) for b in members])
    return system, plant0, keys


def member(traj, i: int):
    """Member ``i`` of a batched Trajectory, as a Trajectory of NumPy arrays."""
    import jax

    return jax.tree.map(lambda a: np.asarray(a)[i], traj)


def group_by_signature(builts: Sequence) -> dict[tuple, list[int]]:
    """Indices of ``builts`` grouped by :func:`static_signature`, in first-seen order."""
    groups: dict[tuple, list[int]] = {}
    for i, b in enumerate(builts):
        groups.setdefault(static_signature(b), []).append(i)
    return groups


def _features_of(system, hint: dict | None):
    """The loop features a stacked System needs (any member), widened by ``hint``.

    ``hint`` (name -> bool, e.g. from a whole sweep group) switches features on so that
    every batch of a group compiles the same loop; None where the simulator takes no
    features (then it compiles its general loop).
    """
    from . import simulate as sim

    if not hasattr(sim, "system_features"):
        return None
    feats = sim.system_features(system)
    if hint:
        feats = feats._replace(**{k: bool(getattr(feats, k) or v) for k, v in hint.items()
                                  if k in feats._fields})
    return feats


def features_hint(builts: Sequence) -> dict | None:
    """The loop features any of ``builts`` needs, as a hint for :func:`run_batch` (None when
    the simulator takes no features)."""
    from . import simulate as sim

    if not hasattr(sim, "system_features"):
        return None
    out: dict[str, bool] = {}
    for b in builts:
        for k, v in sim.system_features(b.system)._asdict().items():
            out[k] = bool(out.get(k, False) or v)
    return out


def _lower(system, plant0, keys, cfg, feats):
    import inspect

    from .simulate import simulate_batch

    if feats is not None and "features" in inspect.signature(simulate_batch.lower).parameters:
        return simulate_batch.lower(system, plant0, keys, cfg, features=feats)
    return simulate_batch.lower(system, plant0, keys, cfg)


def compiled_batch(builts: Sequence, batch_size: int, features_hint: dict | None = None):
    """The compiled batched simulator for these runs' signature, features and ``batch_size``.

    Returns ``(executable, compile seconds)``; reused within the process (0 s).
    """
    system, plant0, keys = stack_runs(builts, pad_to=batch_size)
    feats = _features_of(system, features_hint)
    key = (static_signature(builts[0]), batch_size, feats)
    exe = _EXECUTABLES.get(key)
    if exe is not None:
        return exe, 0.0, (system, plant0, keys)
    t0 = time.perf_counter()
    exe = _lower(system, plant0, keys, builts[0].cfg, feats).compile()
    _EXECUTABLES[key] = exe
    _STATS["compilations"] += 1
    return exe, time.perf_counter() - t0, (system, plant0, keys)


def _status_name(traj) -> str:
    from .simulate import STATUS_NAMES

    return STATUS_NAMES[int(traj.status)]


def run_batch(
    builts: Sequence,
    *,
    pad_to: int | None = None,
    keep_trajectories: bool = False,
    features_hint: dict | None = None,
) -> BatchResult:
    """Run built runs of one signature in one compiled call; metrics per member.

    pad_to: run a batch of this size (at least ``len(builts)``) so that batches of
    different lengths share one compilation. features_hint: loop features to switch on
    in any case (see :func:`_features_of`), so that batches of a group share one
    compilation even when one batch happens to need less (no noise, no failure).
    """
    import jax

    from .runner import metrics_of

    builts = list(builts)
    n = len(builts)
    size = max(n, pad_to or 0)
    t0 = time.perf_counter()
    exe, compile_s, (system, plant0, keys) = compiled_batch(builts, size, features_hint)
    traj = jax.device_get(exe(system, plant0, keys))
    wall = time.perf_counter() - t0
    metrics, trajs = [], []
    for i, b in enumerate(builts):
        tr = member(traj, i)
        m = metrics_of(b, tr)
        m["status"] = _status_name(tr)
        m["wall_time_s"] = wall / n
        metrics.append(m)
        if keep_trajectories:
            trajs.append(tr)
    return BatchResult(metrics, trajs if keep_trajectories else None, wall, compile_s, size,
                       static_signature(builts[0]))


def run_many(scenarios: Sequence, *, batch_size: int = 32, keep_trajectories: bool = False) -> list:
    """Simulate many scenarios, batched by signature; one metrics dict per scenario, in order.

    With ``keep_trajectories`` returns ``(metrics, trajectories)``. Batches are padded to
    ``min(batch_size, group size)`` so that each signature compiles once.
    """
    from .scenario import Scenario, build, scenario_from_dict

    scen = [s if isinstance(s, Scenario) else scenario_from_dict(s) for s in scenarios]
    builts = [build(s) for s in scen]
    metrics: list[dict | None] = [None] * len(builts)
    trajs: list = [None] * len(builts)
    for idx in group_by_signature(builts).values():
        size = min(batch_size, len(idx))
        hint = features_hint([builts[i] for i in idx])
        for k in range(0, len(idx), size):
            chunk = idx[k:k + size]
            r = run_batch([builts[i] for i in chunk], pad_to=size, keep_trajectories=keep_trajectories,
                          features_hint=hint)
            for j, i in enumerate(chunk):
                metrics[i] = r.metrics[j]
                if keep_trajectories:
                    trajs[i] = r.trajectories[j]
    return (metrics, trajs) if keep_trajectories else metrics


def compilations() -> int:
    """How many batched executables this process has compiled (for tests and logs)."""
    return _STATS["compilations"]
