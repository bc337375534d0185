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
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from .actuators import Actuators, apply_actuators
from .controllers.base import Signals
from .events import Disturbance, Failures, disturbance_at, failed_mask
from .robots import RobotParams, unicycle_dynamics
from .sensing import Sensing, measure, true_measurement

LOOPS = ("continuous", "sampled")
STATUS_OK, STATUS_NONFINITE, STATUS_BOUND = 0, 1, 2
STATUS_NAMES = {STATUS_OK: "ok", STATUS_NONFINITE: "non-finite state", STATUS_BOUND: "state out of bound"}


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
    """

    dt: float
    n_records: int
    record_every: int = 1
    substeps: int = 1
    loop: str = "continuous"
    bound: float = 1e6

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


class _Carry(NamedTuple):
    t: Array
    plant: Array
    cstate: Any
    status: Array
    t_fail: Array
    robot_fail: Array
    step: Array


def _mask_tree(tree, keep: Array):
    """Zero the leading-axis entries of every leaf where keep is False."""
    return jax.tree.map(lambda a: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, 0.0), tree)


def _controller_eval(system: System, t, plant, cstate, key):
    """Measure, compute the command. Returns (u_cmd, dcstate, aux)."""
    meas = measure(plant, system.robots.L, system.sensing, key)
    f, fdot = system.formation.gradient_rate(meas.z, meas.zdot)
    return system.controller.step(t, cstate, meas, Signals(f, fdot))


def _plant_field(system: System, t, plant, u_total):
    ds = jax.vmap(unicycle_dynamics)(plant, u_total, system.robots.m, system.robots.J)
    alive = ~failed_mask(system.failures, t)
    return jnp.where(alive[:, None], ds, 0.0)


def _closed_loop_field(system: System, t, y, key_noise, d):
    plant, cstate = y
    u_cmd, dcs, aux = _controller_eval(system, t, plant, cstate, key_noise)
    u = apply_actuators(u_cmd, system.actuators)
    ds = _plant_field(system, t, plant, u + d)
    alive = ~failed_mask(system.failures, t)
    return (ds, _mask_tree(dcs, alive)), (u_cmd, u, aux)


def _tree_axpy(a, x, y):
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(field, t, y, h):
    """One classical RK4 step of ``field(t, y) -> (dy, out)``; returns (y_next, out at stage 1)."""
    k1, out = field(t, y)
    k2, _ = field(t + 0.5 * h, _tree_axpy(0.5 * h, k1, y))
    k3, _ = field(t + 0.5 * h, _tree_axpy(0.5 * h, k2, y))
    k4, _ = field(t + h, _tree_axpy(h, k3, y))
    incr = jax.tree.map(lambda a, b, c, d: (a + 2.0 * b + 2.0 * c + d) / 6.0, k1, k2, k3, k4)
    return _tree_axpy(h, incr, y), out


def _zero_failed_velocity(system: System, t, plant):
    failed = failed_mask(system.failures, t)
    vel = jnp.where(failed[:, None], 0.0, plant[:, 3:])
    return plant.at[:, 3:].set(vel)


def _advance(system: System, cfg: SimConfig, t, plant, cstate, key):
    """One step of dt. Returns (plant, cstate, outputs at the step start)."""
    dt = jnp.asarray(cfg.dt, plant.dtype)
    k_noise, k_dist = jax.random.split(key)
    d = disturbance_at(system.disturbance, t, k_dist)
    h = dt / cfg.substeps
    if cfg.loop == "continuous":
        def field(tt, y):
            return _closed_loop_field(system, tt, y, k_noise, d)

        y = (plant, cstate)
        (y, out) = rk4_step(field, t, y, h)
        for i in range(1, cfg.substeps):
            y, _ = rk4_step(field, t + i * h, y, h)
        plant, cstate = y
    elif cfg.loop == "sampled":
        u_cmd, dcs, aux = _controller_eval(system, t, plant, cstate, k_noise)
        u = apply_actuators(u_cmd, system.actuators)
        alive = ~failed_mask(system.failures, t)
        cstate = _tree_axpy(dt, _mask_tree(dcs, alive), cstate)

        def pfield(tt, p):
            return _plant_field(system, tt, p, u + d), None

        for i in range(cfg.substeps):
            plant, _ = rk4_step(pfield, t + i * h, plant, h)
        out = (u_cmd, u, aux)
    else:
        raise ValueError(f"loop={cfg.loop!r}: use one of {LOOPS}")
    plant = _zero_failed_velocity(system, t + dt, plant)
    return plant, cstate, out + (d,)


def _check(plant, cstate, bound):
    """Per-robot (non-finite, out of bound) flags, each (N,)."""
    finite = jnp.all(jnp.isfinite(plant), axis=1)
    for leaf in jax.tree.leaves(cstate):
        finite = finite & jnp.all(jnp.isfinite(leaf.reshape(leaf.shape[0], -1)), axis=1)
    inside = jnp.all(jnp.abs(plant) < bound, axis=1)
    return ~finite, finite & ~inside


def _guarded_step(system: System, cfg: SimConfig, key: Array, c: _Carry):
    k = jax.random.fold_in(key, c.step)
    plant, cstate, out = _advance(system, cfg, c.t, c.plant, c.cstate, k)
    nonfinite, outside = _check(plant, cstate, cfg.bound)
    bad = nonfinite | outside
    newly = (c.status == STATUS_OK) & jnp.any(bad)
    status = jnp.where(
        newly, jnp.where(jnp.any(nonfinite), STATUS_NONFINITE, STATUS_BOUND), c.status
    )
    t_next = c.t + cfg.dt
    ok = status == STATUS_OK
    plant = jnp.where(ok, plant, c.plant)
    cstate = jax.tree.map(lambda a, b: jnp.where(ok, a, b), cstate, c.cstate)
    return _Carry(
        t=t_next,
        plant=plant,
        cstate=cstate,
        status=status,
        t_fail=jnp.where(newly, t_next, c.t_fail),
        robot_fail=jnp.where(newly, jnp.argmax(bad).astype(jnp.int32), c.robot_fail),
        step=c.step + 1,
    ), out


def initial_carry(system: System, plant0: Array) -> _Carry:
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


def simulate(system: System, plant0: Array, key: Array, cfg: SimConfig) -> Trajectory:
    """Run the closed loop from plant states ``plant0`` (N, 5). Pure; jit with cfg static.

    See :func:`simulate_jit` for the compiled version and :func:`simulate_batch` for a batch.
    """
    carry = initial_carry(system, plant0)

    def chunk(c: _Carry, _):
        t_rec, plant_rec = c.t, c.plant
        c, out = _guarded_step(system, cfg, key, c)
        if cfg.record_every > 1:
            c = jax.lax.fori_loop(
                1, cfg.record_every, lambda _, cc: _guarded_step(system, cfg, key, cc)[0], c
            )
        u_cmd, u, aux, d = out
        rec = (t_rec, plant_rec, u_cmd, u, d, _true_potential(system, plant_rec), aux)
        return c, rec

    carry, recs = jax.lax.scan(chunk, carry, None, length=cfg.n_records)
    # outputs at the final state
    k = jax.random.fold_in(key, carry.step)
    k_noise, k_dist = jax.random.split(k)
    u_cmd, _, aux = _controller_eval(system, carry.t, carry.plant, carry.cstate, k_noise)
    u = apply_actuators(u_cmd, system.actuators)
    d = disturbance_at(system.disturbance, carry.t, k_dist)
    last = (carry.t, carry.plant, u_cmd, u, d, _true_potential(system, carry.plant), aux)
    t, plant, u_cmd, u, d, pot, aux = jax.tree.map(
        lambda a, b: jnp.concatenate([a, b[None]], axis=0), recs, last
    )
    n_valid = jnp.sum(t < carry.t_fail).astype(jnp.int32)
    return Trajectory(
        t=t, plant=plant, u_cmd=u_cmd, u=u, d=d, potential=pot, aux=aux, cstate=carry.cstate,
        status=carry.status, t_fail=carry.t_fail, robot_fail=carry.robot_fail, n_valid=n_valid,
    )


@functools.partial(jax.jit, static_argnames=("cfg",))
def simulate_jit(system: System, plant0: Array, key: Array, cfg: SimConfig) -> Trajectory:
    """Compiled :func:`simulate` (one compilation per shape and config)."""
    return simulate(system, plant0, key, cfg)


@functools.partial(jax.jit, static_argnames=("cfg",))
def simulate_batch(system: System, plant0: Array, keys: Array, cfg: SimConfig) -> Trajectory:
    """A batch of runs in one compiled call: every leaf of ``system``, ``plant0`` (B, N, 5)
    and ``keys`` (B, ...) carries a leading batch axis B. Each member has its own status."""
    return jax.vmap(lambda s, p, k: simulate(s, p, k, cfg))(system, plant0, keys)
