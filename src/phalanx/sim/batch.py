"""Batches of runs as transformations of the one loop (:mod:`phalanx.sim.loop`).

A batch has a leading axis B on every leaf of the System (or on those that differ
between members), on ``plant0`` (B, N, 5) and on the keys (B, ...). Two layouts:

- ``vmap``: :func:`jax.vmap` of :func:`phalanx.sim.loop.simulate`;
- lanes (CPU, from :data:`LANES_MIN_BATCH` members): the per-member step
  (:func:`phalanx.sim.field.advance`) transformed by :mod:`phalanx.sim._fast.lanes` so
  that the members lie on the minor axis of every array (XLA then vectorises across
  members), run by the same record loop and divergence test as a single run
  (:func:`phalanx.sim.loop.record_loop`, :func:`phalanx.sim.loop.accept` with a trailing
  batch axis). Same results as vmap to round-off.

With several CPU devices (``configure_xla_cpu(devices=n)`` before JAX starts) a batch
that divides evenly is split over them, one part per device.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from phalanx.pytrees import Structure
from phalanx.sim import field, loop
from phalanx.sim._fast import lanes
from phalanx.sim.types import Features, SimConfig, System, Trajectory

# below this many members a batch runs with vmap: lanes are slower for tiny batches
LANES_MIN_BATCH = 8
# lanes programs run a multiple of this many members (a batch is padded up to one): XLA:CPU
# vectorises the lanes axis in groups of 8 (bench/README.md)
LANE_WIDTH = 8


def simulate_vmap(system: System, plant0: Array, keys: Array, cfg: SimConfig) -> Trajectory:
    """:func:`phalanx.sim.loop.simulate` of every member, with ``jax.vmap``."""
    return jax.vmap(lambda s, p, k: loop.simulate(s, p, k, cfg))(system, plant0, keys)


NotLaneable = lanes.NotLaneable


def batch_first_lanes(fn, member_args: tuple, B: int, devices: int = 1,
                      last_in: tuple[int, ...] = (), last_out: tuple[int, ...] = ()):
    """``jax.vmap(fn)`` computed on lanes, for B members.

    member_args: fn's positional arguments for one member (ShapeDtypeStructs or arrays).
    Returns ``h(*args)``: args as vmap takes them (a leading batch axis B on every leaf),
    fn's outputs with a leading batch axis; inside, every array has the batch as its minor
    axis (:mod:`phalanx.sim._fast.lanes`). ``last_in``: the positions of arguments whose
    leaves hold the batch on their *last* axis instead (they go in as they are, no
    transpose); ``last_out``: likewise for the outputs (fn returning a tuple), which then
    come out with the batch last. With ``devices`` n > 1 the batch is split over the first
    n CPU devices (B divisible by n), each running its B / n members on lanes. Tracing
    ``h`` raises :class:`NotLaneable` where fn has a primitive without a lanes rule (then
    use vmap).
    """
    flags = jax.tree.map(lambda _: True, member_args)
    g = lanes.lane_function(fn, member_args, flags, B // devices)

    def first_to_last(tree):
        return jax.tree.map(lambda x: jnp.moveaxis(x, 0, -1), tree)

    def last_to_first(tree):
        return jax.tree.map(lambda x: jnp.moveaxis(x, -1, 0), tree)

    def h(*args):
        out = g(tuple(a if i in last_in else first_to_last(a) for i, a in enumerate(args)))
        if not last_out:
            return last_to_first(out)
        return tuple(o if i in last_out else last_to_first(o) for i, o in enumerate(out))

    if devices <= 1:
        return h
    from jax.sharding import PartitionSpec

    if last_out:
        outs = jax.eval_shape(fn, *member_args)
        out_specs = tuple(_specs(o, i in last_out) for i, o in enumerate(outs))
    else:
        out_specs = PartitionSpec("batch")
    in_specs = tuple(_specs(a, i in last_in) for i, a in enumerate(member_args))
    return jax.shard_map(h, mesh=_mesh(devices), in_specs=in_specs, out_specs=out_specs,
                         check_vma=False)


def _mesh(devices: int):
    from jax.sharding import Mesh

    return Mesh(np.array(jax.devices()[:devices]), ("batch",))


def _specs(tree, last: bool):
    """PartitionSpecs splitting the batch axis (the last axis of every leaf, or the first)
    of a tree of per-member shapes."""
    from jax.sharding import PartitionSpec

    return jax.tree.map(lambda x: PartitionSpec(*([None] * len(x.shape)), "batch") if last
                        else PartitionSpec("batch"), tree)


def lanes_in_shardings(member_args: tuple, devices: int, last_in: tuple[int, ...] = ()):
    """The shardings :func:`batch_first_lanes`'s function over ``devices`` takes its
    arguments in (for ``jax.jit(..., in_shardings=...)``, so that an argument made on one
    device, such as a reset's state, is split rather than compiled for)."""
    from jax.sharding import NamedSharding

    mesh = _mesh(devices)
    return tuple(jax.tree.map(lambda spec: NamedSharding(mesh, spec), _specs(a, i in last_in))
                 for i, a in enumerate(member_args))


def lanes_supported(features: Features, cfg: SimConfig, controller=None,
                    n_robots: int | None = None) -> bool:
    """Whether a batch with these features can run on lanes: random inputs that can be
    drawn ahead (noise with the known Sensing, random disturbances) or none; on CPU; and a
    controller that runs faster there for swarms of ``n_robots`` (:func:`prefers_lanes`)."""
    return (cfg.lanes and (not features.noise or features.noise_draws)
            and jax.default_backend() == "cpu" and prefers_lanes(controller, n_robots))


def prefers_lanes(controller, n_robots: int | None = None) -> bool:
    """False for a controller measured slower on lanes than with vmap: one whose class
    says ``lanes = False``, or whose ``lanes_for(n_robots)`` says False for this swarm
    size (it, or the controller it wraps as ``inner``); True otherwise."""
    while controller is not None:
        if getattr(type(controller), "lanes", True) is False:
            return False
        own = getattr(controller, "lanes_for", None)
        if n_robots is not None and callable(own) and not own(int(n_robots)):
            return False
        controller = getattr(controller, "inner", None)
    return True


def lanes_chunk(controller) -> int | None:
    """The most members one lanes program holds for this controller: the smallest
    ``lanes_chunk`` its class (or a controller it wraps as ``inner``) declares, None for no
    limit. A larger batch runs on lanes a chunk at a time (:func:`lanes_call`): with a
    large controller state, the arrays of more members stop fitting the CPU's caches."""
    chunk = None
    while controller is not None:
        c = getattr(type(controller), "lanes_chunk", None)
        if c is not None:
            chunk = int(c) if chunk is None else min(chunk, int(c))
        controller = getattr(controller, "inner", None)
    return chunk


def lane_flags(system: System) -> tuple[bool, ...] | None:
    """Per leaf of a batched System: does it differ between members? None if traced."""
    flags = []
    for leaf in jax.tree.leaves(system):
        if isinstance(leaf, jax.core.Tracer):
            return None
        a = np.asarray(leaf)
        flags.append(bool(a.ndim == 0 or not np.array_equal(a, a[:1].repeat(a.shape[0], 0),
                                                             equal_nan=True)))
    return tuple(flags)


def simulate_lanes(leaves, tree, plant0: Array, keys: Array, cfg: SimConfig,
                   features: Features, flags: tuple[bool, ...],
                   final_after: bool = False) -> Trajectory:
    """A batch run with the members on the minor axis of every array.

    Parameters
    ----------
    leaves, tree : the System's flat leaves and structure (a treedef, or the
        :class:`~phalanx.pytrees.Structure` of one that the compiled program takes); a leaf
        flagged in ``flags`` carries a leading batch axis B, the others are one member's
        (shared by all). The System is rebuilt only with one member's leaves.
    plant0 : (B, N, 5) initial states.
    keys : (B, ...) one PRNG key per member.
    cfg, features : static settings and the loop's features.
    final_after : record the final state after the time loop rather than as its last trip
        (:func:`final_after_loop`; runs with random inputs always record it after).

    Returns
    -------
    The batch's Trajectory (leading axis B), as :func:`simulate_vmap` gives it.
    """
    tree = tree.tree if isinstance(tree, Structure) else tree
    cfg = cfg._replace(features=features)
    mode = field.mode_of(cfg, features, "lanes")
    B = plant0.shape[0]
    dtype = plant0.dtype
    random = features.noise or features.random_disturbance
    leaf_axes = [0 if f else None for f in flags]
    member = [jax.ShapeDtypeStruct(x.shape[1:] if f else x.shape, x.dtype)
              for x, f in zip(leaves, flags, strict=True)]
    lane_leaves = [jnp.moveaxis(x, 0, -1) if f and x.ndim else x
                   for x, f in zip(leaves, flags, strict=True)]

    def per_member(fn, *rest_axes):
        """vmap of fn(system, *rest) over the members, the System rebuilt inside."""
        return jax.vmap(lambda lv, *r: fn(jax.tree.unflatten(tree, lv), *r),
                        in_axes=(leaf_axes,) + rest_axes)

    def to_lanes(x):
        return jnp.moveaxis(x, 0, -1)

    def from_lanes(x):
        return jnp.moveaxis(x, -1, 0)

    c0 = per_member(lambda s, p, k: loop.init(s, p, k, cfg), 0, 0)(leaves, plant0, keys)
    carry = c0._replace(t=c0.t[0], step=c0.step[0], plant=to_lanes(c0.plant),
                        cstate=jax.tree.map(to_lanes, c0.cstate))

    def draw(c, m):
        """The random inputs of m steps from c's step for every member: leaves (m, ..., B)."""
        d = per_member(lambda sm, k: field.draw_steps(sm, mode, k, c.step, c.t, m, cfg.dt,
                                                      dtype), 0)(leaves, c.key)
        return jax.tree.map(lambda x: jnp.moveaxis(x, 0, -1), d)

    member_drawn = None
    if random:
        shapes = jax.eval_shape(lambda: draw(carry, 1))
        member_drawn = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:-1], x.dtype),
                                    shapes)
    member_cs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), c0.cstate)

    def member_advance(s_leaves, t, plant, cstate, drawn):
        s = jax.tree.unflatten(tree, s_leaves)
        noise, d = field.step_inputs(s, mode, None, None, t, dtype, drawn)
        return field.advance(s, mode, cfg, t, plant, cstate, noise, d)

    advance = lanes.lane_function(
        member_advance,
        (member, jax.ShapeDtypeStruct((), dtype), jax.ShapeDtypeStruct(plant0.shape[1:], dtype),
         member_cs, member_drawn),
        (list(flags), False, True, jax.tree.map(lambda _: True, member_cs),
         jax.tree.map(lambda _: True, member_drawn)), B,
    )

    def step_recorded(c, drawn):
        plant, cstate, rec = advance((lane_leaves, c.t, c.plant, c.cstate, drawn))
        return loop.accept(c, plant, cstate, cfg, lane_axis=True), (c.t, c.plant) + rec

    n_rec = cfg.n_records
    rec_shapes = jax.eval_shape(
        lambda c: step_recorded(c, None if not random else jax.tree.map(
            lambda x: x[0], draw(c, 1)))[1], carry)
    bufs = jax.tree.map(lambda s: jnp.zeros((n_rec + 1,) + s.shape, s.dtype), rec_shapes)
    after = final_after or random
    carry, bufs = loop.record_loop(cfg, n_rec, carry, bufs, step_recorded,
                                   lambda c, dr: step_recorded(c, dr)[0],
                                   draw if random else None, final=not after)
    if after:  # the final state's record
        _, rec = step_recorded(carry, None if not random else jax.tree.map(
            lambda x: x[0], draw(carry, 1)))
        bufs = jax.tree.map(lambda b, r: b.at[n_rec].set(r), bufs, rec)
    t = jnp.broadcast_to(bufs[0], (B,) + bufs[0].shape)
    bufs = (t,) + jax.tree.map(from_lanes, bufs[1:])  # (B, R, ...)
    carry = carry._replace(cstate=jax.tree.map(from_lanes, carry.cstate))
    pot = per_member(lambda s, p: loop.record_potentials(s, p, mode._replace(layout="vmap")),
                     0)(leaves, bufs[1])
    return loop.trajectory(bufs, carry, features, pot)


