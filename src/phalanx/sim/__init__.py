"""The closed loop in time: one loop, stepped and run, batched, compiled.

The public API::

    carry = sim.init(system, plant0, key, cfg)        # the loop state at t = 0
    carry = sim.step(system, carry, cfg)              # one step (control period)
    carry, traj = sim.run(system, carry, cfg, steps)  # steps steps, recorded; resumable
    traj = sim.simulate(system, plant0, key, cfg)     # run(init(...), cfg.n_steps)[1]
    traj = sim.simulate_jit(system, plant0, key, cfg) # compiled and specialised
    traj = sim.simulate_batch(systems, plant0s, keys, cfg)  # a batch (vmap or lanes)

Modules: ``types`` (System, SimConfig, Carry, Trajectory, Features), ``field`` (the
closed-loop vector field and one step of one run), ``rk4``, ``loop`` (init, step, run:
the only time loop), ``batch`` (vmap and lanes layouts of that loop), ``compiled``
(jit with specialisation), ``_fast`` (XLA:CPU options, jaxpr rewrites, lanes: private).

On CPU, call :func:`configure_xla_cpu` once before any JAX computation for the fast path
(the command line does); importing phalanx changes no setting.
"""

from phalanx.sim._fast.xla import configure_xla_cpu
from phalanx.sim.batch import LANES_MIN_BATCH
from phalanx.sim.compiled import simulate_batch, simulate_jit
from phalanx.sim.loop import init, run, simulate, step, system_features
from phalanx.sim.rk4 import rk4_step
from phalanx.sim.types import (
    ALL_FEATURES,
    LOOPS,
    STAGES,
    STATUS_BOUND,
    STATUS_NAMES,
    STATUS_NONFINITE,
    STATUS_OK,
    Carry,
    Features,
    SimConfig,
    System,
    Trajectory,
)

__all__ = [
    "ALL_FEATURES", "LANES_MIN_BATCH", "LOOPS", "STAGES", "STATUS_BOUND", "STATUS_NAMES",
    "STATUS_NONFINITE", "STATUS_OK", "Carry", "Features", "SimConfig", "System",
    "Trajectory", "configure_xla_cpu", "init", "rk4_step", "run", "simulate",
    "simulate_batch", "simulate_jit", "step", "system_features",
]
