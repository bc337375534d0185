"""A functional JAX environment of a scenario: ``reset`` and ``step``, pure, jit- and vmap-able.

::

    env = phalanx.env.make("examples/robots/turtlebot3_burger.toml", action="velocity")
    params = env.default_params
    obs, state = env.reset(key, params)                                # obs (N, D)
    obs, state, rewards, dones, info = env.step(key, state, actions, params)  # actions (N, 2)

The plant is the scenario's, stepped by the ``sampled`` loop of :mod:`phalanx.sim`
(:mod:`phalanx.sim.held`): every control period ``dt`` the actions give a command that is
held over the period while the plant is integrated with the scenario's RK4 ``substeps``,
its actuators (limits, dead-zones, wheel torques and the motors' envelope), noise,
disturbances, failures and divergence bound. A scenario whose ``simulation.loop`` is
``continuous`` runs in this sampled form at its ``dt`` (a policy acts once per period).

**Random inputs.** As in :mod:`phalanx.sim`, the random inputs of step k are drawn from
``fold_in(key, k)``: the disturbance held over step k from the key given to that ``step``,
the noise of the measurement behind the observation of state k from the key of the call
that made it (``reset`` for k = 0). Passing one key to ``reset`` and every ``step``
draws what ``phalanx.run`` of the scenario with that key draws.

**Actions** (N, 2) per robot, clipped to the bounds ``params.action_low``,
``params.action_high`` (:attr:`FormationEnv.action_bounds`):

- ``force``: (F [N], tau [N m]), the command before the actuators; bounds: the actuators'
  limits (plus their dead-zones), with wheels the largest (F, tau) the wheel torques reach
  (2 tau_s / R, tau_s W / R); inf where the scenario has none.
- ``velocity``: (v [m/s], omega [rad/s]) set-points of the robot's low-level loop, the PI
  velocity loop of the kinematic baseline (:mod:`phalanx.controllers.kinematic`: the
  scenario's controller when it is ``kinematic``, else that loop with its default gains
  and each robot's preset limits); bounds: max speed and turn rate.
- ``wheels``: (w_R, w_L) [rad/s] wheel-speed set-points, mapped to
  v = R (w_R + w_L) / 2, omega = R (w_R - w_L) / W and through the same loop; bounds:
  the preset's wheel speed limit.

**Observations** (N, D), one row per robot from what it measures (noisy as the scenario
says), D = 12 + 4 K for K neighbours (:meth:`FormationEnv.observation_layout`):

====================  =====  =============================================================
columns               size   what
====================  =====  =============================================================
0:2                   2      own look-ahead point z_i [m], eq. (10)
2:4                   2      its velocity z'_i [m/s]
4:6                   2      heading as (cos theta_i, sin theta_i)
6:8                   2      forward speed v_i [m/s], turn rate omega_i [rad/s]
8:10                  2      own formation gradient f_i, eq. (5) (with obstacle terms)
10:12                 2      its rate f'_i, eq. (26)
12 + 4k : 16 + 4k     4      neighbour k: z_j - z_i [m], z'_j - z'_i [m/s]
====================  =====  =============================================================

Neighbours are all the other robots in robot order (``neighbors=None``) or the K nearest
by measured distance, nearest first. Positions are in the world frame.

**Rewards** (N,), per control period:

    r_i = -dt (w_formation e + w_collision c_i + w_effort (F_i^2 + tau_i^2))

with e the RMS shape error [m] of the true look-ahead points over the formation's pairs
(the run metrics' ``shape_error``), c_i the depth [m] by which robot i's body overlaps
other bodies, obstacles and walls (summed), (F_i, tau_i) the input applied over the period.

**Episode end.** ``dones`` (N,) is the same for all robots: settled (e at most the settling
threshold and every |z'_i| at most ``settle_speed``) or diverged (the loop's non-finite or
out-of-bound stop; the state is frozen) end it as terminated; reaching ``max_steps`` ends
it as truncated (``info["terminated"]``, ``info["truncated"]``).

``params`` (:class:`EnvParams`) is a pytree; what the loop compiles (which features:
noise, disturbances, failures, actuators) is fixed by the scenario when the environment is
made.
"""

from __future__ import annotations

import contextvars
import dataclasses
import functools
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from phalanx.arrays import const
from phalanx.controllers.base import Signals, innermost
from phalanx.env.options import EnvError, EnvOptions, env_options
from phalanx.env.packed import SEQUENTIAL_BYTES, Packer
from phalanx.model.events import failed_mask
from phalanx.model.safety import nearest, pad_polygons, polygon_nearest
from phalanx.model.sensing import Measurement, true_measurement
from phalanx.sim import held
from phalanx.sim._fast.rewrite import rewritten
from phalanx.sim.field import formation_terms, mask_failed, zero_failed_velocity
from phalanx.sim.loop import accept, system_features
from phalanx.sim.types import STATUS_OK, Carry, SimConfig, System

OWN = 12  # columns of the own part of an observation
PER_NEIGHBOR = 4
ACTION_NAMES = {"force": ("F [N]", "tau [N m]"), "velocity": ("v [m/s]", "omega [rad/s]"),
                "wheels": ("w_R [rad/s]", "w_L [rad/s]")}
