"""One control period of the ``sampled`` loop under a command given from outside the loop.

The loop of :mod:`phalanx.sim.loop` computes its command with the System's controller. A
caller that computes the command itself (a learning environment, :mod:`phalanx.env`) steps
the same plant with these functions: the same measurement (noise of step k drawn from
``fold_in(key, k)``, as :func:`phalanx.sim.field.step_inputs` draws it), the same RK4
sub-steps, actuators, motor envelope, wheel-speed hold and failures as the ``sampled``
loop (:func:`phalanx.sim.field.finish_step`). Shapes are those of one run: plant (N, 5),
commands (N, 2) = (F [N], tau [N m]); batches are ``jax.vmap`` of these functions.
"""

from __future__ import annotations

from jax import Array

from phalanx.model.actuators import apply_actuators
from phalanx.model.sensing import (
    Measurement,
    NoiseDraws,
    measure,
    measure_with_draws,
    true_measurement,
)
from phalanx.sim import field
from phalanx.sim._fast.rewrite import under_vmap
from phalanx.sim.field import Mode
from phalanx.sim.types import Features, SimConfig, System


def mode_for(cfg: SimConfig, features: Features, x: Array) -> Mode:
    """The :class:`~phalanx.sim.field.Mode` the loop traces a step in: ``"vmap"`` layout
    when x (any array of the step) is batched by ``jax.vmap``, else ``"single"``."""
    return field.mode_of(cfg, features, "vmap" if under_vmap(x) else "single")


def measured(system: System, mode: Mode, key: Array, step: Array, t: Array,
             plant: Array) -> Measurement:
    """What the robots measure of plant (N, 5) at the start of step ``step`` of a run with
    PRNG key ``key``: the noise the loop draws for that step (none without noise)."""
    feats = mode.features._replace(random_disturbance=False, disturbance=False)
    noise, _ = field.step_inputs(system, mode._replace(features=feats), key, step, t,
                                 plant.dtype)
    if noise is None:
        return true_measurement(plant, system.robots.L)
    if isinstance(noise, NoiseDraws):
        return measure_with_draws(plant, system.robots.L, system.sensing.noise_scale, noise)
    return measure(plant, system.robots.L, system.sensing, noise)


def disturbance(system: System, mode: Mode, key: Array, step: Array, t: Array,
                dtype) -> Array | None:
    """d (N, 2) held over step ``step`` (at time t [s]) of a run with key ``key``, as the
    loop draws it; None for a run without disturbances."""
    return field.step_inputs(system, mode, key, step, t, dtype)[1]


def hold_command(system: System, mode: Mode, cfg: SimConfig, t: Array, plant: Array,
                 u_cmd: Array, d: Array | None) -> tuple[Array, Array]:
    """The plant one period ``cfg.dt`` after t under the command u_cmd (N, 2) held over it.

    As the ``sampled`` loop integrates a period (:func:`phalanx.sim.field.finish_step`):
    ``cfg.substeps`` RK4 sub-steps (written out up to
    :data:`~phalanx.sim.field.UNROLLED_SUBSTEPS`: this is one call per period, not a time
    loop); the actuators' output at t held, or with a wheel
    speed limit the motors' envelope acting on u_cmd at every stage and the wheel speeds
    held after every sub-step; failed robots stand still.

    Returns
    -------
    (plant (N, 5) after the period, u (N, 2) the input after the actuators at t)
    """
    u = apply_actuators(u_cmd, system.actuators, plant) if mode.features.actuators else u_cmd
    plant_n, _ = field.finish_step(system, mode, cfg._replace(loop="sampled"), t, plant, (),
                                   None, d, (u_cmd, u, ()), unroll_substeps=True)
    return plant_n, u