_lanes_jit = jax.jit(simulate_lanes,
                     static_argnames=("tree", "cfg", "features", "flags", "final_after"))


def final_after_loop(controller) -> bool:
    """Where the lanes loop of this controller records the final state: after the time
    loop (True) or as its last trip (False), as measured faster.

    XLA:CPU compiles the whole loop nest into one function, and the code around the inner
    loop changes the speed of every step: with the record periods' steps inside the
    conditional of a last trip, Example II's steps ran 1.3x slower than with the final
    record after the loop, while Example I's (feedback linearization) ran 1.15-1.45x
    faster (bench/README.md). Controllers that hold their lanes programs to a chunk
    (:func:`lanes_chunk`: a large state per robot, as the adaptive one) record after.
    """
    return lanes_chunk(controller) is not None


def chunk_sizes(B: int, chunk: int | None, multiple: int = 1) -> tuple[int, int]:
    """(pieces, members per piece) for a batch of B run at most ``chunk`` members at a
    time, each piece a multiple of ``multiple`` members (but at most ``chunk``): pieces of
    that size, the last padded with copies of the last member, so that one compiled
    program runs every piece."""
    size = B if chunk is None or B <= chunk else chunk
    size = -(-size // multiple) * multiple
    if chunk is not None:
        size = min(size, max(int(chunk), 1))
    return -(-B // size), size


def run_in_chunks(fn, batched, B: int, chunk: int | None, multiple: int = 1):
    """``fn(*pieces)`` over the members in :func:`chunk_sizes` pieces, outputs joined and
    cut back to the B members.

    batched: a tuple of trees whose leaves carry a leading batch axis B (None leaves pass
    as they are); fn returns a tree of arrays with a leading axis of the piece's size.
    """
    n, size = chunk_sizes(B, chunk, multiple)
    if n == 1 and size == B:
        return fn(*batched)

    def piece(x, a):
        if x is None or np.ndim(x) == 0:
            return x
        x = x[a:a + size]
        short = size - x.shape[0]
        return x if not short else jnp.concatenate([x, jnp.repeat(x[-1:], short, axis=0)])

    outs = [fn(*jax.tree.map(lambda x, a=a: piece(x, a), batched)) for a in range(0, B, size)]
    if n == 1:
        return jax.tree.map(lambda x: x[:B], outs[0])
    return jax.tree.map(lambda *xs: jnp.concatenate(xs)[:B], *outs)


def lanes_call(system: System, plant0, keys, cfg: SimConfig, features: Features, flags):
    """:func:`simulate_lanes` compiled, split over the CPU devices when there are several
    (each device runs its share of the members on its own lanes), at most
    :func:`lanes_chunk` members at a time for the system's controller, each device's
    share padded up to a multiple of :data:`LANE_WIDTH` members. Raises
    :class:`~phalanx.sim._fast.lanes.NotLaneable` where the step has no lanes rule."""
    leaves, tree = jax.tree.flatten(system)
    B = int(np.shape(plant0)[0])
    batched = [x for x, f in zip(leaves, flags, strict=True) if f]
    after = final_after_loop(system.controller)

    def one(b_leaves, p, k):
        it = iter(b_leaves)
        lv = [next(it) if f else x for x, f in zip(leaves, flags, strict=True)]
        devices = jax.devices()
        if len(devices) < 2 or p.shape[0] % len(devices):
            return _lanes_jit(lv, Structure(tree), p, k, cfg=cfg, features=features,
                              flags=flags, final_after=after)
        return _lanes_sharded(cfg, features, flags, len(devices), after)(
            jax.tree.unflatten(tree, lv), p, k)

    n_dev = len(jax.devices())
    return run_in_chunks(one, (batched, plant0, keys), B, lanes_chunk(system.controller),
                         LANE_WIDTH * (n_dev if n_dev > 1 else 1))


@functools.lru_cache(maxsize=64)
def _lanes_sharded(cfg: SimConfig, features: Features, flags, n_devices: int,
                   final_after: bool = False):
    """The lanes simulator with the batch split over the first n CPU devices (shard_map)."""
    from jax.sharding import Mesh, PartitionSpec

    mesh = Mesh(np.array(jax.devices()[:n_devices]), ("batch",))

    def run(system, plant0, keys):
        tree = jax.tree.structure(system)
        spec = jax.tree.unflatten(tree, [PartitionSpec("batch") if f else PartitionSpec()
                                         for f in flags])

        def part(s, p, k):
            leaves, tr = jax.tree.flatten(s)
            return simulate_lanes(leaves, tr, p, k, cfg, features, flags, final_after)

        inner = jax.shard_map(
            part, mesh=mesh, in_specs=(spec, PartitionSpec("batch"), PartitionSpec("batch")),
            out_specs=PartitionSpec("batch"), check_vma=False,
        )
        return inner(system, plant0, keys)

    return jax.jit(run)


def split_over_devices(tree):
    """Place a batch (leading axis B on every leaf) across the CPU devices, B / n each.

    With one device, a batch that does not divide evenly, or traced inputs, the tree is
    returned as it is.
    """
    devices = jax.devices()
    leaves = jax.tree.leaves(tree)
    if len(devices) < 2 or not leaves or any(isinstance(x, jax.core.Tracer) for x in leaves):
        return tree
    b = np.shape(leaves[0])[0] if np.ndim(leaves[0]) else 0
    if b == 0 or b % len(devices) or any(np.ndim(x) == 0 or np.shape(x)[0] != b for x in leaves):
        return tree
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
    return jax.device_put(tree, sharding)
