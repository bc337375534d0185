"""Batches with the members on the minor ("lane") axis: SIMD across runs on CPU.

``jax.vmap`` puts a batch on the leading axis of every array. For a swarm of a few robots
XLA:CPU then loops over the tiny trailing robot and coordinate axes inside every kernel
and vectorises nothing across members. Here the batch is the *last* axis of every array
instead, so that each kernel works on contiguous runs of B numbers and XLA vectorises
across members.

How: a function written for one member (:func:`phalanx.sim.field.advance`, the step of a
single run) is traced once to a jaxpr with the shapes of one member, and that jaxpr is
evaluated with every batched value carrying a trailing axis of size B (:func:`lane_eval`).
Each primitive gets the rule it needs for a trailing batch axis (elementwise: broadcast;
reductions, slices, transposes, reshapes: the same on the leading axes; small matrix
products: products and sums; ``scan`` and ``cond``: their bodies on lanes, a cond whose
branch differs between members running each branch only when some member takes it; PRNG
keys and draws, and gathers, slices and scatters at an index per member (an argmin's pick, a
neighbour list): vmap's rules over the trailing axis); a primitive without a rule raises
:class:`NotLaneable`, and :func:`phalanx.sim.simulate_batch` falls back to vmap.
Values that do not depend on a batched input (for instance target distances shared by
every member) stay unbatched.
Results agree with vmap to round-off (sums of small products possibly in another order;
``tests/test_lanes.py``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

try:  # jax.extend imports Pallas (about 20 ms of a command's start); the same class
    from jax._src.core import Literal
except ImportError:  # pragma: no cover - JAX moved it
    from jax.extend.core import Literal

_UNROLL_CONTRACTION = 8  # contractions up to this length are written out as sums


class NotLaneable(Exception):
    """The jaxpr uses a primitive that has no trailing-batch rule here."""


_ELEMENTWISE = frozenset(
    """
    abs acos acosh add and asin asinh atan atan2 atanh cbrt ceil clamp conj convert_element_type
    copy copy_p cos cosh div eq erf erf_inv erfc exp exp2 expm1 floor ge gt imag integer_pow
    is_finite le log log1p logistic lt max min mul ne neg nextafter not or pow real
    reduce_precision rem round rsqrt select_n sign sin sinh sqrt square stop_gradient sub tan
    tanh xor shift_left shift_right_logical shift_right_arithmetic population_count clz
    """.split()
)
_SAME_AXES = frozenset(
    "reduce_sum reduce_max reduce_min reduce_prod reduce_and reduce_or argmax argmin "
    "cumsum cumprod cummax cummin cumlogsumexp squeeze rev split".split()
)


class _V:
    """A value in lane evaluation: ``x`` and whether it has the trailing batch axis."""

    __slots__ = ("x", "b")

    def __init__(self, x, b: bool):
        self.x, self.b = x, b


def _to_lanes(x, shape, B: int):
    """x (member shape ``shape`` or a scalar, unbatched) as an array of shape shape + (B,)."""
    x = jnp.asarray(x)
    if x.ndim == len(shape) and x.ndim:
        x = x[..., None]
    return jnp.broadcast_to(x, tuple(shape) + (B,))


def _full(v: _V, shape, B: int):
    if v.b:
        if v.x.ndim - 1 == len(shape):
            return v.x
        # a batched scalar (B,) against member shape `shape`
        return jax.lax.broadcast_in_dim(v.x, tuple(shape) + (B,), (len(shape),))
    return _to_lanes(v.x, shape, B)


def _dot_lanes(lhs: _V, rhs: _V, dimension_numbers, out_dtype, B: int):
    """dot_general with a trailing batch axis on either operand: products and sums."""
    (lc, rc), (lb, rb) = dimension_numbers
    nl_dim = lhs.x.ndim - lhs.b
    nr_dim = rhs.x.ndim - rhs.b
    lf = [i for i in range(nl_dim) if i not in lc and i not in lb]
    rf = [i for i in range(nr_dim) if i not in rc and i not in rb]
    nb, nl, nr, nc = len(lb), len(lf), len(rf), len(lc)
    lx = lhs.x if lhs.b else lhs.x[..., None]
    rx = rhs.x if rhs.b else rhs.x[..., None]
    lx = jnp.transpose(lx, list(lb) + lf + list(lc) + [nl_dim])
    rx = jnp.transpose(rx, list(rb) + rf + list(rc) + [nr_dim])
    lx = jax.lax.expand_dims(lx, [nb + nl + i for i in range(nr)])
    rx = jax.lax.expand_dims(rx, [nb + i for i in range(nl)])
    lx, rx = lx.astype(out_dtype), rx.astype(out_dtype)
    k = nb + nl + nr
    C = int(np.prod(lx.shape[k:k + nc])) if nc else 1
    if nc and C <= _UNROLL_CONTRACTION:
        # a short contraction as a sum of products: elementwise, fused with its neighbours
        # (a reduction would be a kernel of its own)
        lx = lx.reshape(lx.shape[:k] + (C,) + lx.shape[k + nc:])
        rx = rx.reshape(rx.shape[:k] + (int(np.prod(rx.shape[k:k + nc])),) + rx.shape[k + nc:])
        out = lx[(slice(None),) * k + (0,)] * rx[(slice(None),) * k + (0,)]
        for c in range(1, C):
            out = out + lx[(slice(None),) * k + (c,)] * rx[(slice(None),) * k + (c,)]
    else:
        out = jnp.sum(lx * rx, axis=tuple(range(k, k + nc)))
    if out.shape[-1] != B:
        out = jnp.broadcast_to(out, out.shape[:-1] + (B,))
    return out


def _plain(prim, params: dict, vals: list[_V], shape, dtype, B: int) -> list[_V]:
    """One primitive on plain (unsplit) values; shape, dtype: the first output's, per member."""
    name = prim.name
    if not any(v.b for v in vals):
        ans = prim.bind(*[v.x for v in vals], **prim.get_bind_params(params))
        ans = ans if prim.multiple_results else [ans]
        return [_V(a, False) for a in ans]
    if name in _ELEMENTWISE:
        xs = [_full(v, shape, B) for v in vals]
        ans = prim.bind(*xs, **params)
        return [_V(ans, True)]
    if name in _SAME_AXES:
        (v,) = vals
        ans = prim.bind(v.x, **params)
        ans = ans if prim.multiple_results else [ans]
        return [_V(a, True) for a in ans]
    if name == "bitcast_convert_type" and len(vals) == 1 and (
            jnp.dtype(params["new_dtype"]).itemsize == jnp.result_type(vals[0].x).itemsize):
        return [_V(prim.bind(_full(vals[0], shape, B), **params), True)]
    if name == "broadcast_in_dim":
        (v,) = vals[:1]
        if len(vals) > 1:
            raise NotLaneable("broadcast_in_dim with dynamic shape")
        nd = len(params["shape"])
        ans = jax.lax.broadcast_in_dim(
            v.x, tuple(params["shape"]) + (B,), tuple(params["broadcast_dimensions"]) + (nd,))
        return [_V(ans, True)]
    if name == "reshape":
        if len(vals) > 1 or params.get("dimensions") is not None:
            raise NotLaneable("reshape with dimensions")
        return [_V(jnp.reshape(vals[0].x, tuple(params["new_sizes"]) + (B,)), True)]
    if name == "transpose":
        perm = tuple(params["permutation"])
        return [_V(jnp.transpose(vals[0].x, perm + (len(perm),)), True)]
    if name == "slice":
        st = params["strides"]
        ans = jax.lax.slice(vals[0].x, tuple(params["start_indices"]) + (0,),
                            tuple(params["limit_indices"]) + (B,),
                            None if st is None else tuple(st) + (1,))
        return [_V(ans, True)]
    if name == "concatenate":
        xs = [_full(v, v.x.shape[:v.x.ndim - v.b], B) for v in vals]
        return [_V(jax.lax.concatenate(xs, params["dimension"]), True)]
    if name == "stack":
        member = shape[:params["axis"]] + shape[params["axis"] + 1:]
        xs = [_full(v, member, B) for v in vals]
        return [_V(prim.bind(*xs, **params), True)]
    if name == "pad":
        op, pv = vals
        if pv.b:
            raise NotLaneable("pad with a batched padding value")
        cfg = tuple(params["padding_config"]) + ((0, 0, 0),)
        return [_V(jax.lax.pad(_full(op, op.x.shape[:op.x.ndim - op.b], B), pv.x, cfg), True)]
    if name == "dot_general":
        lhs, rhs = vals
        dt = params.get("preferred_element_type") or dtype
        return [_V(_dot_lanes(lhs, rhs, params["dimension_numbers"], dt, B), True)]
    if name == "gather":
        op, idx = vals
        if idx.b:  # an index per member (an argmin's pick, a neighbour list): vmap's rule
            return _per_member(prim, params, vals)
        dn = params["dimension_numbers"]
        dn = dn._replace(offset_dims=tuple(dn.offset_dims) + (len(shape),))
        pp = dict(params, dimension_numbers=dn, slice_sizes=tuple(params["slice_sizes"]) + (B,))
        return [_V(prim.bind(op.x, idx.x, **pp), True)]
    if name in _SCATTERS:
        op, idx, upd = vals
        if idx.b:
            return _per_member(prim, params, vals)
        o = _full(op, op.x.shape[:op.x.ndim - op.b], B)
        u = _full(upd, upd.x.shape[:upd.x.ndim - upd.b], B)
        dn = params["dimension_numbers"]
        # the batch axis, last in the operand and in the updates, is one more window axis
        dn = dn._replace(update_window_dims=tuple(dn.update_window_dims) + (u.ndim - 1,))
        return [_V(prim.bind(o, idx.x, u, **dict(params, dimension_numbers=dn)), True)]
    if name == "dynamic_slice":
        op, *idx = vals
        if any(i.b for i in idx):
            return _per_member(prim, params, vals)
        ans = jax.lax.dynamic_slice(op.x, [i.x for i in idx] + [0],
                                    tuple(params["slice_sizes"]) + (B,))
        return [_V(ans, True)]
    if name == "dynamic_update_slice":
        op, upd, *idx = vals
        if any(i.b for i in idx):
            return _per_member(prim, params, vals)
        o = _full(op, op.x.shape[:op.x.ndim - op.b], B)
        u = _full(upd, upd.x.shape[:upd.x.ndim - upd.b], B)
        zero = jnp.zeros((), idx[0].x.dtype) if idx else 0
        return [_V(jax.lax.dynamic_update_slice(o, u, [i.x for i in idx] + [zero]), True)]
    if name in _PER_MEMBER:  # keys and random bits
        return _per_member(prim, params, vals)
    raise NotLaneable(f"no trailing-batch rule for {name!r}")


