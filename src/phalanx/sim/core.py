"""The closed loop: plant, sensing, controller, actuators and events, stepped with RK4.

Two ways to close the loop (design notes, section 3):

- ``continuous`` (the paper's): the controller is part of the vector field and is
  evaluated at every RK4 stage; its states (the integral of f, the fuzzy
  parameters) are integrated with the plant. Noise and random disturbances are
  drawn once per step and held over its stages.
- ``sampled`` (a real robot's): every control period ``dt`` the robots measure, the
  controller computes (F, tau) once, and the plant is integrated over the period under
  that held input with ``substeps`` RK4 sub-steps; controller states advance once
  per period (forward Euler).

The simulator is one pure function of a :class:`System` pytree, the initial plant
state and a PRNG key, compiled with ``jax.jit`` and looped with ``jax.lax.scan``;
``jax.vmap`` batches it. A run whose state becomes non-finite or leaves the bound
is frozen at its last good state and marked in its :class:`Trajectory`; the other
members of a batch are unaffected.

Speed (see ``bench/README.md`` for the figures):

- **Specialisation.** :func:`simulate_jit` and :func:`simulate_batch` look at the
  concrete System before compiling and leave out what a run does not use
  (:class:`Features`): no PRNG work without noise or random disturbances, no actuator
  model for ideal actuators, no failure masks without failures. What is left out
  contributes exact zeros (``x + 0``, ``clip(x, -inf, inf)``), so results are the same up
  to round-off. The ``.lower`` of both compiles the general loop (valid for any data of
  the same shapes) unless it is given ``features=``; :func:`system_features` says what a
  System needs.
- **XLA CPU.** The time loop of one run is a tiny computation repeated thousands of
  times; XLA's CPU runtime dispatches every fused kernel of the loop body separately
  unless the whole ``while`` loop is compiled into one function. XLA does that only for
  loops under ``xla_cpu_small_while_loop_byte_threshold`` (1 kB by default). Importing
  this module raises that threshold and turns XLA's experimental YNNPACK kernels off in
  ``XLA_FLAGS`` (see :func:`configure_xla_cpu`), which makes a small run several times
  faster and a batch four times faster. It must happen before JAX's CPU backend starts:
  import this module before running any JAX computation (it warns otherwise), or set the
  flags yourself. ``PHALANX_XLA_FLAGS=0`` turns this off.
- Records (the time included) are written into preallocated buffers (no copy at the
  end), the final record as the loop's last trip; the potential of the recorded states is
  evaluated after the loop, on lanes over chunks of records. :func:`simulate_jit` leaves
  ``u = u_cmd`` and ``d = 0`` out of its executable when the run has no actuator model or
  disturbance (its Trajectory then holds u_cmd itself as u, and a shared zero array as d),
  and remembers the features of Systems made of JAX arrays. XLA:CPU runs the kernels
  outside a loop on several threads when more than 8 are ready at once; keeping the work
  around the loop small keeps a run on one thread (``bench/README.md``).
"""

from __future__ import annotations

import contextvars
import functools
import inspect
import os
import warnings
from typing import Any, NamedTuple

import jax
import jax.extend.core
import jax.numpy as jnp
import numpy as np
from jax import Array

from phalanx.sim._fast import fastmath
from phalanx.sim._fast import lanes
from phalanx.model.actuators import Actuators, apply_actuators
from phalanx.controllers.base import Signals
from phalanx.model.events import Disturbance, Failures, disturbance_at, failed_mask
from phalanx.model.robots import RobotParams, unicycle_dynamics
from phalanx.model.sensing import (
    Measurement,
    NoiseDraws,
    Sensing,
    draw_noise,
    measure,
    measure_with_draws,
    true_measurement,
)

# --- XLA:CPU setting ------------------------------------------------------------------

SMALL_WHILE_LOOP_FLAG = "xla_cpu_small_while_loop_byte_threshold"
SMALL_WHILE_LOOP_BYTES = int(os.environ.get("PHALANX_SMALL_LOOP_BYTES", str(1 << 30)))
# flatten the call graph after fusion rather than before: XLA then fuses the loop's
# computations before inlining them, which makes a time step about 6 % shorter
FLATTEN_FLAG = "xla_cpu_flatten_after_fusion"
YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"
EIGEN_FLAG = "--xla_cpu_multi_thread_eigen"
DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"