# True while a BatchStep traces its member step for lanes: the step's mode is then "lanes"
_LANES = contextvars.ContextVar("phalanx_env_lanes", default=False)
_START = 0x7FFFFFFF  # fold_in tag of the start-pose draw (steps count from 0 upwards)
_RESET = 0x7FFFFFFE  # fold_in tag of an automatic reset's key


class Weights(NamedTuple):
    """Reward weights, () each: formation [1/m], collision [1/m], effort."""

    formation: Array
    collision: Array
    effort: Array


class EnvParams(NamedTuple):
    """What an environment's functions read (a pytree; vmap over it to vary it in a batch).

    system: the scenario's :class:`~phalanx.sim.types.System`; plant0: (N, 5) start states;
    start_jitter: (3,) half-widths of the start draw (x [m], y [m], theta [rad]);
    weights: :class:`Weights`; settle_error: () [m]; settle_speed: () [m/s]; max_steps: ()
    int32; action_low, action_high: (N, 2); loop: the low-level velocity loop (a
    :class:`~phalanx.controllers.kinematic.KinematicLookahead`) or None for ``force``
    actions; wheel_radius, track: (N,) [m] (0 without wheels); radius: (N,) body radii [m];
    circles: (K, 3) disc obstacles; polygons: (P, M, 2) convex obstacles; arena: (4,)
    (xmin, xmax, ymin, ymax) [m] (infinite without one); pair_i, pair_j: (Q,) int32 and
    pair_target: (Q,) distances or (Q, 2) displacements [m], the shape error's pairs.
    """

    system: System
    plant0: Array
    start_jitter: Array
    weights: Weights
    settle_error: Array
    settle_speed: Array
    max_steps: Array
    action_low: Array
    action_high: Array
    loop: Any
    wheel_radius: Array
    track: Array
    radius: Array
    circles: Array
    polygons: Array
    arena: Array
    pair_i: Array
    pair_j: Array
    pair_target: Array


class EnvState(NamedTuple):
    """The environment's state (a pytree).

    carry: the loop's :class:`~phalanx.sim.types.Carry` (t, plant (N, 5), status, step, the
    reset key; its ``cstate`` the low-level loop's (N, 2) integrals, zeros for ``force``);
    meas: what the robots measure now (:class:`~phalanx.model.sensing.Measurement`, noisy
    as the scenario says); signals: f, f' (N, 2) each from meas; u: (N, 2) the input
    applied over the last period [N, N m].
    """

    carry: Carry
    meas: Measurement
    signals: Signals
    u: Array


def _wheel_geometry(scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R, W, max wheel speed) (N,) of each robot's preset (0, 0, inf where it has none)."""
    presets = scenario.robots.presets()
    R = np.array([p.wheel_radius or 0.0 for p in presets], float)
    W = np.array([p.track or 0.0 for p in presets], float)
    wmax = np.array([p.max_wheel_speed or np.inf for p in presets], float)
    return R, W, wmax


def _velocity_loop(built, R, W, wmax):
    """The robot's low-level velocity loop: the scenario's kinematic controller, or the
    kinematic baseline's loop with its default gains and each preset's limits."""
    from phalanx.config.controllers import parse_controller

    s = built.scenario
    own = innermost(built.system.controller)
    if hasattr(own, "commands") and hasattr(own, "k_f"):
        return own
    m, J, L = s.robots.parameters()
    n = s.robots.count
    dtype = built.plant0.dtype
    kin = parse_controller({"kind": "kinematic"}).build(m_true=m, J_true=J, L=L, n=n,
                                                         dtype=dtype)
    presets = s.robots.presets()

    def per_robot(name):
        return const(np.array([getattr(p, name) or np.inf for p in presets], float), dtype)

    return dataclasses.replace(kin, max_speed=per_robot("max_speed"),
                               max_turn_rate=per_robot("max_turn_rate"),
                               max_wheel_speed=const(wmax, dtype), wheel_radius=const(R, dtype),
                               track=const(W, dtype))


def _force_bounds(built) -> np.ndarray:
    """(N, 2) largest |F|, |tau| the actuators pass (inf: no limit)."""
    a = jax.tree.map(np.asarray, built.system.actuators)
    F = np.where(np.isfinite(a.force_limit), a.force_limit + a.force_deadzone, np.inf)
    tau = np.where(np.isfinite(a.torque_limit), a.torque_limit + a.torque_deadzone, np.inf)
    wheels = (a.wheel_radius > 0) & np.isfinite(a.wheel_torque_limit)
    R = np.where(wheels, a.wheel_radius, 1.0)
    ts = np.where(wheels, a.wheel_torque_limit, 0.0)
    F = np.where(wheels, np.minimum(F, 2.0 * ts / R), F)
    tau = np.where(wheels, np.minimum(tau, ts * a.track / R), tau)
    return np.stack([F, tau], 1)