def _per_member(prim, params: dict, vals: list[_V]) -> list[_V]:
    """vmap's batching rule of ``prim``, over the trailing axis."""
    ans = jax.vmap(lambda *xs: prim.bind(*xs, **params),
                   in_axes=[-1 if v.b else None for v in vals], out_axes=-1)(
                       *[v.x for v in vals])
    ans = ans if prim.multiple_results else [ans]
    return [_V(a, True) for a in ans]


_PER_MEMBER = frozenset({"random_bits", "random_wrap", "random_unwrap", "random_seed",
                         "random_fold_in", "random_split", "random_clone", "threefry2x32"})


def _apply(eqn, vals: list[_V], B: int) -> list[_V]:
    if eqn.primitive.name in _CALLS:
        return _call(eqn, vals, B)
    if eqn.primitive.name == "scan":
        return _scan(eqn, vals, B)
    if eqn.primitive.name == "cond":
        return _cond(eqn, vals, B)
    aval = eqn.outvars[0].aval
    with eqn.ctx.manager:
        return _plain(eqn.primitive, dict(eqn.params), vals, aval.shape, aval.dtype, B)


_SCATTERS = frozenset({"scatter", "scatter-add", "scatter_add", "scatter-mul", "scatter_mul",
                       "scatter-min", "scatter_min", "scatter-max", "scatter_max"})
