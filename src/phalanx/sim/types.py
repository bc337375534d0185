"""The simulator's data: what defines a run, its settings, its loop state and its record.

N robots, plant state ``(x, y, theta, v, omega)`` per robot (units m, m, rad, m/s,
rad/s), inputs ``(F, tau)`` per robot [N, N m]. Every type here is a NamedTuple, so a
pytree: :class:`System` and :class:`Carry` carry arrays (and batch under ``jax.vmap``),
:class:`SimConfig` and :class:`Features` are static (hashable, part of a compilation's
key).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from jax import Array

from phalanx.model.actuators import Actuators
from phalanx.model.events import Disturbance, Failures
from phalanx.model.robots import RobotParams
from phalanx.model.sensing import Sensing

LOOPS = ("continuous", "sampled")
STAGES = ("unrolled", "looped")
STATUS_OK, STATUS_NONFINITE, STATUS_BOUND = 0, 1, 2
STATUS_NAMES = {STATUS_OK: "ok", STATUS_NONFINITE: "non-finite state",
                STATUS_BOUND: "state out of bound"}


class System(NamedTuple):
    """Everything that defines a run except the initial state and the seed (a pytree).

    robots: masses, inertias, look-ahead distances (:class:`~phalanx.model.robots.RobotParams`);
    formation: any object with ``potential(z)``, ``gradient_rate(z, zdot)`` and
    ``shape_pairs()`` (:mod:`phalanx.model.formations`); controller: any object with
    ``init`` and ``step`` (:class:`phalanx.controllers.Controller`); sensing, disturbance,
    failures, actuators: the measurement, the disturbance d, robot failures and the
    actuator model.
    """

    robots: RobotParams
    formation: Any
    controller: Any
    sensing: Sensing
    disturbance: Disturbance
    failures: Failures
    actuators: Actuators


class Features(NamedTuple):
    """What a run uses; each combination compiles its own loop (all on: the general loop).

    What is off contributes exact zeros when on, so a run gives the same result to
    round-off with any superset of its features.

    noise: measurement noise (a PRNG draw per step); noise_draws: draw it once per step
    for all RK4 stages (needs the :class:`~phalanx.model.sensing.Sensing` noise model);
    disturbance: any nonzero d; random_disturbance: its white-noise part; failures: some
    robot fails; actuators: limits, dead-zones or wheels.
    """

    noise: bool = True
    noise_draws: bool = False
    disturbance: bool = True
    random_disturbance: bool = True
    failures: bool = True
    actuators: bool = True


ALL_FEATURES = Features()


class SimConfig(NamedTuple):
    """Static settings of a run.

    dt: step [s] (the control period of the ``sampled`` loop).
    n_records: number of records before the final one (for :func:`phalanx.sim.simulate`;
        :func:`phalanx.sim.run` takes its number of steps).
    record_every: steps between records.
    substeps: RK4 sub-steps per step.
    loop: ``"continuous"`` (the controller inside the vector field, evaluated at every RK4
        stage, its states integrated with the plant) or ``"sampled"`` (the command computed
        once per period and held, controller states advanced by forward Euler).
    bound: a run stops when any |plant state| reaches it.
    unroll: time-loop iterations per loop trip (``lax.scan``'s ``unroll``).
    stages: ``"unrolled"`` (the four RK4 stages written out: the fastest loop) or
        ``"looped"`` (stages 2-4 as a loop of three trips over one copy of the vector
        field: the same RK4 summed in another order, compiled in about 60 % of the time;
        for a run compiled to run once; in the ``sampled`` loop the sub-steps are a loop
        too).
    features: what the loop includes (:class:`Features`); None: found from the System
        when it is concrete (:func:`phalanx.sim.system_features`), all on when traced.
    cpu_rewrites: on CPU, evaluate the vector field with sin/cos shared and small batched
        matrix products as fused sums (:mod:`phalanx.sim._fast.rewrite`; same values to
        round-off).
    fast_trig: with ``cpu_rewrites``, float64 and float32 sin/cos as vectorisable
        polynomials (:mod:`phalanx.sim._fast.fastmath`, within 2 ulp of the exact value)
        instead of libm calls.
    lanes: batches of 8 or more members on CPU run with the members on the minor axis of
        every array (:mod:`phalanx.sim._fast.lanes`) where they can.
    opt_level: XLA's optimisation level for the compiled CPU code (0-3; None: XLA's
        default, 3). Level 0 compiles a run's loop about 2-4 times faster and runs it about
        5 times slower, for short runs made once (:func:`phalanx.runner.once`); results
        agree to round-off (which a chaotic run, such as Example III's at 10 dB,
        amplifies). Applied by :func:`phalanx.sim.simulate_jit`, the ``vmap`` path of
        :func:`phalanx.sim.simulate_batch` and the studies' batch engine; the lanes path of
        ``simulate_batch`` keeps the default. Other backends ignore it.
    """

    dt: float
    n_records: int
    record_every: int = 1
    substeps: int = 1
    loop: str = "continuous"
    bound: float = 1e6
    unroll: int = 1
    stages: str = "unrolled"
    features: Features | None = None
    cpu_rewrites: bool = True
    fast_trig: bool = True
    lanes: bool = True
    opt_level: int | None = None

    @property
    def n_steps(self) -> int:
        """Steps of a :func:`phalanx.sim.simulate` run: ``n_records * record_every``."""
        return self.n_records * self.record_every

    def check(self) -> SimConfig:
        """This config, or a ValueError naming the bad setting and its allowed values."""
        if self.loop not in LOOPS:
            raise ValueError(f"loop={self.loop!r}: use one of {LOOPS}")
        if self.stages not in STAGES:
            raise ValueError(f"stages={self.stages!r}: use one of {STAGES}")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt={self.dt!r}: use a finite step > 0 [s]")
        if self.opt_level is not None and self.opt_level not in (0, 1, 2, 3):
            raise ValueError(f"opt_level={self.opt_level!r}: use 0, 1, 2, 3 or None")
        for name in ("record_every", "substeps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r}: use an integer >= 1")
        return self


class Carry(NamedTuple):
    """The loop's state between steps: what :func:`phalanx.sim.step` maps to itself.

    t: () time [s]; plant: (N, 5) states; cstate: the controller's state (a pytree of
    (N, ...) leaves); status: () 0 ok, 1 non-finite, 2 out of bound (the run is frozen at
    its last good state from then on); t_fail: () time of divergence [s] (inf when none);
    robot_fail: () index of the robot that diverged first (-1 when none); step: () steps
    taken (int32; the PRNG draws of step k use ``fold_in(key, k)``, so a resumed run
    draws what one long run draws); key: the run's PRNG key.
    """

    t: Array
    plant: Array
    cstate: Any
    status: Array
    t_fail: Array
    robot_fail: Array
    step: Array
    key: Array


class Trajectory(NamedTuple):
    """A recorded run. R records: one every ``record_every`` steps and the final state.

    t: (R,) [s]; plant: (R, N, 5) states; u_cmd: (R, N, 2) controller commands;
    u: (R, N, 2) inputs after the actuators (without d); d: (R, N, 2) disturbances;
    potential: (R,) F(z) of the true look-ahead points; aux: dict of (R, N, ...) controller
    diagnostics; cstate: the controller state at the end; status, t_fail, robot_fail: as in
    :class:`Carry`, at the end; n_valid: () number of leading records before divergence.
    A batch has a leading axis B on every field.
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
