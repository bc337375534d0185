"""The closed loop over one step, for one run: sensing, formation, controller, actuators,
plant (eq. (1)) and events, and the RK4 integration of one step.

Shapes are those of one run (N robots): plant (N, 5), u (N, 2), d (N, 2). Batches are
transformations of these functions (``jax.vmap``, or :mod:`phalanx.sim._fast.lanes`).

The random inputs of a step (measurement noise, the white part of d) are drawn once per
step from ``fold_in(key, step)`` and held over its RK4 stages.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from phalanx.controllers.base import Signals
from phalanx.model.actuators import apply_actuators, hold_wheel_speeds
from phalanx.model.events import disturbance_at, failed_mask
from phalanx.model.robots import unicycle_dynamics
from phalanx.model.sensing import (
    Measurement,
    NoiseDraws,
    draw_noise,
    measure,
    measure_with_draws,
    true_measurement,
)
from phalanx.sim._fast.lanes import NotLaneable
from phalanx.sim._fast.rewrite import rewritten, shared
from phalanx.sim.rk4 import rk4_from_k1, rk4_from_k1_looped, rk4_step, tree_axpy
from phalanx.sim.types import Features, SimConfig, System


class Mode(NamedTuple):
    """How a step is traced (static): the run's :class:`Features`, the layout it is traced
    for (``"single"``, ``"vmap"`` or ``"lanes"``), whether the CPU rewrites apply (with
    polynomial sin/cos), whether the lanes layout may be used, and whether a controller
    that asks for it has its state rates computed once per stage (:func:`rates_shared`:
    batches with the RK4 stages written out)."""

    features: Features
    layout: str = "single"
    rewrites: bool = True
    fast_trig: bool = True
    lanes: bool = True
    share_rates: bool = False


def mode_of(cfg: SimConfig, features: Features, layout: str) -> Mode:
    """The Mode of a run with these settings, features and layout on this backend."""
    cpu = jax.default_backend() == "cpu"
    share = cpu and layout != "single" and cfg.stages == "unrolled"
    return Mode(features, layout, cfg.cpu_rewrites and cpu, cfg.fast_trig, cfg.lanes and cpu,
                share)


def _fast(fn, mode: Mode):
    return rewritten(fn, mode.layout, mode.fast_trig) if mode.rewrites else fn


# --- random and deterministic inputs of a step ---------------------------------------


def step_inputs(system: System, mode: Mode, key: Array | None, step: Array, t: Array, dtype,
                drawn=None):
    """What is held over one step: the noise source (None, draws or a key) and d (N, 2) or
    None (no disturbance). drawn: this step's (noise, d) when drawn ahead (:func:`draw_steps`)."""
    feats = mode.features
    noise = d = None
    if drawn is not None:
        noise, d = drawn
    elif feats.noise or feats.random_disturbance:
        k_noise, k_dist = jax.random.split(jax.random.fold_in(key, step))
        if feats.noise:
            n = system.robots.L.shape[0]
            noise = draw_noise(k_noise, n, dtype) if feats.noise_draws else k_noise
        if feats.random_disturbance:
            d = disturbance_at(system.disturbance, t, k_dist)
    if d is None and feats.disturbance:
        dist = system.disturbance  # disturbance_at without its (zero) random part
        d = dist.constant + dist.amplitude * jnp.sin(2.0 * jnp.pi * dist.frequency * t + dist.phase)
    return noise, d


def draw_steps(system: System, mode: Mode, key: Array, step0: Array, t0: Array, m: int,
               dt: float, dtype):
    """The random inputs of the m steps from step index step0 (at time t0), drawn at once.

    The same keys (``fold_in(key, step)``) and functions as :func:`step_inputs`, vectorised
    over the steps. Returns (noise, d) with leading axis m (None where the run has none).
    """
    feats = mode.features
    steps = step0 + jnp.arange(m, dtype=step0.dtype)
    kk = jax.vmap(lambda s: jax.random.split(jax.random.fold_in(key, s)))(steps)
    k_noise, k_dist = kk[:, 0], kk[:, 1]
    noise = d = None
    if feats.noise:
        n = system.robots.L.shape[0]
        noise = (jax.vmap(lambda k: draw_noise(k, n, dtype))(k_noise) if feats.noise_draws
                 else k_noise)
    if feats.random_disturbance:
        ts = jax.lax.scan(lambda t, _: (t + dt, t), t0, None, length=m)[1]  # as the loop adds dt
        d = jax.vmap(lambda t, k: disturbance_at(system.disturbance, t, k))(ts, k_dist)
    return noise, d