_CALLS = frozenset({"pjit", "jit", "closed_call", "core_call", "custom_jvp_call",
                    "custom_vjp_call", "custom_vjp_call_jaxpr", "remat", "checkpoint"})


def _call(eqn, vals: list[_V], B: int) -> list[_V]:
    p = eqn.params
    inner = p.get("jaxpr") or p.get("call_jaxpr") or p.get("fun_jaxpr")
    if inner is None:
        raise NotLaneable(f"{eqn.primitive.name} without an inner jaxpr")
    if hasattr(inner, "jaxpr"):  # a ClosedJaxpr
        jaxpr, consts = inner.jaxpr, inner.consts
    else:
        jaxpr, consts = inner, ()
    n = len(jaxpr.invars)
    return _eval(jaxpr, [_V(c, False) for c in consts], vals[len(vals) - n:], B)


def _scan(eqn, vals: list[_V], B: int) -> list[_V]:
    """``lax.scan`` (and ``fori_loop`` with static bounds) on lanes: the body evaluated on
    lanes inside a scan; xs and ys keep the scan axis first and the batch axis last. A carry
    is batched where its start is or where the body makes it so (found by tracing the body
    until the carries' flags stop changing)."""
    p = eqn.params
    closed = p["jaxpr"]
    nc, ncar = p["num_consts"], p["num_carry"]
    consts, carry, xs = vals[:nc], vals[nc:nc + ncar], vals[nc + ncar:]
    body_consts = [_V(c, False) for c in closed.consts]
    avals = [v.aval for v in closed.jaxpr.invars[nc:nc + ncar]]
    member = [a.shape for a in avals]
    xb = [v.b for v in xs]

    def make_body(cb, seen: dict):
        def body(c, x):
            outs = _eval(closed.jaxpr, body_consts,
                         consts + [_V(a, f) for a, f in zip(c, cb, strict=True)]
                         + [_V(a, f) for a, f in zip(x, xb, strict=True)], B)
            seen["carry"] = [o.b for o in outs[:ncar]]
            seen["ys"] = [o.b for o in outs[ncar:]]
            new = [_full(o, m, B) if f else o.x
                   for o, m, f in zip(outs[:ncar], member, cb, strict=True)]
            return new, [o.x for o in outs[ncar:]]
        return body

    def start(cb):
        return [_full(v, a.shape, B).astype(a.dtype) if f else jnp.asarray(v.x, a.dtype)
                for v, a, f in zip(carry, avals, cb, strict=True)]

    cb = [v.b for v in carry]
    seen: dict = {}
    for _ in range(ncar + 1):  # each round batches at least one more carry, or stops
        jax.eval_shape(make_body(cb, seen), start(cb),
                       [jax.ShapeDtypeStruct(np.shape(v.x)[1:], jnp.result_type(v.x)) for v in xs])
        grown = [a or f for a, f in zip(cb, seen["carry"], strict=True)]
        if grown == cb:
            break
        cb = grown
    final, ys = jax.lax.scan(make_body(cb, seen), start(cb), [v.x for v in xs],
                             length=p["length"], reverse=p["reverse"], unroll=p["unroll"])
    return ([_V(c, f) for c, f in zip(final, cb, strict=True)]
            + [_V(y, f) for y, f in zip(ys, seen["ys"], strict=True)])