class FormationEnv:
    """The environment of one scenario; see the module docstring.

    Made by :func:`make`. ``reset`` and ``step`` are pure functions of their arguments
    (the object holds only static settings): ``jax.jit(env.step)``,
    ``jax.vmap(env.step, in_axes=(0, 0, 0, None))``.

    Attributes: n (robots), obs_dim (D), action ("force", "velocity" or "wheels"),
    neighbors (K), dt [s], cfg (the loop's SimConfig), built (the built scenario),
    options (:class:`~phalanx.env.options.EnvOptions`), default_params.
    """

    def __init__(self, built, options: EnvOptions):
        s = built.scenario
        n = s.robots.count
        self.built, self.options, self.n = built, options, n
        self.action = options.action
        k = n - 1 if options.neighbors is None else options.neighbors
        if k > n - 1:
            raise EnvError(f"neighbors = {k}, but the scenario has {n} robots: use 1 ... {n - 1}"
                           " or None (all others)")
        self.neighbors = k
        self._nearest = options.neighbors is not None and k < n - 1
        self.obs_dim = OWN + PER_NEIGHBOR * k
        self.dtype = built.plant0.dtype
        cfg = built.cfg
        self.cfg = SimConfig(dt=cfg.dt, n_records=1, substeps=cfg.substeps, loop="sampled",
                             bound=cfg.bound, stages=options.stages,
                             features=system_features(built.system),
                             cpu_rewrites=cfg.cpu_rewrites, fast_trig=cfg.fast_trig)
        self.dt = float(cfg.dt)
        self.default_params = self._params(built, options)

    # --- set-up ------------------------------------------------------------------------

    def _params(self, built, o: EnvOptions) -> EnvParams:
        from phalanx.analysis.metrics import target_lengths

        s, n, dt = built.scenario, self.n, self.dtype
        R, W, wmax = _wheel_geometry(s)
        loop = None
        if self.action == "force":
            bounds = _force_bounds(built)
        else:
            if self.action == "wheels" and not np.all(R > 0):
                bad = int(np.argmin(R > 0))
                raise EnvError(
                    f"action = 'wheels' needs wheel geometry for every robot: robot {bad + 1} "
                    f"(preset '{s.robots.preset_names()[bad]}') has none: give it a preset with "
                    "wheels or use action = 'velocity'")
            loop = _velocity_loop(built, R, W, wmax)
            if self.action == "velocity":
                bounds = np.stack([np.asarray(loop.max_speed), np.asarray(loop.max_turn_rate)], 1)
            else:
                bounds = np.stack([wmax, wmax], 1)
        bounds = np.broadcast_to(np.asarray(bounds, float), (n, 2))
        scene = built.scene
        arena = (np.array([-np.inf, np.inf, -np.inf, np.inf]) if scene.arena is None
                 else np.asarray(scene.arena, float))
        pi, pj, target = built.system.formation.shape_pairs()
        largest = float(np.max(target_lengths((pi, pj, target)))) if len(pi) else 1.0
        jit_xy, jit_th = o.start_jitter
        w = o.weights
        return EnvParams(
            system=built.system, plant0=built.plant0,
            start_jitter=const([jit_xy, jit_xy, jit_th], dt),
            weights=Weights(const(w.formation, dt), const(w.collision, dt), const(w.effort, dt)),
            settle_error=const(o.settle_fraction * largest, dt),
            settle_speed=const(o.settle_speed, dt),
            max_steps=const(np.int32(o.max_steps or s.simulation.n_steps)),
            action_low=const(-bounds, dt), action_high=const(bounds, dt), loop=loop,
            wheel_radius=const(R, dt), track=const(W, dt),
            radius=const(np.asarray(scene.radius, float), dt),
            circles=const(np.asarray(scene.circles, float).reshape(-1, 3), dt),
            polygons=pad_polygons([np.asarray(p, float) for p in scene.polygons], dt),
            arena=const(arena, dt),
            pair_i=const(np.asarray(pi, np.int32)), pair_j=const(np.asarray(pj, np.int32)),
            pair_target=const(np.asarray(target, float), dt),
        )

    @functools.cached_property
    def jit_reset(self):
        """``jax.jit(self.reset)``, compiled once per environment (the wrappers share it)."""
        return jax.jit(self.reset)

    @functools.cached_property
    def jit_step(self):
        """``jax.jit(self.step)``, compiled once per environment (the wrappers share it)."""
        return jax.jit(self.step)

    def compiled(self, params: EnvParams | None = None, *, batch: bool = False,
                 autoreset: bool = False, packed: bool = False):
        """(reset(key), step(key, state, actions)) compiled with ``params`` fixed.

        The params are constants of the program (XLA folds what they fix), which makes a
        call from Python cheaper than :attr:`jit_step` with params as an argument; the
        functions are cached per params object. batch: over a leading batch axis of keys,
        states and actions (``jax.vmap``; the step a :class:`BatchStep`, which on CPU runs
        batches of 8 or more on lanes, with the same results); autoreset: the step is
        :meth:`step_autoreset`.

        packed: the state and the step's outputs go in and out as tuples of a few flat
        arrays (:class:`~phalanx.env.packed.Packer`; a single environment on CPU: arrays of
        at most 512 bytes, a few per dtype; otherwise one per dtype), instead of about 45
        leaves: ``reset(key) -> (obs, state)``, ``step(key, state, actions) -> (state,
        outputs)``; returns ``(reset, step, unpack_state, unpack_outputs)``, the last two
        turning the packed tuples (JAX or NumPy arrays, batched or not) back into the
        EnvState and ``(obs, rewards, dones, info)``. A single environment's call costs
        about half (bench/README.md); the Gymnasium and PettingZoo forms step this way.
        With batch, the packed arrays of the state and outputs hold the batch on their
        *last* axis (the layout of the lanes program, which then transposes nothing); the
        unpack functions give batch-first leaves (views, for NumPy arrays).
        """
        p = self.default_params if params is None else params
        cache = self.__dict__.setdefault("_compiled", {})
        key = (id(p), batch, autoreset, packed)
        if key in cache:
            return cache[key][:-1]
        step_fn = self.step_autoreset if autoreset else self.step

        def reset(k):
            return self.reset(k, p)

        def step(k, state, actions):
            return step_fn(k, state, actions, p)

        extra = ()
        if packed:
            k0 = jax.random.PRNGKey(0)
            st_shape = jax.eval_shape(lambda k: reset(k)[1], k0)
            a_shape = jax.ShapeDtypeStruct((self.n, 2), self.dtype)
            obs, _, r, d, info = jax.eval_shape(step, k0, st_shape, a_shape)
            # a single environment on CPU: every array in and out at most 512 bytes, so
            # that XLA runs the step in the calling thread (packed.py); the observations are
            # computed in blocks of rows of that size (XLA would keep a whole (N, D) buffer)
            small = not batch and jax.default_backend() == "cpu"
            mb = SEQUENTIAL_BYTES if small else None
            per = max(SEQUENTIAL_BYTES // (obs.shape[1] * obs.dtype.itemsize), 1) if small else 0
            blocks = ([slice(r, min(r + per, self.n)) for r in range(0, self.n, per)]
                      if small and self.n > per else [])
            obs_tree = (tuple(jax.ShapeDtypeStruct((b.stop - b.start,) + obs.shape[1:], obs.dtype)
                              for b in blocks) if blocks else obs)
            state_p, out_p = Packer(st_shape, mb), Packer((obs_tree, r, d, info), mb)
            plain_reset, plain_step = reset, step

            def reset(k):
                obs, state = plain_reset(k)
                return obs, state_p.pack(state)

            def step(k, state, actions):
                obs, state, r, d, info = plain_step(k, state_p.unpack(state), actions)
                if blocks:  # the full obs is then dead code
                    obs = tuple(self.observe(state, b) for b in blocks)
                return state_p.pack(state), out_p.pack((obs, r, d, info))

            def unpack_outputs(arrays):
                obs, r, d, info = out_p.unpack(arrays)
                if blocks:
                    cat = np.concatenate if isinstance(obs[0], np.ndarray) else jnp.concatenate
                    obs = cat(obs, axis=obs[0].ndim - 2)
                return obs, r, d, info

            extra = (state_p.unpack, unpack_outputs)
            if batch:  # the packed arrays hold the batch on their last axis (BatchStep)
                extra = (functools.partial(state_p.unpack, batch_last=True),
                         functools.partial(out_p.unpack, batch_last=True))
        if batch:
            k0 = jax.random.PRNGKey(0)
            member = (jax.ShapeDtypeStruct(k0.shape, k0.dtype),
                      jax.eval_shape(lambda k: reset(k)[1], k0),
                      jax.ShapeDtypeStruct((self.n, 2), self.dtype))
            lanes = self.cfg.lanes and jax.default_backend() == "cpu"
            if packed:
                def reset_b(keys):
                    obs, state = jax.vmap(reset)(keys)
                    return obs, tuple(jnp.moveaxis(x, 0, -1) for x in state)
            else:
                reset_b = jax.vmap(reset)
            cache[key] = (jax.jit(reset_b), BatchStep(step, member, lanes, packed), *extra, p)
        else:
            cache[key] = (jax.jit(reset), jax.jit(step), *extra, p)  # (p kept: its id stays)
        return cache[key][:-1]

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) (N, 2) of the default params' action space."""
        p = self.default_params
        return np.asarray(p.action_low), np.asarray(p.action_high)

    def observation_layout(self) -> dict[str, slice]:
        """Column slices of an observation row: ``z``, ``zdot``, ``heading``, ``velocity``,
        ``f``, ``fdot``, and ``neighbor_k`` (k = 0 ... K - 1) holding (z_j - z_i,
        z'_j - z'_i)."""
        out = {"z": slice(0, 2), "zdot": slice(2, 4), "heading": slice(4, 6),
               "velocity": slice(6, 8), "f": slice(8, 10), "fdot": slice(10, 12)}
        for k in range(self.neighbors):
            out[f"neighbor_{k}"] = slice(OWN + PER_NEIGHBOR * k, OWN + PER_NEIGHBOR * (k + 1))
        return out

    # --- the functions ---------------------------------------------------------------

    def check_actions(self, actions) -> Array:
        """actions as an (N, 2) array of the env's dtype; ValueError naming the shape."""
        a = jnp.asarray(actions)
        if a.shape != (self.n, 2):
            names = ", ".join(ACTION_NAMES[self.action])
            raise EnvError(f"actions has shape {tuple(a.shape)}: give an (N, 2) = ({self.n}, 2)"
                           f" array, one ({names}) row per robot")
        return a.astype(self.dtype)

    def _mode(self, x):
        mode = held.mode_for(self.cfg, self.cfg.features, x)
        if _LANES.get() and mode.layout == "single":  # traced for lanes (BatchStep)
            return mode._replace(layout="lanes")
        return mode

    def _fast(self, fn, x):
        """fn with the simulator's CPU rewrites for the layout x is traced in, as the
        loop's vector field has them: sin and cos as polynomials, computed once (libm's
        took about 40 % of a batched step, bench/README.md)."""
        mode = self._mode(x)
        return rewritten(fn, mode.layout, mode.fast_trig) if mode.rewrites else fn

    def observe(self, state: EnvState, rows: slice | None = None) -> Array:
        """The observations (N, D) of a state (rows: those robots' rows only)."""
        return self._fast(self._observe, state.carry.plant)(state, rows)

    def _observe(self, state: EnvState, rows: slice | None) -> Array:
        m, sg = state.meas, state.signals
        r = slice(None) if rows is None else rows
        own = jnp.concatenate([m.z[r], m.zdot[r], jnp.cos(m.theta[r])[:, None],
                               jnp.sin(m.theta[r])[:, None], m.v[r][:, None],
                               m.omega[r][:, None], sg.f[r], sg.fdot[r]], axis=1)
        if self.neighbors == 0:
            return own
        if self._nearest:
            dz = m.z[None, :, :] - m.z[r][:, None, :]
            d2 = jnp.sum(dz * dz, axis=-1) + jnp.diag(jnp.full((self.n,), jnp.inf, m.z.dtype))[r]
            idx = nearest(d2, self.neighbors)[1]
        else:
            idx = jnp.asarray(_others(self.n)[r])
        rel_z = m.z[idx] - m.z[r][:, None, :]
        rel_v = m.zdot[idx] - m.zdot[r][:, None, :]
        nb = jnp.concatenate([rel_z, rel_v], axis=-1).reshape(idx.shape[0], -1)
        return jnp.concatenate([own, nb], axis=1)

    def _measure(self, params: EnvParams, key, c: Carry) -> tuple[Measurement, Signals]:
        return self._fast(self._measure_now, c.plant)(params, key, c)

    def _measure_now(self, params: EnvParams, key, c: Carry) -> tuple[Measurement, Signals]:
        mode = self._mode(c.plant)
        meas = held.measured(params.system, mode, key, c.step, c.t, c.plant)
        f, fdot = formation_terms(params.system.formation, meas.z, meas.zdot, mode.layout, c.t)
        return meas, Signals(f, fdot)

    def reset(self, key: Array, params: EnvParams | None = None) -> tuple[Array, EnvState]:
        """(observations (N, D), state) at t = 0.

        The start: ``params.plant0`` with x, y, theta drawn uniformly within
        +-``params.start_jitter`` (from ``fold_in(key, 2**31 - 1)``), at rest; the first
        measurement's noise from ``fold_in(key, 0)`` (as a run with this key draws it).
        """
        p = self.default_params if params is None else params
        plant0 = p.plant0
        if not _known_zero(p.start_jitter):
            u01 = jax.random.uniform(jax.random.fold_in(key, _START), (self.n, 3),
                                     plant0.dtype, -1.0, 1.0)
            plant0 = plant0.at[:, :3].add(u01 * p.start_jitter)
        dtype = plant0.dtype
        zero = jnp.zeros((), dtype)
        if self.cfg.features.failures:
            plant0 = zero_failed_velocity(p.system, zero, plant0)
        c = Carry(t=zero, plant=plant0, cstate=jnp.zeros((self.n, 2), dtype),
                  status=jnp.asarray(STATUS_OK, jnp.int32), t_fail=jnp.asarray(jnp.inf, dtype),
                  robot_fail=jnp.asarray(-1, jnp.int32), step=jnp.asarray(0, jnp.int32),
                  key=key)
        meas, signals = self._measure(p, key, c)
        state = EnvState(c, meas, signals, jnp.zeros((self.n, 2), dtype))
        return self.observe(state), state

    def command(self, state: EnvState, actions: Array, params: EnvParams
                ) -> tuple[Array, Array]:
        """(u_cmd (N, 2) = (F, tau) held over the period, the low-level loop's integrals
        after it) for actions (N, 2) already clipped."""
        return self._fast(self._command, state.carry.plant)(state, actions, params)

    def _command(self, state: EnvState, actions: Array, params: EnvParams
                 ) -> tuple[Array, Array]:
        c = state.carry
        if self.action == "force":
            return actions, c.cstate
        loop = params.loop
        if self.action == "wheels":
            wr, wl = actions[:, 0], actions[:, 1]
            v = 0.5 * params.wheel_radius * (wr + wl)
            w = params.wheel_radius * (wr - wl) / params.track
        else:
            v, w = actions[:, 0], actions[:, 1]
        th, L = state.meas.theta, loop.L
        # the look-ahead velocity that (18) turns into (v, w): handed to the loop as its
        # gradient flow z'_ref = -k_f f (as the safety filter's kinematic form does)
        zdot_ref = jnp.stack([v * jnp.cos(th) - L * w * jnp.sin(th),
                              v * jnp.sin(th) + L * w * jnp.cos(th)], axis=1)
        u, dI, _ = loop.step(c.t, c.cstate, state.meas, Signals(-zdot_ref / loop.k_f,
                                                                jnp.zeros_like(zdot_ref)))
        if self.cfg.features.failures:
            dI = mask_failed(dI, ~failed_mask(params.system.failures, c.t))
        return u, c.cstate + self.cfg.dt * dI

    def step(self, key: Array, state: EnvState, actions, params: EnvParams | None = None):
        """One control period: ``(obs (N, D), state, rewards (N,), dones (N,), info)``.

        info: ``terminated``, ``truncated``, ``settled``, ``diverged`` (), ``shape_error``
        [m], ``potential`` F(z) [m^4] (), ``collision`` (N,) [m], ``effort`` (N,),
        ``t`` [s], ``u`` (N, 2) the applied input, ``actions`` (N, 2) as clipped.
        """
        p = self.default_params if params is None else params
        a = jnp.clip(self.check_actions(actions), p.action_low, p.action_high)
        c = state.carry
        system = p.system
        mode = self._mode(c.plant)
        u_cmd, integrals = self.command(state, a, p)
        d = held.disturbance(system, mode, key, c.step, c.t, c.plant.dtype)
        plant_n, u = held.hold_command(system, mode, self.cfg, c.t, c.plant, u_cmd, d)
        # lazy: the details of a failed check only when some member fails (on lanes a
        # cond taken by no member costs nothing; under vmap both sides run either way)
        c_n = accept(c, plant_n, integrals, self.cfg, lazy=True)
        meas, signals = self._measure(p, key, c_n)
        state_n = EnvState(c_n, meas, signals, u)
        rewards, info = self.rewards(state_n, p)
        settled = (info["shape_error"] <= p.settle_error) & (info["max_speed"] <= p.settle_speed)
        diverged = c_n.status != STATUS_OK
        terminated = settled | diverged
        truncated = (c_n.step >= p.max_steps) & ~terminated
        info.update(terminated=terminated, truncated=truncated, settled=settled,
                    diverged=diverged, t=c_n.t, u=u, actions=a)
        dones = jnp.broadcast_to(terminated | truncated, (self.n,))
        return self.observe(state_n), state_n, rewards, dones, info

    def step_autoreset(self, key: Array, state: EnvState, actions, params=None):
        """:meth:`step`, then, where the episode ended, :meth:`reset` with
        ``fold_in(key, 2**31 - 2)`` in the same call: the observation and state returned are
        the new episode's; ``info["final_obs"]`` holds the last observation of the old one."""
        p = self.default_params if params is None else params
        obs, st, r, dones, info = self.step(key, state, actions, p)
        obs0, st0 = self.reset(jax.random.fold_in(key, _RESET), p)
        over = dones[0]
        st = jax.tree.map(lambda new, old: jnp.where(over, new, old), st0, st)
        info["final_obs"] = obs
        return jnp.where(over, obs0, obs), st, r, dones, info

    def rewards(self, state: EnvState, params: EnvParams) -> tuple[Array, dict]:
        """(rewards (N,), their terms) of a state; see the module docstring."""
        fixed = _fixed_terms(params)  # before the rewrite makes params tracers
        return self._fast(functools.partial(self._rewards, fixed=fixed),
                          state.carry.plant)(state, params)

    def _rewards(self, state: EnvState, params: EnvParams, fixed=(None, None)
                 ) -> tuple[Array, dict]:
        p = params
        plant = state.carry.plant
        true = true_measurement(plant, p.system.robots.L)
        pairs, coefficients = fixed
        if pairs is not None:
            err = _shape_error_unrolled(true.z, *pairs)
        else:
            err = shape_error(true.z, p.pair_i, p.pair_j, p.pair_target)
        coll = overlaps(plant[:, :2], p.radius, p.circles, p.polygons, p.arena)
        effort = jnp.sum(state.u**2, axis=1)
        w = p.weights
        r = -self.cfg.dt * (w.formation * err + w.collision * coll + w.effort * effort)
        if coefficients is not None:
            pot = _potential_unrolled(true.z, *coefficients)
        else:
            pot = p.system.formation.potential(true.z)
        speed = jnp.max(jnp.sqrt(jnp.sum(true.zdot**2, axis=1)))
        return r, {"shape_error": err, "potential": pot, "collision": coll, "effort": effort,
                   "max_speed": speed}