# --- the vector field ------------------------------------------------------------------


def _measure(system: System, plant: Array, noise) -> Measurement:
    if noise is None:
        return true_measurement(plant, system.robots.L)
    if isinstance(noise, NoiseDraws):
        return measure_with_draws(plant, system.robots.L, system.sensing.noise_scale, noise)
    return measure(plant, system.robots.L, system.sensing, noise)


def formation_terms(formation, z: Array, zdot: Array, layout: str = "single", t=None):
    """(f, f'): the formation gradient and its rate at the measured z, zdot (N, 2) each.

    A formation whose target changes in time (``gradient_rate_at(t, z, zdot)``, e.g.
    :class:`phalanx.model.schedule.ScheduledFormation`) is evaluated at time t [s]. In the
    lanes layout a formation's ``gradient_rate_pairwise`` (a form that vectorises across a
    trailing batch axis) is used where it has one; a time-dependent formation does not run
    on lanes (:class:`~phalanx.sim._fast.lanes.NotLaneable`: the batch runs with vmap).
    """
    if t is not None and hasattr(formation, "gradient_rate_at"):
        if layout == "lanes":
            raise NotLaneable("a time-dependent formation (gradient_rate_at) runs with vmap")
        return formation.gradient_rate_at(t, z, zdot)
    if layout == "lanes" and hasattr(formation, "gradient_rate_pairwise"):
        return formation.gradient_rate_pairwise(z, zdot)
    return formation.gradient_rate(z, zdot)


def _command(system: System, mode: Mode, t, plant, cstate, noise):
    """Measure and compute the command: (u_cmd, u after the actuators, dcstate, aux)."""
    feats = mode.features
    meas = _measure(system, plant, noise)
    f, fdot = formation_terms(system.formation, meas.z, meas.zdot, mode.layout, t)
    u_cmd, dcs, aux = system.controller.step(t, cstate, meas, Signals(f, fdot))
    u = apply_actuators(u_cmd, system.actuators, plant) if feats.actuators else u_cmd
    return u_cmd, u, dcs, aux


def _plant_rate(system: System, mode: Mode, t, plant, u, d, motors: bool = False):
    """The plant's rate (N, 5) under input u + d, eq. (1); failed robots stand still.

    u: the input reaching the plant (N, 2); with ``motors`` it is the controller's demand,
    and the actuators act on it here, at this plant state:
    ``apply_actuators(u, system.actuators, plant)`` (the motors' speed-torque envelope at
    the wheels' present speeds, :mod:`phalanx.model.actuators`).
    """
    feats = mode.features
    if motors:
        u = apply_actuators(u, system.actuators, plant)
    u_total = u if d is None else u + d
    ds = jax.vmap(unicycle_dynamics)(plant, u_total, system.robots.m, system.robots.J)
    if feats.failures:
        alive = ~failed_mask(system.failures, t)
        ds = jnp.where(alive[:, None], ds, 0.0)
    return ds


def _closed_loop(system: System, mode: Mode, t, y, noise, d):
    """The continuous loop's vector field: y = (plant, cstate) -> (rates, (u_cmd, u, aux))."""
    plant, cstate = y
    u_cmd, u, dcs, aux = _command(system, mode, t, plant, cstate, noise)
    ds = _plant_rate(system, mode, t, plant, u, d)
    if mode.features.failures:
        dcs = mask_failed(dcs, ~failed_mask(system.failures, t))
    if mode.share_rates and rates_shared(system.controller):
        dcs = shared(dcs)
    return (ds, dcs), (u_cmd, u, aux)


