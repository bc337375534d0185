"""CPU rewrites of the vector field: a jaxpr evaluated again with equivalent operations.

Two things XLA:CPU does badly for the tiny arrays of a swarm's vector field:

- sin and cos count as cheap, so XLA recomputes them in every fused kernel that uses
  them (the measurement, the controller's G^-1 and the plant's rate each call libm for
  every robot and stage). In float64 and float32 with ``fast_trig`` they become the polynomials of
  :mod:`phalanx.sim._fast.fastmath`; a single run recomputes those in each kernel that
  uses them (cheaper than kernels of their own), while libm calls, batches and lanes
  evaluate each once as ``sum([y, -0.0])`` (a reduction, which XLA treats as expensive
  and shares; -0.0 is the additive identity, so the value is y exactly). In the batched
  layouts the reduction's parts (sin r, cos r and the quadrant) are shared the same way,
  so that sin and cos of one x do not each repeat them, and the polynomials pick their
  quadrant by exact arithmetic
  (:func:`~phalanx.sim._fast.fastmath.sin_of_arith`), which vectorises; a single run keeps
  the selects, fewer instructions in scalar code.
- a ``dot_general`` with a short contraction under a batch (the controller's 2 x 2 G^-1
  applied per robot; under vmap any small matrix product) runs as a loop of tiny GEMM
  calls; it is evaluated as a product and a sum over the contraction instead, which XLA
  fuses with its neighbours. Same sums, possibly in another order: round-off.

:func:`rewritten` applies both to a function for one layout: ``"single"`` (one run),
``"vmap"`` (traced under ``jax.vmap``) or ``"lanes"`` (traced for
:mod:`phalanx.sim._fast.lanes`, which has its own rule for small products).
"""

from __future__ import annotations

import contextlib
import contextvars

import jax
import jax.numpy as jnp
import numpy as np

try:  # jax.extend imports Pallas (about 20 ms of a command's start); the same class
    from jax._src.core import Literal
except ImportError:  # pragma: no cover - JAX moved it
    from jax.extend.core import Literal

from phalanx.sim._fast import fastmath

try:  # each operation keeps its source line in the compiled program's metadata (profiling)
    from jax._src import source_info_util as _source_info
except ImportError:  # pragma: no cover - JAX moved it: the metadata names this module
    _source_info = None

LAYOUTS = ("single", "vmap", "lanes")
_SMALL_CONTRACTION = 16
# True while a rewritten function is traced: a rewritten function called inside another
# runs as it is (the outer evaluation rewrites its operations too)
_IN_REWRITE = contextvars.ContextVar("phalanx_in_rewrite", default=False)


