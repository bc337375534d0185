"""Learning environments on the simulator: functional JAX, PettingZoo, Gymnasium.

The public API::

    env = phalanx.env.make(scenario, **options)            # functional, pure JAX
    obs, state = env.reset(key, params)                     # obs (N, D)
    obs, state, rewards, dones, info = env.step(key, state, actions, params)
    policy = phalanx.env.controller_policy(env)             # a phalanx controller as policy

    penv = phalanx.env.parallel_env(scenario, **options)    # PettingZoo ParallelEnv
    genv = phalanx.env.gym_env(scenario, **options)         # Gymnasium Env (one agent)
    venv = phalanx.env.vector_env(scenario, num_envs, **options)  # Gymnasium VectorEnv

Modules: ``core`` (the environment: observations, actions, rewards, episode end; see its
docstring for the layouts), ``options`` (the options and their defaults), ``policy``
(controllers as policies), ``wrappers`` (PettingZoo, Gymnasium; needs
``pip install 'phalanx[learn]'``), ``render`` (frames drawn as the animations draw them).
"""

import importlib

_PUBLIC = {
    "make": "phalanx.env.core",
    "FormationEnv": "phalanx.env.core",
    "EnvParams": "phalanx.env.core",
    "EnvState": "phalanx.env.core",
    "Weights": "phalanx.env.core",
    "EnvOptions": "phalanx.env.options",
    "EnvError": "phalanx.env.options",
    "ACTIONS": "phalanx.env.options",
    "controller_policy": "phalanx.env.policy",
    "ControllerPolicy": "phalanx.env.policy",
    "parallel_env": "phalanx.env.wrappers",
    "gym_env": "phalanx.env.wrappers",
    "vector_env": "phalanx.env.wrappers",
}


def __getattr__(name):
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'phalanx.env' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_PUBLIC))


__all__ = sorted(_PUBLIC)