def rates_shared(controller) -> bool:
    """Whether a batch computes this controller's state rates once per stage
    (:func:`phalanx.sim._fast.rewrite.shared`; :attr:`Mode.share_rates`: batches whose
    RK4 stages are written out): its class, or that of a controller it wraps as
    ``inner``, says ``share_rates = True``. With the stages written out XLA copies the
    computation of a rate into every kernel that reads it (the next stages' states, the
    RK4 sum); for the adaptive controller's laws that repeats most of its step
    (bench/README.md). Single runs, looped stages (which compute each stage's rates once
    already) and batches of the other controllers measured faster without."""
    while controller is not None:
        if getattr(type(controller), "share_rates", False):
            return True
        controller = getattr(controller, "inner", None)
    return False


def mask_failed(tree, keep: Array):
    """Zero the leading-axis (robot) entries of every leaf where keep is False."""
    return jax.tree.map(lambda a: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, 0.0),
                        tree)


def zero_failed_velocity(system: System, t, plant):
    """plant with the velocities (v, omega) of the robots failed at t set to zero."""
    failed = failed_mask(system.failures, t)
    return plant.at[:, 3:].set(jnp.where(failed[:, None], 0.0, plant[:, 3:]))


# --- one step ---------------------------------------------------------------------------


def first_stage(system: System, mode: Mode, cfg: SimConfig, t, plant, cstate, noise, d):
    """The evaluation at the start of a step: (what the rest of the step reuses,
    outputs (u_cmd, u, aux) at t)."""
    if cfg.loop == "continuous":
        return _fast(_closed_loop, mode)(system, mode, t, (plant, cstate), noise, d)
    u_cmd, u, dcs, aux = _fast(_command, mode)(system, mode, t, plant, cstate, noise)
    return (u_cmd, u, dcs), (u_cmd, u, aux)


def finish_step(system: System, mode: Mode, cfg: SimConfig, t, plant, cstate, noise, d, first,
                unroll_substeps: bool = False):
    """Plant and controller state after one step of dt from (t, plant, cstate).

    ``sampled`` loop: the command u_cmd computed at t is held over the period as the
    controller's demand. Without a wheel speed limit (``actuators.max_wheel_speed`` None,
    or no actuators in the run) the actuators' output at t is held. With one, the motors
    act on the held demand at the plant's current state at every RK4 stage
    (``apply_actuators(u_cmd, actuators, plant)``: the speed-torque envelope is a property
    of the motor at its present speed), and after every RK4 sub-step the wheel speeds are
    held within +-max_wheel_speed by projecting (v, omega)
    (:func:`phalanx.model.actuators.hold_wheel_speeds`, as a speed-limited servo does).
    The sub-steps are a loop over one copy of a sub-step (its four RK4 stages written out,
    or with ``cfg.stages == "looped"`` stages 2-4 looped too): written out inside the time
    loop, which XLA:CPU compiles into one function, they made that function several times
    slower to compile and no faster to run (bench/README.md, "Sub-steps as a loop").
    ``unroll_substeps`` (a caller's single step, not a time loop:
    :func:`phalanx.sim.held.hold_command`) writes up to ``UNROLLED_SUBSTEPS`` of them out.
    """
    feats = mode.features
    dt = jnp.asarray(cfg.dt, plant.dtype)
    h = dt / cfg.substeps
    if cfg.loop == "continuous":
        fld = _fast(_closed_loop, mode)

        def field(tt, y):
            return fld(system, mode, tt, y, noise, d)

        rest = rk4_from_k1_looped if cfg.stages == "looped" else rk4_from_k1
        y = rest(field, t, (plant, cstate), h, first)
        for i in range(1, cfg.substeps):
            y, _ = rk4_step(field, t + i * h, y, h)
        plant_n, cstate_n = y
    else:
        u_cmd, u, dcs = first
        if feats.failures:
            dcs = mask_failed(dcs, ~failed_mask(system.failures, t))
        cstate_n = tree_axpy(dt, dcs, cstate)
        rate = _fast(_plant_rate, mode)
        motors = feats.actuators and system.actuators.max_wheel_speed is not None
        held = u_cmd if motors else u

        def pfield(tt, p):
            return rate(system, mode, tt, p, held, d, motors), None

        def substep(i, p):
            if cfg.stages == "looped":
                k1, _ = pfield(t + i * h, p)
                p = rk4_from_k1_looped(pfield, t + i * h, p, h, k1)
            else:
                p, _ = rk4_step(pfield, t + i * h, p, h)
            return hold_wheel_speeds(p, system.actuators) if motors else p

        if cfg.substeps == 1:
            plant_n = substep(0, plant)
        elif (cfg.stages == "looped" or not unroll_substeps
              or cfg.substeps > UNROLLED_SUBSTEPS):
            # one copy of the sub-step for XLA to compile
            plant_n = jax.lax.fori_loop(0, cfg.substeps, substep, plant)
        else:
            plant_n = plant
            for i in range(cfg.substeps):
                plant_n = substep(i, plant_n)
    if feats.failures:
        plant_n = zero_failed_velocity(system, t + dt, plant_n)
    return plant_n, cstate_n