class BatchStep:
    """A batched step, ``jax.vmap(step)`` compiled per batch size: on CPU, batches of
    :data:`~phalanx.sim.batch.LANES_MIN_BATCH` or more run on lanes
    (:func:`phalanx.sim.batch.batch_first_lanes`: the members on the minor axis of every
    array inside, the same leading batch axis outside; split over the CPU devices where
    there are several and the batch divides into parts of 8 or more), the others, and steps
    with a primitive lanes cannot run, with vmap. The two agree to round-off.

    batch_last: the step's state and its outputs are tuples of packed arrays
    (:class:`~phalanx.env.packed.Packer`) that hold the batch on their last axis, the lanes
    program's own layout, so that they go in and out without a transpose (the keys and
    actions stay batch-first)."""

    def __init__(self, step, member: tuple, lanes: bool, batch_last: bool = False):
        self._step, self._member, self._lanes = step, member, lanes
        self._last = batch_last
        if batch_last:  # packed: the state and outputs tuples hold the batch last
            def vmapped(k, state, actions):
                st, out = jax.vmap(step)(k, tuple(jnp.moveaxis(x, -1, 0) for x in state),
                                         actions)
                return (tuple(jnp.moveaxis(x, 0, -1) for x in st),
                        tuple(jnp.moveaxis(x, 0, -1) for x in out))
            self._vmap = jax.jit(vmapped)
        else:
            self._vmap = jax.jit(jax.vmap(step))
        self._by_size: dict[int, Any] = {}

    def _lanes_step(self, *args):
        """The member step, traced in the lanes layout (as the loop's lanes batches are)."""
        token = _LANES.set(True)
        try:
            return self._step(*args)
        finally:
            _LANES.reset(token)

    def layout(self, B: int) -> str | None:
        """``"lanes"`` or ``"vmap"``: how batches of B members have run (None: not yet)."""
        fn = self._by_size.get(B)
        return None if fn is None else ("vmap" if fn is self._vmap else "lanes")

    def __call__(self, key, state, actions):
        from phalanx.sim import batch as sim_batch

        B = int(np.shape(actions)[0]) if np.ndim(actions) else 0
        if tuple(np.shape(actions)[1:]) != tuple(self._member[2].shape):
            return self._vmap(key, state, actions)  # the step's own check names the shape
        fn = self._by_size.get(B)
        if fn is not None:
            return fn(key, state, actions)
        if self._lanes and B >= sim_batch.LANES_MIN_BATCH:
            n = len(jax.devices())
            n = n if n > 1 and B % n == 0 and B // n >= sim_batch.LANES_MIN_BATCH else 1
            io = dict(last_in=(1,), last_out=(0, 1)) if self._last else {}
            h = sim_batch.batch_first_lanes(self._lanes_step, self._member, B, n, **io)
            fn = jax.jit(h) if n == 1 else _split_over_devices(
                h, sim_batch.lanes_in_shardings(self._member, n, io.get("last_in", ())))
            try:
                out = fn(key, state, actions)
            except sim_batch.NotLaneable:
                pass
            else:
                self._by_size[B] = fn
                return out
        self._by_size[B] = self._vmap
        return self._vmap(key, state, actions)