def rewritten(fn, layout: str, fast_trig: bool = True):
    """``fn(*args)`` with its sin/cos shared (or polynomial) and small batched dots fused.

    Parameters
    ----------
    fn : a JAX function of pytrees; its non-array leaves are treated as static.
    layout : ``"single"``, ``"vmap"`` or ``"lanes"`` (see the module docstring).
    fast_trig : float64 and float32 sin/cos as :mod:`~phalanx.sim._fast.fastmath` polynomials.

    Returns
    -------
    A function with ``fn``'s signature and outputs (the same values to round-off). On a
    backend other than CPU, ``fn`` itself.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout={layout!r}: use one of {LAYOUTS}")

    def wrapped(*args):
        if jax.default_backend() != "cpu" or _IN_REWRITE.get():
            return fn(*args)
        flat, tree = jax.tree.flatten(args)
        dyn = [i for i, a in enumerate(flat) if isinstance(a, (jax.Array, np.ndarray))]

        def traced(*a):
            leaves = list(flat)
            for i, x in zip(dyn, a, strict=True):
                leaves[i] = x
            return fn(*jax.tree.unflatten(tree, leaves))

        token = _IN_REWRITE.set(True)
        try:
            closed, out_shape = jax.make_jaxpr(traced, return_shape=True)(*[flat[i] for i in dyn])
        finally:
            _IN_REWRITE.reset(token)
        out = _evaluate(closed.jaxpr, closed.consts, [flat[i] for i in dyn], layout, fast_trig)
        return jax.tree.unflatten(jax.tree.structure(out_shape), out)

    return wrapped


def _evaluate(jaxpr, consts, args, layout: str, fast_trig: bool):
    env = {}
    trig = {}  # input variable -> fastmath.parts of it: sin and cos of one x share them

    def read(v):
        return v.val if isinstance(v, Literal) else env[v]

    for v, x in zip(jaxpr.constvars, consts, strict=True):
        env[v] = x
    for v, x in zip(jaxpr.invars, args, strict=True):
        env[v] = x
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if (
            name in ("sin", "cos") and eqn.params.get("accuracy") is None
            and jnp.issubdtype(eqn.invars[0].aval.dtype, jnp.floating)
        ):
            poly = fast_trig and invals[0].dtype in (jnp.float64, jnp.float32)
            if poly:
                x = eqn.invars[0]
                p = trig.get(x) if not isinstance(x, Literal) else None
                if p is None:
                    p = fastmath.parts(invals[0])
                    if layout != "single":  # one kernel of the reduction for sin and cos
                        p = tuple(_shared(a) for a in p)
                    if not isinstance(x, Literal):
                        trig[x] = p
                if layout == "single":
                    y = (fastmath.sin_of if name == "sin" else fastmath.cos_of)(*p)
                else:
                    y = (fastmath.sin_of_arith if name == "sin" else fastmath.cos_of_arith)(*p)
            else:
                y = (jax.lax.sin if name == "sin" else jax.lax.cos)(invals[0])
            ans = y if (poly and layout == "single") else _shared(y)
        elif name == "dot_general" and layout != "lanes" and _small_batched_dot(eqn, layout):
            ans = _dot_as_reduce(*invals, eqn.params["dimension_numbers"],
                                 eqn.outvars[0].aval.dtype)
        elif name in ("pjit", "jit") and "jaxpr" in eqn.params:
            inner = eqn.params["jaxpr"]
            ans = _evaluate(inner.jaxpr, inner.consts, invals, layout, fast_trig)
        else:
            with eqn.ctx.manager, _source_of(eqn):
                ans = eqn.primitive.bind(*invals, **eqn.primitive.get_bind_params(eqn.params))
        if eqn.primitive.multiple_results or name in ("pjit", "jit"):
            for v, a in zip(eqn.outvars, ans, strict=True):
                env[v] = a
        else:
            env[eqn.outvars[0]] = ans
    return [read(v) for v in jaxpr.outvars]


def _source_of(eqn):
    """A context in which an equation's operations carry the source line it was traced at."""
    if _source_info is None:
        return contextlib.nullcontext()
    return _source_info.user_context(eqn.source_info.traceback,
                                     name_stack=eqn.source_info.name_stack)


def _shared(y):
    """y as the reduction ``sum([y, -0.0])``: XLA's CSE merges the reductions of the same
    value wherever the field computes them, and does not copy one into its users."""
    return jnp.sum(jnp.stack([y, jnp.full_like(y, -0.0)]), axis=0)


def shared(tree):
    """Every floating leaf of ``tree`` computed once (:func:`_shared`: the same values, a
    zero's sign aside), where XLA would otherwise copy the computation of a leaf into
    each kernel that reads it. Other leaves unchanged."""
    return jax.tree.map(lambda y: _shared(y) if jnp.issubdtype(y.dtype, jnp.floating) else y,
                        tree)


def _small_batched_dot(eqn, layout: str) -> bool:
    (lc, _), (lb, _) = eqn.params["dimension_numbers"]
    a = eqn.invars[0].aval
    size = int(np.prod([a.shape[i] for i in lc])) if lc else 1
    if not (lb or layout == "vmap"):
        return False  # a plain small matrix product: XLA:CPU's own dot is faster
    return size <= _SMALL_CONTRACTION and eqn.params.get("precision") is None


def _dot_as_reduce(lhs, rhs, dimension_numbers, dtype):
    """dot_general as broadcast, multiply, sum (output order: batch, lhs free, rhs free)."""
    (lc, rc), (lb, rb) = dimension_numbers
    lf = [i for i in range(lhs.ndim) if i not in lc and i not in lb]
    rf = [i for i in range(rhs.ndim) if i not in rc and i not in rb]
    nb, nl, nr, nc = len(lb), len(lf), len(rf), len(lc)
    lt = jnp.transpose(lhs, list(lb) + lf + list(lc))
    rt = jnp.transpose(rhs, list(rb) + rf + list(rc))
    lt = jax.lax.expand_dims(lt, [nb + nl + i for i in range(nr)])
    rt = jax.lax.expand_dims(rt, [nb + i for i in range(nl)])
    prod = lt.astype(dtype) * rt.astype(dtype)
    return jnp.sum(prod, axis=tuple(range(nb + nl + nr, nb + nl + nr + nc)))


def under_vmap(x) -> bool:
    """Whether ``x`` is being traced under ``jax.vmap`` (a batching tracer)."""
    try:
        from jax._src.interpreters import batching
    except ImportError:  # pragma: no cover - private module moved: assume not batched
        return False
    return isinstance(x, batching.BatchTracer)