#: a caller's single held step (``unroll_substeps``) writes the plant sub-steps out up to
#: this many, a loop beyond (a Burger's 21 or 42 sub-steps written out took XLA:CPU tens of
#: minutes to compile)
UNROLLED_SUBSTEPS = 8


#: the PRNG stream of the messages of a step: ``fold_in(fold_in(key, step), MESSAGE_STREAM)``
MESSAGE_STREAM = 0x6D736773


def message_key(key: Array, step: Array) -> Array:
    """The PRNG key of step ``step``'s messages (a stream apart from the noise's)."""
    return jax.random.fold_in(jax.random.fold_in(key, step), MESSAGE_STREAM)


def advance(system: System, mode: Mode, cfg: SimConfig, t, plant, cstate, noise, d,
            messages=None):
    """One step of one run from (t, plant, cstate) under its held inputs (noise, d).

    A controller with a ``sample(t, step, state, meas, xy, key)`` method (one that hears
    the others through messages, :mod:`phalanx.controllers.communicating`) first updates
    its state with this step's measurement, the true positions xy (N, 2) and the key of
    ``messages = (step, key)`` (:func:`message_key`); the lanes layout has no such step
    (:class:`~phalanx.sim._fast.lanes.NotLaneable`: the batch runs with vmap).

    Returns (plant, cstate) after the step and the record of its start: (u_cmd, aux) plus
    u when the run has actuators and d when it has a disturbance.
    """
    if hasattr(system.controller, "sample"):
        if messages is None or mode.layout == "lanes":
            raise NotLaneable("a controller that samples messages runs with vmap")
        step, key = messages
        meas = _measure(system, plant, noise)
        cstate = system.controller.sample(t, step, cstate, meas, plant[:, :2], key)
    first, (u_cmd, u, aux) = first_stage(system, mode, cfg, t, plant, cstate, noise, d)
    plant_n, cstate_n = finish_step(system, mode, cfg, t, plant, cstate, noise, d, first)
    feats = mode.features
    rec = (u_cmd, aux) + ((u,) if feats.actuators else ()) + ((d,) if feats.disturbance else ())
    return plant_n, cstate_n, rec


def true_potential(system: System, plant, t=None):
    """F(z) of the true look-ahead points of plant (N, 5); at time t [s] (a scalar) for a
    formation whose target changes in time (``potential_at(t, z)``)."""
    z = true_measurement(plant, system.robots.L).z
    if t is not None and hasattr(system.formation, "potential_at"):
        return system.formation.potential_at(t, z)
    return system.formation.potential(z)


def initial_cstate(system: System, plant0: Array):
    """The controller's state at t = 0 from the true measurement of plant0."""
    meas = true_measurement(plant0, system.robots.L)
    f, fdot = system.formation.gradient_rate(meas.z, meas.zdot)
    return system.controller.init(meas, Signals(f, fdot))