def _split_over_devices(h, shardings: tuple):
    """``jax.jit(h)`` for arguments split over several devices (``shardings``, per
    argument): a state made on one device (a reset's) is split first, so that it and the
    step's own split output take the same compiled program."""
    from jax.sharding import NamedSharding

    fn = jax.jit(h, in_shardings=shardings)

    def call(key, state, actions):
        if not isinstance(jax.tree.leaves(state)[0].sharding, NamedSharding):
            state = jax.device_put(state, shardings[1])
        return fn(key, state, actions)

    return call


def _known_zero(x) -> bool:
    """Whether x is a concrete array of zeros (params fixed in a compiled program), so that
    what it multiplies can be left out: adding x * draws would add zeros only."""
    if isinstance(x, jax.core.Tracer):
        return False
    return not np.any(np.asarray(x))


def _others(n: int) -> np.ndarray:
    """(N, N - 1) the other robots of each, in robot order."""
    idx = np.arange(n)
    return np.stack([np.delete(idx, i) for i in range(n)]) if n > 1 else np.zeros((n, 0), int)


def shape_error(z: Array, i: Array, j: Array, target: Array) -> Array:
    """RMS over the pairs (i, j) of | |z_i - z_j| - target | (distances (Q,)) or
    | (z_j - z_i) - target | (displacements (Q, 2)) [m], as the run metrics' shape error."""
    if i.shape[0] == 0:
        return jnp.zeros((), z.dtype)
    dz = z[j] - z[i]
    if target.ndim == 2:
        e2 = jnp.sum((dz - target) ** 2, axis=1)
    else:
        e2 = (jnp.sqrt(jnp.sum(dz * dz, axis=1)) - target) ** 2
    return jnp.sqrt(jnp.mean(e2))


