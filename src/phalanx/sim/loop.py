"""The closed loop's only time loop: ``init``, ``step`` and ``run``, and ``simulate``.

- :func:`init` builds the loop state (:class:`~phalanx.sim.types.Carry`) at t = 0 from
  the plant states (N, 5) and a PRNG key;
- :func:`step` advances it by one step (one control period of the ``sampled`` loop);
- :func:`run` takes ``steps`` steps, recording every ``record_every``-th state and the
  final one, and returns the carry at the end, so that a run resumes where it stopped
  (a run of 3000 steps and three runs of 1000 end in the same state: the random inputs
  of step k are drawn from ``fold_in(key, k)``);
- :func:`simulate` is ``run`` from ``init`` for ``cfg.n_steps`` steps.

All are pure functions of pytrees with ``cfg`` static: ``jax.jit``, ``jax.vmap`` and
``jax.grad`` apply (the divergence test is a ``lax.cond``: differentiable). A run whose
state becomes non-finite or leaves ``cfg.bound`` is frozen at its last good state and
marked in its carry; under vmap each member keeps its own status. The lanes layout of
batches (:mod:`phalanx.sim.batch`) runs this same loop over a lane-transformed step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from phalanx.model.actuators import Actuators
from phalanx.model.events import Disturbance, Failures
from phalanx.model.sensing import Sensing
from phalanx.sim import field
from phalanx.sim._fast import lanes
from phalanx.sim._fast.rewrite import rewritten, under_vmap
from phalanx.sim.field import Mode
from phalanx.sim.types import (
    STATUS_BOUND,
    STATUS_NONFINITE,
    STATUS_OK,
    Carry,
    Features,
    SimConfig,
    System,
    Trajectory,
)

# --- what a run uses ----------------------------------------------------------------------


def _concrete(part) -> dict | None:
    """The leaves of a System part as NumPy arrays; None if any is traced."""
    out = {}
    for name, leaf in zip(part._fields, part, strict=True):
        if leaf is None:
            continue
        if isinstance(leaf, jax.core.Tracer):
            return None
        out[name] = np.asarray(leaf)
    return out


def system_features(system: System) -> Features:
    """The :class:`Features` a concrete System needs (all on for what is traced).

    Works on single Systems and on batches (leading axis B): a feature is on if any
    member needs it. Reads the System's event, sensing and actuator arrays on the host.
    """
    s = _concrete(system.sensing) if isinstance(system.sensing, Sensing) else None
    d = _concrete(system.disturbance) if isinstance(system.disturbance, Disturbance) else None
    f = _concrete(system.failures) if isinstance(system.failures, Failures) else None
    a = _concrete(system.actuators) if isinstance(system.actuators, Actuators) else None
    noise = s is None or bool(np.any(s["noise_scale"] != 0))
    if d is None:
        random_d = det_d = True
    else:
        random_d = bool(np.any(d["std"] != 0))
        det_d = bool(
            np.any(d["constant"] != 0) or np.any(d["amplitude"] != 0)
            or not np.all(np.isfinite(d["frequency"])) or not np.all(np.isfinite(d["phase"]))
        )
    failures = f is None or bool(np.any(~(f["fail_time"] == np.inf)))
    if a is None:
        act = True
    else:
        act = bool(
            np.any(~(a["force_limit"] == np.inf)) or np.any(~(a["torque_limit"] == np.inf))
            or np.any(a["force_deadzone"] != 0) or np.any(a["torque_deadzone"] != 0)
            or np.any(~(a["wheel_radius"] <= 0))
        )
    return Features(
        noise=noise, noise_draws=noise and s is not None, disturbance=random_d or det_d,
        random_disturbance=random_d, failures=failures, actuators=act,
    )


def features_of(system: System, cfg: SimConfig) -> Features:
    """``cfg.features``, or what :func:`system_features` finds."""
    return system_features(system) if cfg.features is None else cfg.features


def _mode(system: System, cfg: SimConfig, x: Array) -> Mode:
    return field.mode_of(cfg, features_of(system, cfg), "vmap" if under_vmap(x) else "single")


# --- divergence ---------------------------------------------------------------------------


def accept(c: Carry, plant: Array, cstate, cfg: SimConfig, lazy: bool = True,
           lane_axis: bool = False) -> Carry:
    """The carry after a step to (plant, cstate): advanced, or frozen and marked if the new
    state is non-finite or out of bound.

    lazy: the cheap test first, the details (which robot, why) only when it fails (a
    branch; under vmap a branch computes both sides, so batches test eagerly).
    lane_axis: every array carries a trailing batch axis (the lanes layout): plant
    (N, 5, B), status (B,).
    """
    t_next = c.t + cfg.dt
    batch = (plant.shape[-1],) if lane_axis else ()

    def per_robot(x):  # (N, ...[, B]) -> (N[, B]): all over a robot's entries
        return jnp.all(x.reshape((x.shape[0], -1) + batch), axis=1)

    def good(_):
        return c._replace(t=t_next, plant=plant, cstate=cstate, step=c.step + 1)

    def check(_):
        finite = per_robot(jnp.isfinite(plant))
        for leaf in jax.tree.leaves(cstate):
            finite = finite & per_robot(jnp.isfinite(leaf))
        nonfinite = ~finite
        bad = nonfinite | (finite & ~per_robot(jnp.abs(plant) < cfg.bound))
        newly = (c.status == STATUS_OK) & jnp.any(bad, axis=0)
        status = jnp.where(newly, jnp.where(jnp.any(nonfinite, axis=0), STATUS_NONFINITE,
                                            STATUS_BOUND), c.status).astype(jnp.int32)
        ok = status == STATUS_OK
        return c._replace(
            t=t_next,
            plant=jnp.where(ok, plant, c.plant),
            cstate=jax.tree.map(lambda a, b: jnp.where(ok, a, b), cstate, c.cstate),
            status=status,
            t_fail=jnp.where(newly, t_next, c.t_fail),
            robot_fail=jnp.where(newly, jnp.argmax(bad, axis=0).astype(jnp.int32),
                                 c.robot_fail),
            step=c.step + 1,
        )

    if not lazy:
        return check(None)
    # the common case in one test (|x| < bound is False for NaN), the details when needed
    fine = jnp.all(c.status == STATUS_OK) & jnp.all(jnp.abs(plant) < cfg.bound)
    for leaf in jax.tree.leaves(cstate):
        fine = fine & jnp.all(jnp.isfinite(leaf))
    return jax.lax.cond(fine, good, check, None)


# --- init, step, run ------------------------------------------------------------------------


def init(system: System, plant0: Array, key: Array, cfg: SimConfig) -> Carry:
    """The loop state at t = 0.

    Parameters
    ----------
    system : the run's :class:`~phalanx.sim.types.System`.
    plant0 : (N, 5) initial states ``(x [m], y [m], theta [rad], v [m/s], omega [rad/s])``.
    key : the run's PRNG key (noise and random disturbances).
    cfg : the run's :class:`~phalanx.sim.types.SimConfig`.

    Returns
    -------
    :class:`~phalanx.sim.types.Carry` at t = 0: the controller state from the true
    measurement of plant0, status ok, step 0.
    """
    cfg.check()
    if features_of(system, cfg).failures:
        plant0 = field.zero_failed_velocity(system, jnp.zeros((), plant0.dtype), plant0)
    return Carry(
        t=jnp.zeros((), plant0.dtype), plant=plant0, cstate=field.initial_cstate(system, plant0),
        status=jnp.asarray(STATUS_OK, jnp.int32), t_fail=jnp.asarray(jnp.inf, plant0.dtype),
        robot_fail=jnp.asarray(-1, jnp.int32), step=jnp.asarray(0, jnp.int32), key=key,
    )


def _step(system: System, mode: Mode, cfg: SimConfig, c: Carry, drawn=None, lazy=True):
    """One step and the record of its start: (carry after it, (t, plant) + advance's record)."""
    noise, d = field.step_inputs(system, mode, c.key, c.step, c.t, c.plant.dtype, drawn)
    messages = ((c.step, field.message_key(c.key, c.step))
                if hasattr(system.controller, "sample") else None)
    plant, cstate, rec = field.advance(system, mode, cfg, c.t, c.plant, c.cstate, noise, d,
                                       messages)
    return accept(c, plant, cstate, cfg, lazy=lazy), (c.t, c.plant) + rec


def step(system: System, carry: Carry, cfg: SimConfig) -> Carry:
    """The carry one step (``cfg.dt``) later: one RK4 step of the closed loop
    (``continuous``), or one control period with ``cfg.substeps`` RK4 sub-steps of the plant
    under the held command (``sampled``).

    Parameters
    ----------
    system : the run's System.
    carry : the loop state (from :func:`init`, :func:`step` or :func:`run`).
    cfg : the run's SimConfig (static).

    Returns
    -------
    The next :class:`~phalanx.sim.types.Carry`.
    """
    mode = _mode(system, cfg, carry.plant)
    return _step(system, mode, cfg, carry, lazy=mode.layout == "single")[0]


def record_loop(cfg: SimConfig, n_rec: int, state, bufs, step_recorded, step_only, draw=None,
                final: bool = False):
    """The time loop: n_rec times, record the state into ``bufs`` (leading axis R, written
    in place at the record's index) and advance ``cfg.record_every`` steps.

    step_recorded(state, drawn) -> (state, record); step_only(state, drawn) -> state;
    drawn is a step's random inputs or None. draw(state, m): the random inputs of the m
    steps from the state's step, leading axis m, drawn ahead a chunk of records at a time
    (bounded memory); None when the run has none. final: also record the final state, at
    index n_rec, as the loop's last trip (its step is computed and dropped); only without
    draw. Returns (state, bufs).
    """
    re = cfg.record_every
    unroll = max(1, cfg.unroll)

    def record(carry, i, drawn=None, last=None):
        st, bufs = carry

        def at(j):
            return None if drawn is None else jax.tree.map(lambda a: a[j], drawn)

        st_n, rec = step_recorded(st, at(0))
        bufs = jax.tree.map(lambda b, r: jax.lax.dynamic_update_index_in_dim(b, r, i, 0), bufs, rec)
        if re > 1:
            def rest(s):
                return jax.lax.fori_loop(1, re, lambda j, x: step_only(x, at(j)), s)

            st_n = rest(st_n) if last is None else jax.lax.cond(last, lambda s: s, rest, st_n)
        if last is not None:
            st_n = jax.tree.map(lambda old, new: jnp.where(last, old, new), st, st_n)
        return st_n, bufs

    if draw is None:
        if final:
            return jax.lax.fori_loop(0, n_rec + 1, lambda i, c: record(c, i, last=i == n_rec),
                                     (state, bufs), unroll=unroll)
        return jax.lax.fori_loop(0, n_rec, lambda i, c: record(c, i), (state, bufs),
                                 unroll=unroll)
    per = _chunk_records(n_rec, re)

    def chunk(carry, ci):
        drawn = draw(carry[0], per * re)
        drawn = jax.tree.map(lambda a: a.reshape((per, re) + a.shape[1:]), drawn)
        idx = ci * per + jnp.arange(per, dtype=jnp.int32)
        return jax.lax.scan(lambda c, x: (record(c, x[0], x[1]), None), carry,
                            (idx, drawn), unroll=unroll)[0], None

    return jax.lax.scan(chunk, (state, bufs), jnp.arange(n_rec // per, dtype=jnp.int32))[0]


def _chunk_records(n_rec: int, record_every: int, max_steps: int = 128) -> int:
    """Records per chunk of drawn-ahead steps: the largest divisor of n_rec within max_steps."""
    best = 1
    for c in range(1, n_rec + 1):
        if c * record_every > max_steps:
            break
        if n_rec % c == 0:
            best = c
    return best


def n_records_of(cfg: SimConfig, steps: int) -> int:
    """Records before the final one in a run of ``steps`` steps (a ValueError unless
    ``steps`` is a non-negative multiple of ``cfg.record_every``)."""
    steps = int(steps)
    if steps < 0 or steps % cfg.record_every:
        raise ValueError(f"steps={steps}: use a non-negative multiple of record_every "
                         f"({cfg.record_every})")
    return steps // cfg.record_every


def run(system: System, carry: Carry, cfg: SimConfig, steps: int) -> tuple[Carry, Trajectory]:
    """Take ``steps`` steps from ``carry``, recording every ``cfg.record_every``-th state.

    Parameters
    ----------
    system : the run's System.
    carry : the loop state to start from (:func:`init`, or a carry this returned).
    cfg : the run's SimConfig (static).
    steps : number of steps (static), a multiple of ``cfg.record_every``.

    Returns
    -------
    (carry after the steps, :class:`~phalanx.sim.types.Trajectory` of R =
    steps / record_every + 1 records: the states at the start of each recording period
    and the final state)
    """
    cfg.check()
    mode = _mode(system, cfg, carry.plant)
    return _run(system, mode, cfg, carry, n_records_of(cfg, steps),
                lazy=mode.layout == "single")


def _run(system: System, mode: Mode, cfg: SimConfig, carry: Carry, n_rec: int, lazy: bool):
    feats = mode.features
    random = feats.noise or feats.random_disturbance
    dtype = carry.plant.dtype

    def draw(c, m):
        return field.draw_steps(system, mode, c.key, c.step, c.t, m, cfg.dt, dtype)

    # The step is traced once: a jitted function's trace is remembered for its argument
    # types, so the records' shapes (eval_shape) and every call in the loop below share it
    # (XLA inlines the call).
    step_recorded = jax.jit(lambda c, drawn: _step(system, mode, cfg, c, drawn, lazy))
    drawn0 = None
    if random:
        drawn0 = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype),
                              jax.eval_shape(lambda c: draw(c, 1), carry))
    rec_shapes = jax.eval_shape(step_recorded, carry, drawn0)[1]
    bufs = jax.tree.map(lambda s: jnp.zeros((n_rec + 1,) + s.shape, s.dtype), rec_shapes)
    carry, bufs = record_loop(cfg, n_rec, carry, bufs, step_recorded,
                              lambda c, dr: step_recorded(c, dr)[0],
                              draw if random else None, final=not random)
    if random:  # the final state's record
        _, rec = step_recorded(carry, None)
        bufs = jax.tree.map(lambda b, r: b.at[n_rec].set(r), bufs, rec)
    return carry, trajectory(bufs, carry, feats,
                             record_potentials(system, bufs[1], mode, bufs[0]))


def trajectory(bufs, carry: Carry, feats: Features, potential: Array) -> Trajectory:
    """The Trajectory from the record buffers ``(t, plant, u_cmd, aux[, u][, d])``."""
    t, plant, u_cmd, aux = bufs[:4]
    rest = list(bufs[4:])
    u = rest.pop(0) if feats.actuators else u_cmd
    d = rest.pop(0) if feats.disturbance else jnp.zeros(u.shape, u.dtype)
    n_valid = jnp.sum(t < carry.t_fail[..., None], axis=-1, dtype=jnp.int32)
    return Trajectory(
        t=t, plant=plant, u_cmd=u_cmd, u=u, d=d, potential=potential, aux=aux,
        cstate=carry.cstate, status=carry.status, t_fail=carry.t_fail,
        robot_fail=carry.robot_fail, n_valid=n_valid,
    )


def simulate(system: System, plant0: Array, key: Array, cfg: SimConfig) -> Trajectory:
    """Run the closed loop for ``cfg.n_steps`` steps from plant states ``plant0`` (N, 5).

    ``run(system, init(system, plant0, key, cfg), cfg, cfg.n_steps)[1]``. Pure; jit it with
    cfg static (:func:`phalanx.sim.simulate_jit` is the compiled, specialised version).
    """
    return run(system, init(system, plant0, key, cfg), cfg, cfg.n_steps)[1]


# --- the potential of the records ------------------------------------------------------------

# records per chunk on lanes, and the largest swarm evaluated that way (beyond it a
# record's own pair arrays are long enough to vectorise)
_POTENTIAL_LANES = 512
_POTENTIAL_LANES_MAX_N = 64


def record_potentials(system: System, plants: Array, mode: Mode, times: Array | None = None
                      ) -> Array:
    """F of every recorded state (R, N, 5) -> (R,), vectorised over chunks of records.

    times: (R,) the records' times [s], for a formation whose target changes in time
    (``potential_at``: each record's F is that of the target in force at its time); None:
    the formation's ``potential``.

    Under vmap (batches): the records of all members at once. A single run on CPU, for
    small swarms, puts the records on lanes (:mod:`phalanx.sim._fast.lanes`), otherwise
    vmaps over chunks of records; chunks stay small (in cache, and below the size from
    which XLA:CPU splits a kernel over threads).
    """
    R, n = plants.shape[0], plants.shape[1]
    if times is None or not hasattr(system.formation, "potential_at"):
        times = None
        xs = plants
    else:
        xs = (plants, times)

    def one(fn):
        return (lambda p: fn(system, p)) if times is None else (lambda x: fn(system, *x))

    if mode.layout != "single":
        batch = int(max(1, min(R, (1 << 22) // max(1, n * n))))
        if batch >= R:
            return jax.vmap(one(field.true_potential))(xs)
        return jax.lax.map(one(field.true_potential), xs, batch_size=batch)
    fast = (rewritten(field.true_potential, "lanes", mode.fast_trig) if mode.rewrites
            else field.true_potential)
    if n <= _POTENTIAL_LANES_MAX_N and mode.lanes:
        try:
            return _record_potentials_lanes(system, xs, fast)
        except lanes.NotLaneable:  # a user potential with a primitive lanes have no rule for
            pass
    single = (rewritten(field.true_potential, "single", mode.fast_trig) if mode.rewrites
              else field.true_potential)
    batch = int(max(1, min(R, (1 << 15) // max(1, n * max(n, 8)))))
    return _chunked(jax.vmap(one(single)), xs, batch, plants.dtype)


def _chunked(fn, xs, batch: int, dtype) -> Array:
    """fn over xs (R, ...) (an array or a tuple of arrays with leading axis R) -> (R,), in
    a loop over chunks of ``batch`` along the first axis (the last chunk shifted back to
    end at R)."""
    R = jax.tree.leaves(xs)[0].shape[0]
    if batch >= R:
        return fn(xs)

    def chunk(i, out):
        start = jnp.minimum(i * batch, R - batch)
        part = jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, start, batch, 0), xs)
        return jax.lax.dynamic_update_slice_in_dim(out, fn(part), start, 0)

    return jax.lax.fori_loop(0, -(-R // batch), chunk, jnp.zeros((R,), dtype))


def _record_potentials_lanes(system: System, xs, potential) -> Array:
    """xs: the records (R, N, 5), or (records, times (R,)) for ``potential(system, p, t)``."""
    timed = isinstance(xs, tuple)
    plants = xs[0] if timed else xs
    R = plants.shape[0]
    b = min(R, _POTENTIAL_LANES)
    leaves, tree = jax.tree.flatten(system)
    args = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype), xs)
    fn = lanes.lane_function(lambda lv, x: potential(jax.tree.unflatten(tree, lv),
                                                     *(x if timed else (x,))),
                             (leaves, args), ([False] * len(leaves),
                                              jax.tree.map(lambda _: True, args)), b)
    return _chunked(lambda part: fn((leaves, jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1),
                                                          part))), xs, b, plants.dtype)
