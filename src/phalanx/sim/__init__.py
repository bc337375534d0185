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
(jit with specialisation), ``_fast`` (XLA:CPU options, jaxpr rewrites, lanes, the
executable store: private).

On CPU, call :func:`configure_xla_cpu` once before any JAX computation for the fast path
(the command line does); importing phalanx changes no setting.
"""

import importlib

# the public names and their modules, imported on first use: ``import phalanx.sim._fast.xla``
# (what the command line does first) stays free of JAX
_PUBLIC = {
    "configure_xla_cpu": "phalanx.sim._fast.xla",
    "configure_executable_store": "phalanx.sim._fast.executables",
    "LANES_MIN_BATCH": "phalanx.sim.batch",
    "simulate_batch": "phalanx.sim.compiled",
    "simulate_jit": "phalanx.sim.compiled",
    "init": "phalanx.sim.loop",
    "run": "phalanx.sim.loop",
    "simulate": "phalanx.sim.loop",
    "step": "phalanx.sim.loop",
    "system_features": "phalanx.sim.loop",
    "rk4_step": "phalanx.sim.rk4",
    **{name: "phalanx.sim.types" for name in (
        "ALL_FEATURES", "LOOPS", "STAGES", "STATUS_BOUND", "STATUS_NAMES", "STATUS_NONFINITE",
        "STATUS_OK", "Carry", "Features", "SimConfig", "System", "Trajectory")},
}


def __getattr__(name):
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'phalanx.sim' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_PUBLIC))


__all__ = sorted(_PUBLIC)