# --- the rewards' terms with the params fixed ----------------------------------------------
# With the params constants of the program (FormationEnv.compiled), the pairs of the shape
# error and the potential's coefficients are known when the step is traced: both are then
# written pair by pair (elementwise work that vectorises across a batch, no gathers, no
# terms of zero weight), instead of gathers and reductions over (N, N) arrays.


def _fixed_terms(p: EnvParams) -> tuple:
    """(pairs, coefficients): (i, j, target) lists of the shape error's pairs when concrete
    and distance-valued, and (w, d, kappa, c) of a concrete, symmetric
    :class:`~phalanx.model.formations.PolynomialFormation`; None where not, and for swarms
    of more than ``_PAIR_SUMS`` robots."""
    from phalanx.model.formations import PolynomialFormation

    def concrete(*xs):
        return not any(isinstance(x, jax.core.Tracer) for x in xs)

    pairs = coefficients = None
    if p.system.robots.L.shape[0] > _PAIR_SUMS:  # long unrolled sums: slow to compile
        return pairs, coefficients
    if concrete(p.pair_i, p.pair_j, p.pair_target) and np.ndim(p.pair_target) == 1:
        pairs = tuple(np.asarray(x).tolist() for x in (p.pair_i, p.pair_j, p.pair_target))
    f = p.system.formation
    if type(f) is PolynomialFormation and concrete(f.w, f.d, f.kappa, f.c):
        w, d, kappa, c = (np.asarray(x) for x in (f.w, f.d, f.kappa, f.c))
        if np.array_equal(w, w.T) and np.array_equal(d, d.T):
            coefficients = (w, d, kappa, c)
    return pairs, coefficients