def _cond(eqn, vals: list[_V], B: int) -> list[_V]:
    """``lax.cond`` / ``switch`` on lanes: with a shared branch index, the branches on lanes
    inside a cond (an output batched where any branch makes it so); with an index per
    member, each branch that some member takes evaluated on every lane and each lane's
    output selected (vmap evaluates every branch)."""
    index, ops = vals[0], vals[1:]
    branches = eqn.params["branches"]
    avals = [v.aval for v in eqn.outvars]

    def run(closed):
        return _eval(closed.jaxpr, [_V(c, False) for c in closed.consts], ops, B)

    if index.b:
        outs = [_needed(k, br, run, index.x, avals, B) for k, br in enumerate(branches)]
        idx = index.x if len(branches) > 2 else index.x.astype(bool)
        res = []
        for k, a in enumerate(avals):
            xs = [_full(o[k], a.shape, B) for o in outs]
            res.append(_V(jax.lax.select_n(jnp.broadcast_to(idx, xs[0].shape), *xs), True))
        return res
    flags = [False] * len(avals)
    for br in branches:
        seen: dict = {}

        def probe(br=br, seen=seen):
            outs = run(br)
            seen["b"] = [o.b for o in outs]
            return [o.x for o in outs]

        jax.eval_shape(probe)
        flags = [f or b for f, b in zip(flags, seen["b"], strict=True)]

    def branch(br):
        def f():
            return [_full(o, a.shape, B) if fl else jnp.asarray(o.x, a.dtype)
                    for o, a, fl in zip(run(br), avals, flags, strict=True)]
        return f

    outs = jax.lax.switch(index.x, [branch(br) for br in branches])
    return [_V(o, f) for o, f in zip(outs, flags, strict=True)]