def configure_xla_cpu(*, devices: int | None = None, force: bool = False) -> str:
    """Set the XLA:CPU options phalanx is fast with; returns the resulting ``XLA_FLAGS``.

    Called when this module is imported. Adds to ``XLA_FLAGS``, keeping what the user set
    (an option the user set is never changed):

    - ``--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=2^30``: XLA
      compiles a run's whole time loop into one function instead of dispatching each of
      its kernels (1 kB by default; ``PHALANX_SMALL_LOOP_BYTES`` changes the value);
    - ``xla_cpu_flatten_after_fusion`` (in the same option): XLA's call graph is
      flattened after fusion instead of before (Example I's time step about 6 % shorter);
    - ``--xla_cpu_experimental_ynn_fusion_type=`` (empty: off): XLA's experimental YNNPACK
      kernels are slower for the loop's small arrays and keep the loop from being compiled
      as one function (4x the time of a batch of runs);
    - ``--xla_cpu_multi_thread_eigen=false``: the matrix products XLA hands to Eigen run on
      Eigen's single-threaded device. A run's products are tiny (6 x 6 for Example I, 12
      per step) and the thread-pool device costs more per call than it can share out:
      Example I 8 % faster (ratio to C 1.96-1.99 -> 1.82-1.89); dense swarms up to
      N = 4096, sparse ones and batches measured the same (bench/README.md, change 13);
    - with ``devices=n``, ``--xla_force_host_platform_device_count=n``: n CPU devices, over
      which :func:`simulate_batch` splits a batch (one per core).

    XLA reads ``XLA_FLAGS`` once, when JAX's CPU backend starts: if it has started
    already, this warns and changes nothing. ``PHALANX_XLA_FLAGS=0`` turns it off (unless
    ``force``).
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("PHALANX_XLA_FLAGS", "1") == "0" and not force:
        return flags
    parts = flags.split()
    added = []
    for name, opt in ((SMALL_WHILE_LOOP_FLAG, f"{SMALL_WHILE_LOOP_FLAG}={SMALL_WHILE_LOOP_BYTES}"),
                      (FLATTEN_FLAG, FLATTEN_FLAG)):
        if name in flags:
            continue
        for i, p in enumerate(parts):
            if p.startswith("--xla_backend_extra_options="):
                parts[i] = p + ("," if not p.endswith("=") else "") + opt
                break
        else:
            parts.append(f"--xla_backend_extra_options={opt}")
        added.append(opt)
    if YNN_FLAG not in flags:
        parts.append(YNN_FLAG + "=")
        added.append(YNN_FLAG + "=")
    if EIGEN_FLAG not in flags:
        parts.append(EIGEN_FLAG + "=false")
        added.append(EIGEN_FLAG + "=false")
    if devices and DEVICE_COUNT_FLAG not in flags:
        parts.append(f"{DEVICE_COUNT_FLAG}={int(devices)}")
        added.append(parts[-1])
    if not added:
        return flags
    if _backend_started():
        warnings.warn(
            "phalanx: JAX's backend started before phalanx.sim.core was imported, so its "
            f"XLA_FLAGS settings ({' '.join(added)}) cannot take effect and small runs will be "
            "several times slower: import phalanx.sim.core before running JAX code, or set "
            "XLA_FLAGS yourself (see phalanx.sim.core.configure_xla_cpu)",
            stacklevel=2,
        )
        return flags
    os.environ["XLA_FLAGS"] = " ".join(parts)
    return os.environ["XLA_FLAGS"]


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", None))
    except (ImportError, AttributeError):  # private API moved: assume not started
        return False


configure_xla_cpu()

LOOPS = ("continuous", "sampled")
STAGES = ("unrolled", "looped")
STATUS_OK, STATUS_NONFINITE, STATUS_BOUND = 0, 1, 2
STATUS_NAMES = {STATUS_OK: "ok", STATUS_NONFINITE: "non-finite state", STATUS_BOUND: "state out of bound"}

# apply_actuators(u, a, plant) holds wheel torques in the motors' speed-torque envelope
_ACTUATORS_TAKE_PLANT = "plant" in inspect.signature(apply_actuators).parameters


class System(NamedTuple):
    """Everything that defines a run except the initial state and the seed (a pytree)."""

    robots: RobotParams
    formation: Any
    controller: Any
    sensing: Sensing
    disturbance: Disturbance
    failures: Failures
    actuators: Actuators


class SimConfig(NamedTuple):
    """Static settings of a run.

    dt: step [s] (the control period in the ``sampled`` loop).
    n_records: number of recorded points before the final one.
    record_every: steps between records; the run has ``n_records * record_every`` steps.
    substeps: RK4 sub-steps per step.
    loop: ``"continuous"`` or ``"sampled"``.
    bound: a run is stopped when any |state| exceeds it.
    unroll: time-loop iterations per loop trip (``lax.scan``'s ``unroll``); 1 is fastest
    on CPU for small swarms.
    stages: how the ``continuous`` loop's RK4 stages are compiled. ``"unrolled"``: the
    four written out, the fastest loop. ``"looped"``: stages 2-4 as a loop of three trips
    over one copy of the vector field, which XLA compiles in about 60 % of the time
    (Example I: 0.75 s against 1.25 s; Example II: 4.3 s against 7.2 s) for a loop up to
    7 % slower (Example I; Example II's is not slower): for a run compiled to be run once
    (:func:`phalanx.runner.run`, ``phalanx run``). The same RK4, summed in another order.
    """

    dt: float
    n_records: int
    record_every: int = 1
    substeps: int = 1
    loop: str = "continuous"
    bound: float = 1e6
    unroll: int = 1
    stages: str = "unrolled"

    @property
    def n_steps(self) -> int:
        return self.n_records * self.record_every


class Trajectory(NamedTuple):
    """A recorded run. R = n_records + 1 points (the last is the final state).

    t: (R,) [s]; plant: (R, N, 5) states; u_cmd: (R, N, 2) controller commands;
    u: (R, N, 2) inputs after the actuators (without d); d: (R, N, 2) disturbances;
    potential: (R,) true F(z); aux: dict of (R, N, ...) controller diagnostics;
    cstate: the controller state at the end; status: () 0 ok, 1 non-finite, 2 bound;
    t_fail: () time of divergence [s] (inf when none); robot_fail: () index (-1 when none);
    n_valid: () number of leading records before divergence.
    """

    t: Array
    plant: Array
    u_cmd: Array
    u: Array
    d: Array
    potential: Array
    aux: dict
    cstate: Any
    status: Array
    t_fail: Array
    robot_fail: Array
    n_valid: Array


class Features(NamedTuple):
    """What a run uses (static: each combination is its own compilation).

    noise: measurement noise (a PRNG draw per step); noise_draws: draw the noise once per
    step for all RK4 stages (needs the known :class:`~phalanx.model.sensing.Sensing`, otherwise
    :func:`~phalanx.model.sensing.measure` is called in each stage); disturbance: any nonzero
    d; random_disturbance: its white-noise part; failures: some robot fails;
    actuators: limits, dead-zones or wheels. All on is the general loop.
    """

    noise: bool = True
    noise_draws: bool = False
    disturbance: bool = True
    random_disturbance: bool = True
    failures: bool = True
    actuators: bool = True


ALL_FEATURES = Features()

_KNOWN_FIELDS = {
    Sensing: {("noise_scale",)},
    Disturbance: {("constant", "amplitude", "frequency", "phase", "std")},
    Failures: {("fail_time",)},
    Actuators: {
        ("force_limit", "torque_limit", "force_deadzone", "torque_deadzone", "wheel_radius",
         "track", "wheel_torque_limit"),
        ("force_limit", "torque_limit", "force_deadzone", "torque_deadzone", "wheel_radius",
         "track", "wheel_torque_limit", "max_wheel_speed"),
    },
}


def _host(part) -> dict | None:
    """The fields of a known NamedTuple as NumPy arrays; None if unknown or traced."""
    cls = type(part)
    if cls not in _KNOWN_FIELDS or tuple(cls._fields) not in _KNOWN_FIELDS[cls]:
        return None
    out = {}
    for name, leaf in zip(cls._fields, part):
        if leaf is None:
            continue
        if isinstance(leaf, jax.core.Tracer):
            return None
        out[name] = np.asarray(leaf)
    return out


_FEATURES_CACHE: dict = {}


def system_features(system: System) -> Features:
    """The :class:`Features` a concrete System needs (all on when it is traced or unknown).

    Works on single Systems and on batches (leading axis B): a feature is on if any
    member needs it. Remembered for Systems whose parts are JAX arrays (immutable), so
    that calling the compiled simulator again with the same System costs no host reads.
    """
    parts = (system.sensing, system.disturbance, system.failures, system.actuators)
    leaves = tuple(jax.tree.leaves(parts))
    cacheable = all(isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer)
                    for x in leaves)
    if cacheable:
        hit = _FEATURES_CACHE.get(tuple(map(id, leaves)))
        if hit is not None and all(x is y for x, y in zip(hit[0], leaves)):
            return hit[1]
    feats = _system_features(parts)
    if cacheable:
        if len(_FEATURES_CACHE) >= 64:
            _FEATURES_CACHE.clear()
        _FEATURES_CACHE[tuple(map(id, leaves))] = (leaves, feats)
    return feats


def _system_features(parts) -> Features:
    s, d, f, a = (_host(p) for p in parts)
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


class _Carry(NamedTuple):
    t: Array
    plant: Array
    cstate: Any
    status: Array
    t_fail: Array
    robot_fail: Array
    step: Array


_NoiseDraws = NoiseDraws


def _mask_tree(tree, keep: Array):
    """Zero the leading-axis entries of every leaf where keep is False."""
    return jax.tree.map(lambda a: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, 0.0), tree)


def _tree_axpy(a, x, y):
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


def _rk4_combine(h, y, k1, k2, k3, k4):
    incr = jax.tree.map(lambda a, b, c, d: (a + 2.0 * b + 2.0 * c + d) / 6.0, k1, k2, k3, k4)
    return _tree_axpy(h, incr, y)


def rk4_step(field, t, y, h):
    """One classical RK4 step of ``field(t, y) -> (dy, out)``; returns (y_next, out at stage 1)."""
    k1, out = field(t, y)
    return _rk4_from_k1(field, t, y, h, k1), out


def _rk4_from_k1(field, t, y, h, k1):
    """RK4 step whose first stage ``k1 = field(t, y)[0]`` is already known."""
    k2, _ = field(t + 0.5 * h, _tree_axpy(0.5 * h, k1, y))
    k3, _ = field(t + 0.5 * h, _tree_axpy(0.5 * h, k2, y))
    k4, _ = field(t + h, _tree_axpy(h, k3, y))
    return _rk4_combine(h, y, k1, k2, k3, k4)


def _rk4_from_k1_looped(field, t, y, h, k1):
    """:func:`_rk4_from_k1` with stages 2-4 as a loop of three trips (one copy of the
    field to compile): stage i+1 starts from y + c_i h k_i (c = 1/2, 1/2, 1) and adds
    its rate with weight w_i (2, 2, 1) to the sum k1 + 2 k2 + 2 k3 + k4."""
    def trip(i, carry):
        k, total = carry
        c = jnp.where(i == 2, 1.0, 0.5).astype(h.dtype)
        w = jnp.where(i == 2, 1.0, 2.0).astype(h.dtype)
        k_next, _ = field(t + c * h, _tree_axpy(c * h, k, y))
        return k_next, _tree_axpy(w, k_next, total)

    _, total = jax.lax.fori_loop(0, 3, trip, (k1, k1))
    return _tree_axpy(h / 6.0, total, y)


# --- CPU rewrites of the vector field ------------------------------------------------
#
# Two things XLA:CPU does badly for the tiny arrays of a swarm's vector field, fixed by
# tracing the field to a jaxpr and evaluating it again with equivalent operations:
#
# - sin and cos count as cheap, so XLA recomputes them in every fused kernel that uses
#   them (the measurement, the controller's G^-1, the plant's rate each call libm for
#   every robot and stage: about half of a small run's time). In float64 they are
#   replaced by phalanx.sim._fast.fastmath's polynomials, which a single run recomputes in each
#   kernel that uses them (cheaper than a kernel of their own); libm calls (float32,
#   PHALANX_FAST_TRIG=0) and batches evaluate each once as ``sum([y, -0.0])`` (a
#   reduction, which XLA treats as expensive and shares), bit for bit the same value.
# - a dot_general with a short contraction (the controller's 2 x 2 G^-1 applied per
#   robot; under vmap any small matrix product) runs as a loop of tiny GEMM calls; it is
#   evaluated as a product and a sum over the contraction instead, which XLA fuses with
#   its neighbours. Same sums, possibly another order: round-off.

_SMALL_CONTRACTION = 16
# True while simulate() is traced under vmap: then every dot of the field gets batch dims
_TRACING_BATCH = contextvars.ContextVar("phalanx_tracing_batch", default=False)
# True while a function wrapped by _share_trig is traced: inner wrapped functions run as
# they are (the outer evaluation rewrites their operations too)
_IN_REWRITE = contextvars.ContextVar("phalanx_in_rewrite", default=False)


def _share_trig(fn):
    """``fn`` with its sin/cos shared and its small batched dots fused (CPU only)."""

    def wrapped(*args):
        if (jax.default_backend() != "cpu" or os.environ.get("PHALANX_SHARE_TRIG", "1") == "0"
                or _IN_REWRITE.get()):
            return fn(*args)  # (inside another rewritten function: that one rewrites it all)
        flat, tree = jax.tree.flatten(args)
        dyn = [i for i, a in enumerate(flat) if isinstance(a, (jax.Array, np.ndarray))]

        def traced(*a):
            leaves = list(flat)
            for i, x in zip(dyn, a):
                leaves[i] = x
            return fn(*jax.tree.unflatten(tree, leaves))

        token = _IN_REWRITE.set(True)
        try:
            closed, out_shape = jax.make_jaxpr(traced, return_shape=True)(*[flat[i] for i in dyn])
        finally:
            _IN_REWRITE.reset(token)
        out = _eval_sharing_trig(closed.jaxpr, closed.consts, [flat[i] for i in dyn])
        return jax.tree.unflatten(jax.tree.structure(out_shape), out)

    return wrapped


def _eval_sharing_trig(jaxpr, consts, args):
    from jax.extend.core import Literal

    env = {}

    def read(v):
        return v.val if isinstance(v, Literal) else env[v]

    for v, x in zip(jaxpr.constvars, consts):
        env[v] = x
    for v, x in zip(jaxpr.invars, args):
        env[v] = x
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if (
            name in ("sin", "cos") and eqn.params.get("accuracy") is None
            and jnp.issubdtype(eqn.invars[0].aval.dtype, jnp.floating)
        ):
            y = _trig(name, invals[0])
            # in a single run the float64 polynomial is cheaper to recompute in each kernel
            # that uses it than to keep as kernels of their own (2 kernels fewer per stage,
            # 2.5 % of Example I, bench/README.md); libm calls and batches keep it shared
            recompute = (_fast_trig(invals[0]) and not lanes.TRACING.get()
                         and not _TRACING_BATCH.get())
            ans = y if recompute else _shared(y)
        elif name == "dot_general" and _small_batched_dot(eqn) and not lanes.TRACING.get():
            ans = _dot_as_reduce(*invals, eqn.params["dimension_numbers"],
                                 eqn.outvars[0].aval.dtype)
        elif name in ("pjit", "jit") and "jaxpr" in eqn.params:
            inner = eqn.params["jaxpr"]
            ans = _eval_sharing_trig(inner.jaxpr, inner.consts, invals)
        else:
            with eqn.ctx.manager:
                ans = eqn.primitive.bind(*invals, **eqn.primitive.get_bind_params(eqn.params))
        if eqn.primitive.multiple_results or name in ("pjit", "jit"):
            for v, a in zip(eqn.outvars, ans):
                env[v] = a
        else:
            env[eqn.outvars[0]] = ans
    return [read(v) for v in jaxpr.outvars]


def _fast_trig(x) -> bool:
    return x.dtype == jnp.float64 and os.environ.get("PHALANX_FAST_TRIG", "1") != "0"


def _trig(name: str, x):
    """sin or cos of x: the vectorisable polynomial in float64 (see fastmath), else XLA's."""
    if _fast_trig(x):
        return fastmath.sin(x) if name == "sin" else fastmath.cos(x)
    return jax.lax.sin(x) if name == "sin" else jax.lax.cos(x)


def _shared(y):
    """y as a reduction, ``sum([y, -0.0])`` (-0.0 is the additive identity: y exactly).

    XLA's CSE merges the reductions of the same value wherever the field computes them,
    and does not copy a reduction into the kernels that use it.
    """
    return jnp.sum(jnp.stack([y, jnp.full_like(y, -0.0)]), axis=0)


def _small_batched_dot(eqn) -> bool:
    (lc, _), (lb, _) = eqn.params["dimension_numbers"]
    a = eqn.invars[0].aval
    size = int(np.prod([a.shape[i] for i in lc])) if lc else 1
    if not (lb or _TRACING_BATCH.get()):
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


# --- One step ------------------------------------------------------------------


def _step_inputs(system: System, feats: Features, key: Array, step: Array, t: Array, dtype,
                 drawn=None):
    """What is held over one step: the noise source (None, draws or a key) and d (N, 2) or None.

    drawn: this step's (noise, d) from :func:`_draw_steps`, when they were drawn ahead.
    """
    noise = d = None
    if drawn is not None:
        noise, d = drawn
    elif feats.noise or feats.random_disturbance:
        k_noise, k_dist = jax.random.split(jax.random.fold_in(key, step))
        if feats.noise:
            noise = _draw_noise(k_noise, system.robots.L.shape[0], dtype) if feats.noise_draws else k_noise
        if feats.random_disturbance:
            d = disturbance_at(system.disturbance, t, k_dist)
    if d is None and feats.disturbance:
        dist = system.disturbance  # disturbance_at without its (zero) random part
        d = dist.constant + dist.amplitude * jnp.sin(2.0 * jnp.pi * dist.frequency * t + dist.phase)
    return noise, d


def _draw_steps(system: System, feats: Features, key: Array, step0: Array, t0: Array, m: int,
                dt: float, dtype):
    """The random inputs of m consecutive steps from step0 (at t0), drawn at once.

    The same keys (``fold_in(key, step)``) and the same functions as one step at a time,
    vectorised over the steps: a PRNG call per step costs several microseconds in the loop.
    Returns (noise, d) with leading axis m (None where the run has none).
    """
    steps = step0 + jnp.arange(m, dtype=step0.dtype)
    kk = jax.vmap(lambda s: jax.random.split(jax.random.fold_in(key, s)))(steps)
    k_noise, k_dist = kk[:, 0], kk[:, 1]
    noise = d = None
    if feats.noise:
        n = system.robots.L.shape[0]
        noise = jax.vmap(lambda k: _draw_noise(k, n, dtype))(k_noise) if feats.noise_draws else k_noise
    if feats.random_disturbance:
        ts = jax.lax.scan(lambda t, _: (t + dt, t), t0, None, length=m)[1]  # as the loop adds dt
        d = jax.vmap(lambda t, k: disturbance_at(system.disturbance, t, k))(ts, k_dist)
    return noise, d


def _chunk_records(n_rec: int, record_every: int, max_steps: int = 128) -> int:
    """Records per chunk of drawn-ahead steps: the largest divisor of n_rec within max_steps."""
    best = 1
    for c in range(1, n_rec + 1):
        if c * record_every > max_steps:
            break
        if n_rec % c == 0:
            best = c
    return best


def _draw_noise(k_noise: Array, n: int, dtype) -> _NoiseDraws:
    """The draws :func:`phalanx.model.sensing.measure` makes with this key."""
    return draw_noise(k_noise, n, dtype)


def _measure(system: System, plant: Array, noise) -> Measurement:
    if noise is None:
        return true_measurement(plant, system.robots.L)
    if isinstance(noise, _NoiseDraws):
        return measure_with_draws(plant, system.robots.L, system.sensing.noise_scale, noise)
    return measure(plant, system.robots.L, system.sensing, noise)


@_share_trig
def _command(system: System, feats: Features, t, plant, cstate, noise):
    """Measure and compute the command. Returns (u_cmd, u after the actuators, dcstate, aux)."""
    meas = _measure(system, plant, noise)
    f, fdot = system.formation.gradient_rate(meas.z, meas.zdot)
    u_cmd, dcs, aux = system.controller.step(t, cstate, meas, Signals(f, fdot))
    if not feats.actuators:
        u = u_cmd
    elif _ACTUATORS_TAKE_PLANT:
        u = apply_actuators(u_cmd, system.actuators, plant)
    else:
        u = apply_actuators(u_cmd, system.actuators)
    return u_cmd, u, dcs, aux


@_share_trig
def _plant_rate(system: System, feats: Features, t, plant, u, d):
    u_total = u if d is None else u + d
    ds = jax.vmap(unicycle_dynamics)(plant, u_total, system.robots.m, system.robots.J)
    if feats.failures:
        alive = ~failed_mask(system.failures, t)
        ds = jnp.where(alive[:, None], ds, 0.0)
    return ds


@_share_trig
def _closed_loop_field(system: System, feats: Features, t, y, noise, d):
    plant, cstate = y
    u_cmd, u, dcs, aux = _command(system, feats, t, plant, cstate, noise)
    ds = _plant_rate(system, feats, t, plant, u, d)
    if feats.failures:
        dcs = _mask_tree(dcs, ~failed_mask(system.failures, t))
    return (ds, dcs), (u_cmd, u, aux)


def _first_stage(system: System, feats: Features, cfg: SimConfig, c: _Carry, noise, d):
    """The evaluation at the start of a step: (what the step reuses, outputs (u_cmd, u, aux))."""
    if cfg.loop == "continuous":
        k1, out = _closed_loop_field(system, feats, c.t, (c.plant, c.cstate), noise, d)
        return k1, out
    if cfg.loop == "sampled":
        u_cmd, u, dcs, aux = _command(system, feats, c.t, c.plant, c.cstate, noise)
        return (u, dcs), (u_cmd, u, aux)
    raise ValueError(f"loop={cfg.loop!r}: use one of {LOOPS}")


def _finish_step(system: System, feats: Features, cfg: SimConfig, c: _Carry, noise, d, first):
    """Plant and controller state after one step of dt from c, given :func:`_first_stage`."""
    t = c.t
    dt = jnp.asarray(cfg.dt, c.plant.dtype)
    h = dt / cfg.substeps
    if cfg.loop == "continuous":
        def field(tt, y):
            return _closed_loop_field(system, feats, tt, y, noise, d)

        rest = _rk4_from_k1_looped if cfg.stages == "looped" else _rk4_from_k1
        y = rest(field, t, (c.plant, c.cstate), h, first)
        for i in range(1, cfg.substeps):
            y, _ = rk4_step(field, t + i * h, y, h)
        plant, cstate = y
    else:
        u, dcs = first
        if feats.failures:
            dcs = _mask_tree(dcs, ~failed_mask(system.failures, t))
        cstate = _tree_axpy(dt, dcs, c.cstate)

        def pfield(tt, p):
            return _plant_rate(system, feats, tt, p, u, d), None

        plant = c.plant
        for i in range(cfg.substeps):
            plant, _ = rk4_step(pfield, t + i * h, plant, h)
    if feats.failures:
        plant = _zero_failed_velocity(system, t + dt, plant)
    return plant, cstate


def _zero_failed_velocity(system: System, t, plant):
    failed = failed_mask(system.failures, t)
    vel = jnp.where(failed[:, None], 0.0, plant[:, 3:])
    return plant.at[:, 3:].set(vel)


def _check(plant, cstate, bound):
    """Per-robot (non-finite, out of bound) flags, each (N,)."""
    finite = jnp.all(jnp.isfinite(plant), axis=1)
    for leaf in jax.tree.leaves(cstate):
        finite = finite & jnp.all(jnp.isfinite(leaf.reshape(leaf.shape[0], -1)), axis=1)
    inside = jnp.all(jnp.abs(plant) < bound, axis=1)
    return ~finite, finite & ~inside


def _accept(cfg: SimConfig, c: _Carry, plant, cstate, lazy: bool = True) -> _Carry:
    """Advance the carry to the new state, or freeze it and mark the run if it diverged.

    lazy: find out which robot failed and why only when a test says something did (a
    branch); under vmap a branch computes both sides, so batches check eagerly.
    """
    t_next = c.t + cfg.dt

    def good(_):
        return c._replace(t=t_next, plant=plant, cstate=cstate, step=c.step + 1)

    def check(_):
        nonfinite, outside = _check(plant, cstate, cfg.bound)
        bad = nonfinite | outside
        newly = (c.status == STATUS_OK) & jnp.any(bad)
        status = jnp.where(
            newly, jnp.where(jnp.any(nonfinite), STATUS_NONFINITE, STATUS_BOUND), c.status
        )
        ok = status == STATUS_OK
        return _Carry(
            t=t_next,
            plant=jnp.where(ok, plant, c.plant),
            cstate=jax.tree.map(lambda a, b: jnp.where(ok, a, b), cstate, c.cstate),
            status=status,
            t_fail=jnp.where(newly, t_next, c.t_fail),
            robot_fail=jnp.where(newly, jnp.argmax(bad).astype(jnp.int32), c.robot_fail),
            step=c.step + 1,
        )

    if not lazy:
        return check(None)
    # the common case in one test (|x| < bound is False for NaN), the details only when needed
    fine = (c.status == STATUS_OK) & jnp.all(jnp.abs(plant) < cfg.bound)
    for leaf in jax.tree.leaves(cstate):
        fine = fine & jnp.all(jnp.isfinite(leaf))
    return jax.lax.cond(fine, good, check, None)


def _full_step(system: System, feats: Features, cfg: SimConfig, key: Array, c: _Carry,
               inputs=None, lazy: bool = True) -> _Carry:
    noise, d = _step_inputs(system, feats, key, c.step, c.t, c.plant.dtype, inputs)
    first, _ = _first_stage(system, feats, cfg, c, noise, d)
    return _accept(cfg, c, *_finish_step(system, feats, cfg, c, noise, d, first), lazy=lazy)


def initial_carry(system: System, plant0: Array, failures: bool = True) -> _Carry:
    """The loop's state at t = 0; failures=False: no robot can have failed at t = 0 (the
    run's features say so), which leaves out the test."""
    if failures:
        plant0 = _zero_failed_velocity(system, jnp.zeros((), plant0.dtype), plant0)
    meas = true_measurement(plant0, system.robots.L)
    f, fdot = system.formation.gradient_rate(meas.z, meas.zdot)
    cstate = system.controller.init(meas, Signals(f, fdot))
    return _Carry(
        t=jnp.zeros((), plant0.dtype), plant=plant0, cstate=cstate,
        status=jnp.asarray(STATUS_OK, jnp.int32), t_fail=jnp.asarray(jnp.inf, plant0.dtype),
        robot_fail=jnp.asarray(-1, jnp.int32), step=jnp.asarray(0, jnp.int32),
    )


def _true_potential(system: System, plant):
    return system.formation.potential(true_measurement(plant, system.robots.L).z)


# the same with sin/cos as vectorisable polynomials (float64 on CPU, see _trig): libm's
# sin/cos of every recorded heading would be most of the time spent on the records
_true_potential_fast = _share_trig(_true_potential)


# records per chunk of the potential on lanes, and the largest swarm evaluated that way
# (beyond it a record's own pair arrays are long enough to vectorise)
_POTENTIAL_LANES = 512
_POTENTIAL_LANES_MAX_N = 64


def _record_potentials(system: System, plants: Array) -> Array:
    """F of every recorded state (R, N, 5) -> (R,), vectorised over chunks of records.

    On CPU, for small swarms, the records are put on the minor axis of every array
    (:mod:`phalanx.sim._fast.lanes`), so that XLA vectorises across records; otherwise vmap over
    chunks of records. A chunk's arrays stay small: in cache, and below the size from
    which XLA:CPU splits a kernel over threads (the hand-off costs more than these
    kernels). The chunks are a loop; the last one is shifted back to end at R (its first
    records are evaluated twice, with the same values). Under vmap (batches): all records
    of all members at once, as one vmap (in bounded chunks for large swarms).
    """
    R, n = plants.shape[0], plants.shape[1]
    if _under_vmap(plants):
        # a batch (vmap or the lanes path's members): the records of all members at once;
        # with the robots on the minor axis libm's sin/cos beat the polynomial here
        batch = int(max(1, min(R, (1 << 22) // max(1, n * n))))
        if batch >= R:
            return jax.vmap(lambda p: _true_potential(system, p))(plants)
        return jax.lax.map(lambda p: _true_potential(system, p), plants, batch_size=batch)
    if (n <= _POTENTIAL_LANES_MAX_N and jax.default_backend() == "cpu"
            and os.environ.get("PHALANX_LANES", "1") != "0"):
        try:
            return _record_potentials_lanes(system, plants)
        except lanes.NotLaneable:  # a user potential with a primitive lanes have no rule for
            pass
    batch = int(max(1, min(R, (1 << 15) // max(1, n * max(n, 8)))))
    one = jax.vmap(lambda p: _true_potential_fast(system, p))
    return _chunked(one, plants, batch, plants.dtype)


def _chunked(fn, xs: Array, batch: int, dtype) -> Array:
    """fn over xs (R, ...) -> (R,), in a loop over chunks of ``batch`` along the first axis."""
    R = xs.shape[0]
    if batch >= R:
        return fn(xs)

    def chunk(i, out):
        start = jnp.minimum(i * batch, R - batch)
        part = jax.lax.dynamic_slice_in_dim(xs, start, batch, 0)
        return jax.lax.dynamic_update_slice_in_dim(out, fn(part), start, 0)

    return jax.lax.fori_loop(0, -(-R // batch), chunk, jnp.zeros((R,), dtype))


def _record_potentials_lanes(system: System, plants: Array) -> Array:
    R = plants.shape[0]
    b = min(R, _POTENTIAL_LANES)
    leaves, tree = jax.tree.flatten(system)
    member = (leaves, jax.ShapeDtypeStruct(plants.shape[1:], plants.dtype))
    token = lanes.TRACING.set(True)
    try:
        fn = lanes.lane_function(
            lambda lv, p: _true_potential_fast(jax.tree.unflatten(tree, lv), p), member,
            ([False] * len(leaves), True), b)
    finally:
        lanes.TRACING.reset(token)
    return _chunked(lambda part: fn((leaves, jnp.moveaxis(part, 0, -1))), plants, b,
                    plants.dtype)


# --- The run ---------------------------------------------------------------------


def simulate(
    system: System, plant0: Array, key: Array, cfg: SimConfig, features: Features | None = None
) -> Trajectory:
    """Run the closed loop from plant states ``plant0`` (N, 5). Pure; jit with cfg static.

    features: what the loop includes (:class:`Features`); None: what
    :func:`system_features` finds, which is everything when ``system`` is traced.
    See :func:`simulate_jit` for the compiled version and :func:`simulate_batch` for a batch.
    """
    feats = system_features(system) if features is None else features
    if cfg.loop not in LOOPS:
        raise ValueError(f"loop={cfg.loop!r}: use one of {LOOPS}")
    if cfg.stages not in STAGES:
        raise ValueError(f"stages={cfg.stages!r}: use one of {STAGES}")
    batched = _under_vmap(plant0)
    token = _TRACING_BATCH.set(batched)
    try:
        return _simulate(system, plant0, key, cfg, feats, lazy=not batched)
    finally:
        _TRACING_BATCH.reset(token)


def _record_loop(cfg: SimConfig, state, bufs, step_recorded, step, draw=None,
                 final: bool = False):
    """The time loop of a run: n_records times, record the state into ``bufs`` (leading
    axis R, written in place at the record's index), then advance record_every steps.

    step_recorded(state, drawn) -> (state, record); step(state, drawn) -> state; drawn is a
    step's random inputs or None. draw(state, step0, m): the random inputs of the m steps
    from step index step0 (leading axis m), drawn ahead a chunk of records at a time
    (bounded memory); None when the run has none. Returns (state, bufs).

    final: also record the final state, at index n_records, as the loop's last trip (its
    step is computed and dropped); only without draw. On CPU this keeps the work after the
    loop small: each operation outside the loop is a kernel launch of its own.
    """
    re, n_rec = cfg.record_every, cfg.n_records
    unroll = max(1, cfg.unroll)

    def record(carry, i, drawn=None, last=None):
        st, bufs = carry

        def at(j):
            return None if drawn is None else jax.tree.map(lambda a: a[j], drawn)

        st_n, rec = step_recorded(st, at(0))
        bufs = jax.tree.map(lambda b, r: jax.lax.dynamic_update_index_in_dim(b, r, i, 0), bufs, rec)
        if re > 1:
            def rest(s):
                return jax.lax.fori_loop(1, re, lambda j, x: step(x, at(j)), s)

            st_n = rest(st_n) if last is None else jax.lax.cond(last, lambda s: s, rest, st_n)
        if last is not None:
            st_n = jax.tree.map(lambda old, new: jnp.where(last, old, new), st, st_n)
        return st_n, bufs

    if draw is None:
        # the index is the loop's counter (no array of indices to build and read)
        if final:
            return jax.lax.fori_loop(0, n_rec + 1, lambda i, c: record(c, i, last=i == n_rec),
                                     (state, bufs), unroll=unroll)
        return jax.lax.fori_loop(0, n_rec, lambda i, c: record(c, i), (state, bufs),
                                 unroll=unroll)
    per = _chunk_records(n_rec, re)

    def chunk(carry, ci):
        drawn = draw(carry[0], ci * (per * re), per * re)
        drawn = jax.tree.map(lambda a: a.reshape((per, re) + a.shape[1:]), drawn)
        idx = ci * per + jnp.arange(per, dtype=jnp.int32)
        return jax.lax.scan(lambda c, x: (record(c, x[0], x[1]), None), carry,
                            (idx, drawn), unroll=unroll)[0], None

    return jax.lax.scan(chunk, (state, bufs), jnp.arange(n_rec // per, dtype=jnp.int32))[0]


def _simulate(system: System, plant0: Array, key: Array, cfg: SimConfig, feats: Features,
              lazy: bool) -> Trajectory:
    dtype = plant0.dtype
    carry = initial_carry(system, plant0, feats.failures)
    n_rec = cfg.n_records
    R = n_rec + 1

    def outputs(c: _Carry, drawn=None):
        """Inputs held over the step from c, its first stage, and the record of c."""
        noise, d = _step_inputs(system, feats, key, c.step, c.t, dtype, drawn)
        first, (u_cmd, u, aux) = _first_stage(system, feats, cfg, c, noise, d)
        # u is u_cmd without an actuator model: not recorded
        rec = (c.t, c.plant, u_cmd, aux) + ((u,) if feats.actuators else ()) + (
            (d,) if feats.disturbance else ())
        return (noise, d, first), rec

    # preallocated record buffers (R, ...), written in place
    rec_shapes = jax.eval_shape(lambda c: outputs(c)[1], carry)
    bufs = jax.tree.map(lambda s: jnp.zeros((R,) + s.shape, s.dtype), rec_shapes)

    def step_recorded(c: _Carry, drawn):
        (noise, d, first), rec = outputs(c, drawn)
        return _accept(cfg, c, *_finish_step(system, feats, cfg, c, noise, d, first),
                       lazy=lazy), rec

    def step(c: _Carry, drawn):
        return _full_step(system, feats, cfg, key, c, drawn, lazy)

    def draw(c: _Carry, step0, m):
        return _draw_steps(system, feats, key, c.step, c.t, m, cfg.dt, dtype)

    random = feats.noise or feats.random_disturbance
    carry, bufs = _record_loop(cfg, carry, bufs, step_recorded, step, draw if random else None,
                               final=not random)
    if random:  # the final state's record
        _, rec = outputs(carry)
        bufs = jax.tree.map(lambda b, r: b.at[n_rec].set(r), bufs, rec)
    # t: the loop's own sums t + dt, step by step, as recorded
    t, plant, u_cmd, aux = bufs[:4]
    rest = list(bufs[4:])
    u = rest.pop(0) if feats.actuators else u_cmd
    d = rest.pop(0) if feats.disturbance else jnp.zeros(u.shape, u.dtype)
    pot = _record_potentials(system, plant)
    n_valid = jnp.sum(t < carry.t_fail, dtype=jnp.int32)
    return Trajectory(
        t=t, plant=plant, u_cmd=u_cmd, u=u, d=d, potential=pot, aux=aux, cstate=carry.cstate,
        status=carry.status, t_fail=carry.t_fail, robot_fail=carry.robot_fail, n_valid=n_valid,
    )


def _under_vmap(x) -> bool:
    try:
        from jax._src.interpreters import batching
    except ImportError:  # pragma: no cover - private module moved: assume not batched
        return False
    return isinstance(x, batching.BatchTracer)


def _batched(system: System, plant0: Array, keys: Array, cfg: SimConfig, features: Features):
    return jax.vmap(lambda s, p, k: simulate(s, p, k, cfg, features))(system, plant0, keys)


class _Specialized:
    """A compiled simulator that specialises on :func:`system_features` of its arguments.

    Calling it inspects the (concrete) System and compiles once per feature set;
    ``.lower(...)`` compiles the general loop unless ``features=`` is given, so that an
    executable compiled ahead of time is valid for any System of the same shapes.
    """

    def __init__(self, fn, doc: str, batched: bool = False):
        static = ("cfg", "features") + (() if batched else ("trim",))
        self._jit = jax.jit(fn, static_argnames=static)
        self._batched = batched
        self._not_laneable: set = set()
        self.__doc__ = doc
        self.__name__ = fn.__name__

    def __call__(self, system, plant0, keys, cfg: SimConfig, features: Features | None = None):
        if features is None:
            features = system_features(system)
        if (self._batched and _lanes_supported(features)
                and np.shape(plant0)[0] >= LANES_MIN_BATCH):
            out = self._lanes(system, plant0, keys, cfg, features)
            if out is not None:
                return out
        if self._batched:
            system, plant0, keys = _split_over_devices((system, plant0, keys))
            return self._jit(system, plant0, keys, cfg=cfg, features=features)
        return _untrim(self._jit(system, plant0, keys, cfg=cfg, features=features, trim=True))

    def _lanes(self, system, plant0, keys, cfg, features):
        """The batch on lanes (:mod:`phalanx.sim._fast.lanes`), or None where that path cannot run it."""
        flags = _lane_flags(system)
        if flags is None:
            return None
        leaves, tree = jax.tree.flatten(system)
        key = (tree, tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves),
               np.shape(plant0), cfg, features, flags)
        if key in self._not_laneable:
            return None
        shared = jax.tree.unflatten(
            tree, [x if f else np.asarray(x)[0] for x, f in zip(leaves, flags)])
        try:
            return _lanes_call(shared, plant0, keys, cfg, features, flags)
        except lanes.NotLaneable:
            self._not_laneable.add(key)
            return None

    def lower(self, system, plant0, keys, cfg: SimConfig, features: Features | None = None):
        return self._jit.lower(system, plant0, keys, cfg=cfg, features=features or ALL_FEATURES)


def _split_over_devices(tree):
    """Place a batch (leading axis B on every leaf) across the CPU devices, B / n each.

    With one device (the default; see :func:`configure_xla_cpu` for more) or a batch that
    does not divide evenly, or traced inputs, the tree is returned as it is.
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


def _single(system: System, plant0: Array, key: Array, cfg: SimConfig, features: Features,
            trim: bool = False):
    tr = simulate(system, plant0, key, cfg, features)
    if trim:
        # u = u_cmd without actuators and d = 0 without disturbances: returning them from
        # the executable would copy u_cmd and fill zeros (0.1 ms, 3 % of a run of
        # Example I); _untrim puts them back outside
        tr = tr._replace(u=tr.u if features.actuators else None,
                         d=tr.d if features.disturbance else None)
    return tr


_ZEROS: dict = {}


def _untrim(tr: Trajectory) -> Trajectory:
    """The Trajectory of a trimmed run: u is u_cmd (the same array), d is zeros (shared by
    runs of the same shape: arrays are immutable)."""
    if tr.u is None:
        tr = tr._replace(u=tr.u_cmd)
    if tr.d is None:
        like = tr.u_cmd
        key = (like.shape, str(like.dtype), getattr(like, "sharding", None))
        z = _ZEROS.get(key)
        if z is None or z.is_deleted():
            if len(_ZEROS) > 16:
                _ZEROS.clear()
            # from the host: jnp.zeros_like would compile a kernel (20 ms the first time)
            z = _ZEROS[key] = jax.device_put(np.zeros(like.shape, like.dtype), like.sharding)
        tr = tr._replace(d=z)
    return tr


simulate_jit = _Specialized(
    _single,
    """Compiled :func:`simulate`: ``simulate_jit(system, plant0, key, cfg, features=None)``.

    One compilation per shape, config and :class:`Features` (found from ``system`` when
    not given).""",
)

simulate_batch = _Specialized(
    _batched,
    """A batch of runs in one compiled call: every leaf of ``system``, ``plant0`` (B, N, 5)
    and ``keys`` (B, ...) carries a leading batch axis B. Each member has its own status.
    ``simulate_batch(system, plant0, keys, cfg, features=None)``; the features are those any
    member needs. With several CPU devices (``configure_xla_cpu(devices=2)`` before JAX
    starts) the batch is split over them, one part per core.""",
    batched=True,
)


# --- Batches on lanes (members on the minor axis, see phalanx.sim._fast.lanes) ------------------


def _lane_flags(system: System) -> tuple[bool, ...] | None:
    """Per leaf of a batched System: does it differ between members? None if traced."""
    flags = []
    for leaf in jax.tree.leaves(system):
        if isinstance(leaf, jax.core.Tracer):
            return None
        a = np.asarray(leaf)
        flags.append(bool(a.ndim == 0 or not np.array_equal(a, a[:1].repeat(a.shape[0], 0),
                                                             equal_nan=True)))
    return tuple(flags)


# below this many members a batch runs with vmap: lanes are slower for tiny batches
# (bench: Example I at B = 1 and 4, 0.8x; at 16, 2.2x)
LANES_MIN_BATCH = 8


def _lanes_supported(features: Features) -> bool:
    """Lanes run batches whose random inputs can be drawn ahead (noise with the known
    Sensing, random disturbances) or that have none; on CPU."""
    return (
        (not features.noise or features.noise_draws)
        and os.environ.get("PHALANX_LANES", "1") != "0" and jax.default_backend() == "cpu"
    )


def _simulate_lanes(system: System, plant0: Array, keys: Array, cfg: SimConfig,
                    features: Features, flags: tuple[bool, ...]) -> Trajectory:
    """:func:`simulate` of a batch with the members on the minor axis of every array.

    system: leaves flagged in ``flags`` carry a leading batch axis B, the others are one
    member's (shared by all). plant0: (B, N, 5); keys: (B, ...) one PRNG key per member.
    Same result as vmap of simulate (eager divergence checks), to round-off: the random
    inputs are the same draws (the same keys and functions, drawn ahead a chunk of steps
    at a time as :func:`_simulate` does).
    """
    leaves, tree = jax.tree.flatten(system)
    return simulate_lanes_flat(leaves, tree, plant0, keys, cfg, features, flags)


def simulate_lanes_flat(leaves, tree, plant0: Array, keys: Array, cfg: SimConfig,
                        features: Features, flags: tuple[bool, ...]) -> Trajectory:
    """:func:`_simulate_lanes` with the System given as its flat leaves and structure.

    The System is only rebuilt with one member's leaves (some pytrees check their leaves'
    shapes when built), as :mod:`phalanx.studies.batch` needs.
    """
    feats = features
    B = plant0.shape[0]
    dtype = plant0.dtype
    random = feats.noise or feats.random_disturbance
    leaf_axes = [0 if f else None for f in flags]
    member = [jax.ShapeDtypeStruct(x.shape[1:] if f else x.shape, x.dtype)
              for x, f in zip(leaves, flags)]
    lane_leaves = [jnp.moveaxis(x, 0, -1) if f and x.ndim else x for x, f in zip(leaves, flags)]

    def per_member(fn, *rest_axes):
        """vmap of fn(system, *rest) over the members, the System rebuilt inside."""
        return jax.vmap(lambda lv, *r: fn(jax.tree.unflatten(tree, lv), *r),
                        in_axes=(leaf_axes,) + rest_axes)

    c0 = per_member(initial_carry, 0)(leaves, plant0)

    def to_lanes(x):
        return jnp.moveaxis(x, 0, -1)

    def from_lanes(x):
        return jnp.moveaxis(x, -1, 0)

    cs0 = jax.tree.map(to_lanes, c0.cstate)
    member_cs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), c0.cstate)
    member_plant = jax.ShapeDtypeStruct(plant0.shape[1:], dtype)
    t_aval = jax.ShapeDtypeStruct((), dtype)

    def draw(step0, t0, m):
        """The random inputs of m steps from step0 for every member: leaves (m, ..., B)."""
        d = per_member(lambda sm, k: _draw_steps(sm, feats, k, step0, t0, m, cfg.dt, dtype),
                       0)(leaves, keys)
        return jax.tree.map(lambda x: jnp.moveaxis(x, 0, -1), d)

    member_drawn = None
    if random:
        shapes = jax.eval_shape(lambda: draw(jnp.zeros((), jnp.int32), jnp.zeros((), dtype), 1))
        member_drawn = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:-1], x.dtype), shapes)

    def member_step(s_leaves, t, plant, cstate, drawn):
        s = jax.tree.unflatten(tree, s_leaves)
        c = _Carry(t=t, plant=plant, cstate=cstate, status=None, t_fail=None, robot_fail=None,
                   step=jnp.zeros((), jnp.int32))
        noise, d = _step_inputs(s, feats, None, c.step, t, dtype, drawn)
        first, (u_cmd, u, aux) = _first_stage(s, feats, cfg, c, noise, d)
        plant_n, cstate_n = _finish_step(s, feats, cfg, c, noise, d, first)
        rec = (plant, u_cmd, aux) + ((u,) if feats.actuators else ()) + (
            (d,) if feats.disturbance else ())
        return rec, plant_n, cstate_n

    token = lanes.TRACING.set(True)
    try:
        step_fn = lanes.lane_function(
            member_step, (member, t_aval, member_plant, member_cs, member_drawn),
            (list(flags), False, True, jax.tree.map(lambda _: True, member_cs),
             jax.tree.map(lambda _: True, member_drawn)), B,
        )
    finally:
        lanes.TRACING.reset(token)

    def advance(state, drawn=None):
        t, plant, cstate, status, t_fail, robot_fail = state
        rec, pn, cn = step_fn((lane_leaves, t, plant, cstate, drawn))
        t_next = t + cfg.dt

        def good(_):
            return (t_next, pn, cn, status, t_fail, robot_fail)

        def check(_):
            nonfinite = ~jnp.all(jnp.isfinite(pn), axis=1)
            for leaf in jax.tree.leaves(cn):
                nonfinite = nonfinite | ~jnp.all(
                    jnp.isfinite(leaf.reshape(leaf.shape[0], -1, B)), axis=1)
            outside = ~nonfinite & ~jnp.all(jnp.abs(pn) < cfg.bound, axis=1)
            bad = nonfinite | outside
            newly = (status == STATUS_OK) & jnp.any(bad, axis=0)
            st = jnp.where(newly, jnp.where(jnp.any(nonfinite, axis=0), STATUS_NONFINITE,
                                            STATUS_BOUND), status).astype(jnp.int32)
            ok = st == STATUS_OK
            return (
                t_next, jnp.where(ok, pn, plant),
                jax.tree.map(lambda a, b: jnp.where(ok, a, b), cn, cstate), st,
                jnp.where(newly, t_next, t_fail),
                jnp.where(newly, jnp.argmax(bad, axis=0).astype(jnp.int32), robot_fail),
            )

        fine = jnp.all(status == STATUS_OK) & jnp.all(jnp.abs(pn) < cfg.bound)
        for leaf in jax.tree.leaves(cn):
            fine = fine & jnp.all(jnp.isfinite(leaf))
        return jax.lax.cond(fine, good, check, None), rec

    state = (c0.t[0], to_lanes(c0.plant), cs0, c0.status, c0.t_fail, c0.robot_fail)
    one = None if not random else jax.tree.map(lambda x: x[0], draw(
        jnp.zeros((), jnp.int32), c0.t[0], 1))
    rec_shape = jax.eval_shape(lambda st, dr: advance(st, dr)[1], state, one)
    R = cfg.n_records + 1
    bufs = jax.tree.map(lambda s: jnp.zeros((R,) + s.shape, s.dtype), rec_shape)
    re = cfg.record_every

    state, bufs = _record_loop(
        cfg, state, bufs, advance, lambda st, dr: advance(st, dr)[0],
        (lambda st, step0, m: draw(step0, st[0], m)) if random else None)
    last = None
    if random:
        last = jax.tree.map(lambda x: x[0], draw(jnp.asarray(cfg.n_steps, jnp.int32), state[0], 1))
    _, rec = advance(state, last)
    bufs = jax.tree.map(lambda b, r: b.at[cfg.n_records].set(r), bufs, rec)
    bufs = jax.tree.map(from_lanes, bufs)  # (B, R, ...)
    plant, u_cmd, aux = bufs[:3]
    rest = list(bufs[3:])
    u = rest.pop(0) if feats.actuators else u_cmd
    d = rest.pop(0) if feats.disturbance else jnp.zeros(u.shape, u.dtype)
    t0 = c0.t[0]
    t_steps = jax.lax.scan(lambda tt, _: (tt + cfg.dt, tt), t0, None, length=cfg.n_steps + 1)[1]
    t = t_steps[::re]
    pot = per_member(_record_potentials, 0)(leaves, plant)
    _, _, cstate, status, t_fail, robot_fail = state
    n_valid = jnp.sum(t[None, :] < t_fail[:, None], axis=1).astype(jnp.int32)
    return Trajectory(
        t=jnp.broadcast_to(t, (B,) + t.shape), plant=plant, u_cmd=u_cmd, u=u, d=d,
        potential=pot, aux=aux, cstate=jax.tree.map(from_lanes, cstate), status=status,
        t_fail=t_fail, robot_fail=robot_fail, n_valid=n_valid,
    )


_lanes_jit = jax.jit(_simulate_lanes, static_argnames=("cfg", "features", "flags"))


def _lanes_call(system: System, plant0, keys, cfg: SimConfig, features: Features, flags):
    """:func:`_simulate_lanes` compiled, the batch split over the CPU devices when there are
    several (each device runs its share of the members on its own lanes)."""
    devices = jax.devices()
    B = int(np.shape(plant0)[0])
    if len(devices) < 2 or B % len(devices):
        return _lanes_jit(system, plant0, keys, cfg=cfg, features=features, flags=flags)
    return _lanes_sharded(cfg, features, flags, len(devices))(system, plant0, keys)


@functools.lru_cache(maxsize=64)
def _lanes_sharded(cfg: SimConfig, features: Features, flags, n_devices: int):
    """The lanes simulator with the batch split over the first n CPU devices (shard_map)."""
    from jax.sharding import Mesh, PartitionSpec

    mesh = Mesh(np.array(jax.devices()[:n_devices]), ("batch",))

    def run(system, plant0, keys):
        tree = jax.tree.structure(system)
        spec = jax.tree.unflatten(tree, [PartitionSpec("batch") if f else PartitionSpec()
                                         for f in flags])
        inner = jax.shard_map(
            lambda s, p, k: _simulate_lanes(s, p, k, cfg, features, flags), mesh=mesh,
            in_specs=(spec, PartitionSpec("batch"), PartitionSpec("batch")),
            out_specs=PartitionSpec("batch"), check_vma=False,
        )
        return inner(system, plant0, keys)

    return jax.jit(run)