def _shape_error_unrolled(z: Array, i: list, j: list, target: list) -> Array:
    """:func:`shape_error` for distance targets given as lists (equal to round-off)."""
    if not i:
        return jnp.zeros((), z.dtype)
    e2 = []
    for a, b, d in zip(i, j, target, strict=True):
        dx, dy = z[b, 0] - z[a, 0], z[b, 1] - z[a, 1]
        e2.append((jnp.sqrt(dx * dx + dy * dy) - d) ** 2)
    return jnp.sqrt(functools.reduce(jnp.add, e2) / len(e2))


def _potential_unrolled(z: Array, w: np.ndarray, d: np.ndarray, kappa: np.ndarray,
                        c: np.ndarray) -> Array:
    """F(z) of eq. (4) for concrete symmetric (w, d) (N, N) and (kappa, c) (N,): the sum
    over pairs i < j of w_ij s_ij^2 (half the sum over i, j) and over robots of
    kappa_i g_i^2, terms of zero weight left out (equal to the formation's own to round-off)."""
    terms = []
    n = w.shape[0]
    for a in range(n):
        for b in range(a + 1, n):
            if w[a, b] != 0:
                dx, dy = z[a, 0] - z[b, 0], z[a, 1] - z[b, 1]
                s = dx * dx + dy * dy - d[a, b]
                terms.append(w[a, b] * (s * s))
        if kappa[a] != 0:
            g = z[a, 0] * z[a, 0] + z[a, 1] * z[a, 1] - c[a]
            terms.append(kappa[a] * (g * g))
    return functools.reduce(jnp.add, terms) if terms else jnp.zeros((), z.dtype)