def _needed(k: int, br, run, index, avals, B: int) -> list[_V]:
    """Branch k of a cond whose index differs between lanes, on lanes, evaluated only when
    some lane takes it (a cond on ``any(index == k)``; zeros otherwise, which no lane then
    selects): a branch that no member needs in this call costs nothing, as in one run."""
    if any(jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key) for a in avals):
        return run(br)

    def take():
        return [_full(o, a.shape, B) for o, a in zip(run(br), avals, strict=True)]

    def skip():
        return [jnp.zeros(tuple(a.shape) + (B,), a.dtype) for a in avals]

    outs = jax.lax.cond(jnp.any(index == k), take, skip)
    return [_V(o, True) for o in outs]


def _eval(jaxpr, consts: list[_V], args: list[_V], B: int) -> list[_V]:
    env: dict[Any, _V] = {}

    def read(v):
        return _V(v.val, False) if isinstance(v, Literal) else env[v]

    for v, c in zip(jaxpr.constvars, consts, strict=True):
        env[v] = c
    for v, a in zip(jaxpr.invars, args, strict=True):
        env[v] = a
    for eqn in jaxpr.eqns:
        outs = _apply(eqn, [read(v) for v in eqn.invars], B)
        for v, o in zip(eqn.outvars, outs, strict=True):
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


def lane_eval(closed_jaxpr, args, batched, B: int):
    """Evaluate ``closed_jaxpr`` (traced for one member) on lanes.

    args: flat arguments; an argument with ``batched[i]`` has the member's shape plus a
    trailing axis of size B. Returns the flat outputs, each with a trailing axis of B.
    """
    vals = [_V(a, bool(b)) for a, b in zip(args, batched, strict=True)]
    outs = _eval(closed_jaxpr.jaxpr, [_V(c, False) for c in closed_jaxpr.consts], vals, B)
    return [o.x if o.b else _to_lanes(o.x, np.shape(o.x), B) for o in outs]


def lane_function(fn, member_args, batched, B: int):
    """``fn`` (written for one member) as a function of lane arguments.

    member_args: the tuple of ``fn``'s positional arguments as ShapeDtypeStructs (or
    arrays) with one member's shapes; batched: the same pytree of bools. Returns
    ``g(lane_args) -> lane outputs``: lane_args is the same tuple with a trailing batch
    axis of size B on every batched leaf.
    """
    flat, tree = jax.tree.flatten(member_args)
    flags = tree.flatten_up_to(batched)
    closed, out_shape = jax.make_jaxpr(lambda *a: fn(*jax.tree.unflatten(tree, a)),
                                       return_shape=True)(*flat)
    out_tree = jax.tree.structure(out_shape)

    def g(lane_args):
        flat_l = tree.flatten_up_to(lane_args)
        return jax.tree.unflatten(out_tree, lane_eval(closed, flat_l, flags, B))

    return g