_PAIR_SUMS = 16  # overlaps, shape error and potential of swarms up to this size pair by pair


def overlaps(r: Array, radius: Array, circles: Array, polygons: Array, arena: Array) -> Array:
    """(N,) the depth [m] by which each body (centres r (N, 2), radii (N,)) overlaps the
    other bodies, the disc and polygon obstacles and the arena's walls, summed."""
    n = r.shape[0]
    if n <= _PAIR_SUMS:
        # each pair once, added to both robots in robot order: elementwise work that
        # vectorises across a batch (the (N, N) form's sum is a scalar loop per robot)
        parts: list[list] = [[] for _ in range(n)]
        for i in range(n):
            for j in range(i + 1, n):
                d = r[i] - r[j]
                p = jnp.maximum(radius[i] + radius[j] - jnp.sqrt(d[0] * d[0] + d[1] * d[1]),
                                0.0)
                parts[i].append(p)
                parts[j].append(p)
        total = jnp.stack([functools.reduce(jnp.add, ps) if ps else jnp.zeros((), r.dtype)
                           for ps in parts])
    else:
        dr = r[:, None, :] - r[None, :, :]
        eye = jnp.eye(n, dtype=bool)
        dist = jnp.sqrt(jnp.where(eye, 1.0, jnp.sum(dr * dr, axis=-1)))
        pair = jnp.where(eye, 0.0, jnp.maximum(radius[:, None] + radius[None, :] - dist, 0.0))
        total = jnp.sum(pair, axis=1)
    if circles.shape[0]:
        dc = jnp.sqrt(jnp.sum((r[:, None, :] - circles[None, :, :2]) ** 2, axis=-1))
        total = total + jnp.sum(jnp.maximum(circles[None, :, 2] + radius[:, None] - dc, 0.0), 1)
    if polygons.shape[0]:
        s = jax.vmap(lambda z: jax.vmap(lambda v: polygon_nearest(z, v)[0])(polygons))(r)
        total = total + jnp.sum(jnp.maximum(radius[:, None] - s, 0.0), axis=1)
    x, y = r[:, 0], r[:, 1]
    walls = jnp.stack([x - arena[0], arena[1] - x, y - arena[2], arena[3] - y], axis=1)
    return total + jnp.sum(jnp.maximum(radius[:, None] - walls, 0.0), axis=1)


def make(scenario, **options) -> FormationEnv:
    """The environment of a scenario.

    Parameters
    ----------
    scenario : str, Path, Scenario or BuiltRun
        A scenario file, a :class:`~phalanx.config.scenario.Scenario` or a built one.
    **options
        :class:`~phalanx.env.options.EnvOptions`: ``action``, ``neighbors``, ``weights``,
        ``settle_fraction``, ``settle_speed``, ``max_steps``, ``start_jitter``, ``stages``.

    Returns
    -------
    FormationEnv

    Raises
    ------
    ScenarioError, EnvError
        One line, for a bad scenario or option.
    """
    from phalanx.config.scenario import BuiltRun, Scenario, build, load_scenario

    o = env_options(**options)
    if isinstance(scenario, BuiltRun):
        built = scenario
    else:
        s = scenario if isinstance(scenario, Scenario) else load_scenario(Path(scenario))
        built = build(s)
    return FormationEnv(built, o)
