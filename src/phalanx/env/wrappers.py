"""PettingZoo and Gymnasium forms of an environment (``pip install 'phalanx[learn]'``).

- :func:`parallel_env`: a PettingZoo ``ParallelEnv``, one agent per robot
  (``robot_1`` ... ``robot_N``), observations (D,) and actions (2,) per agent.
- :func:`gym_env`: a Gymnasium ``Env`` with one centralised agent: observations (N, D),
  actions (N, 2), the reward the sum of the robots' rewards.
- :func:`vector_env`: a Gymnasium ``VectorEnv`` of ``num_envs`` such environments stepped
  together (one compiled ``jax.vmap`` of the step), reset in the same step where an episode
  ends (``info["final_obs"]`` holds its last observation).

The layouts, rewards and episode end are those of :mod:`phalanx.env.core`. An episode's
random inputs come from one key drawn at ``reset`` (from ``seed``): with the scenario's
seed and no start jitter the episode draws what ``phalanx.run`` of the scenario draws.

Actions given from Python are checked: a wrong shape, a non-finite value or a value
outside the action space is a ValueError (:class:`~phalanx.env.options.EnvError`) naming
the robot, the expected shape and the bounds; with ``clip_actions=True`` values outside the
space are clipped instead (as the functional step does). Render modes: ``rgb_array`` (the
frame as an (H, W, 3) uint8 array) and ``human`` (a window, where a display exists).
"""

from __future__ import annotations

import functools

import numpy as np

from phalanx.env.core import ACTION_NAMES, FormationEnv, make
from phalanx.env.options import EnvError
from phalanx.env.render import EpisodeRenderer, check_render_mode


def _need(module: str, what: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise EnvError(f"{what} needs {module.split('.')[0]}: pip install 'phalanx[learn]'"
                       ) from None


def _split_options(options: dict) -> tuple[dict, dict]:
    """(wrapper options, environment options)."""
    mine = {k: options.pop(k) for k in ("render_mode", "clip_actions", "render_size", "params")
            if k in options}
    return mine, options


def _env_of(scenario, env_opts: dict) -> FormationEnv:
    """The environment: made from a scenario with its options, or the one given."""
    if isinstance(scenario, FormationEnv):
        if env_opts:
            raise EnvError(f"options {', '.join(sorted(env_opts))} are the environment's: give "
                           "them to phalanx.env.make, or pass a scenario here")
        return scenario
    return make(scenario, **env_opts)


class _Episode:
    """One environment stepped from Python: the environment's compiled reset and step, the
    episode's key, the action checks, the frames."""

    def __init__(self, env: FormationEnv, params=None, *, clip_actions: bool = False,
                 render_mode: str | None = None, render_size: int = 480):
        self.env = env
        self.params = env.default_params if params is None else params
        self.clip_actions = bool(clip_actions)
        self.render_mode = check_render_mode(render_mode)
        self.low = np.asarray(self.params.action_low)
        self.high = np.asarray(self.params.action_high)
        self.renderer = EpisodeRenderer(env.built, size=render_size) if render_mode else None
        (self._reset, self._step, self._unpack_state,
         self._unpack_out) = env.compiled(self.params, packed=True)
        self.key = None
        self.state = None

    def reset(self, seed_key):
        import jax

        self.key = seed_key
        obs, self.state = self._reset(seed_key)
        if self.renderer is not None:
            self.renderer.reset()
            c = self.carry()
            self.renderer.record(float(c.t), np.asarray(c.plant), _potential(self.env, c.plant))
        return np.asarray(jax.device_get(obs))

    def carry(self):
        """The loop state now (:class:`~phalanx.sim.types.Carry`, NumPy arrays)."""
        import jax

        return self._unpack_state(jax.device_get(self.state)).carry

    def check(self, a: np.ndarray, who: str, shape: tuple, low, high) -> np.ndarray:
        names = ", ".join(ACTION_NAMES[self.env.action])
        a = np.asarray(a)
        if a.shape != shape:
            raise EnvError(f"action {who} has shape {a.shape}: give a {shape} array of "
                           f"({names}) per robot")
        if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
            raise EnvError(f"action {who} is not finite numbers ({a.ravel()[:4]} ...): give "
                           f"finite ({names})")
        if not self.clip_actions and (np.any(a < low) or np.any(a > high)):
            bad = np.argwhere((a < low) | (a > high))[0]
            idx = tuple(int(i) for i in bad)
            raise EnvError(
                f"action {who}{list(idx)} = {a[idx]:g} is outside the action space "
                f"[{np.broadcast_to(low, shape)[idx]:g}, {np.broadcast_to(high, shape)[idx]:g}]"
                ": give a value within it, or make the environment with clip_actions=True")
        return a

    def step(self, actions: np.ndarray):
        import jax

        if self.state is None:
            raise EnvError("step before reset: call reset() first")
        self.state, out = self._step(self.key, self.state, actions.astype(self.env.dtype))
        obs, r, d, info = self._unpack_out(jax.device_get(out))
        if self.renderer is not None:
            self.renderer.record(info["t"], self.carry().plant,
                                 info["potential"])
        return obs, r, d, info

    def render(self):
        if self.render_mode is None:
            return None
        frame = self.renderer.frame()
        if self.render_mode == "human":
            self.renderer.show(frame)
            return None
        return frame

    def close(self):
        if self.renderer is not None:
            self.renderer.close()


@functools.cache
def _potential_fn():
    import jax

    from phalanx.model.sensing import true_measurement

    return jax.jit(lambda system, plant: system.formation.potential(
        true_measurement(plant, system.robots.L).z))


def _potential(env: FormationEnv, plant) -> float:
    """F(z) [m^4] of the true look-ahead points of plant (N, 5)."""
    return float(_potential_fn()(env.default_params.system, plant))


def _key_of(rng: np.random.Generator):
    """A PRNG key from a NumPy generator (the episode's key)."""
    from phalanx.arrays import prng_key

    return prng_key(int(rng.integers(0, 2**63)))


def _seed_key(seed: int | None, rng: np.random.Generator | None, scenario_seed: int):
    """The key of an episode: the seed's, else the next of the generator, else (first reset
    without a seed) the scenario's seed."""
    from phalanx.arrays import prng_key

    if seed is not None:
        return prng_key(int(seed)), np.random.default_rng(int(seed) + 1)
    if rng is None:
        return prng_key(scenario_seed), np.random.default_rng(scenario_seed + 1)
    return _key_of(rng), rng


# --- PettingZoo ------------------------------------------------------------------------


def parallel_env(scenario, **options):
    """A PettingZoo ``ParallelEnv`` of a scenario.

    Parameters
    ----------
    scenario : str, Path, Scenario, BuiltRun or FormationEnv
    **options
        The environment's (:mod:`phalanx.env.options`; not with a FormationEnv), and
        ``render_mode`` (``"rgb_array"``, ``"human"`` or None), ``render_size`` [px],
        ``clip_actions``, ``params`` (an :class:`~phalanx.env.core.EnvParams` to use instead
        of the environment's default).
    """
    pz = _need("pettingzoo", "phalanx.env.parallel_env")
    spaces = _need("gymnasium.spaces", "phalanx.env.parallel_env")
    mine, env_opts = _split_options(dict(options))
    env = _env_of(scenario, env_opts)

    class FormationParallelEnv(pz.ParallelEnv):
        """Robots as agents; see :mod:`phalanx.env.wrappers`."""

        metadata = {"name": "phalanx_formation_v0", "render_modes": ["rgb_array", "human"],
                    "render_fps": 1.0 / env.dt, "is_parallelizable": True}

        def __init__(self):
            self.core = env
            self.episode = _Episode(env, **mine)
            self.render_mode = self.episode.render_mode
            self.possible_agents = [f"robot_{i + 1}" for i in range(env.n)]
            self.agents = []
            self._index = {a: i for i, a in enumerate(self.possible_agents)}
            dt = np.dtype(env.dtype)
            low, high = self.episode.low, self.episode.high
            self._obs_spaces = {a: spaces.Box(-np.inf, np.inf, (env.obs_dim,), dt)
                                for a in self.possible_agents}
            self._act_spaces = {a: spaces.Box(low[i].astype(dt), high[i].astype(dt), (2,), dt)
                                for a, i in self._index.items()}
            self._rng = None

        def observation_space(self, agent):
            return self._obs_spaces[agent]

        def action_space(self, agent):
            return self._act_spaces[agent]

        def reset(self, seed=None, options=None):
            key, self._rng = _seed_key(seed, self._rng, env.built.scenario.simulation.seed)
            obs = self.episode.reset(key)
            self.agents = list(self.possible_agents)
            return ({a: obs[i] for a, i in self._index.items()},
                    {a: {} for a in self.possible_agents})

        def step(self, actions):
            if not self.agents:
                raise EnvError("the episode is over: call reset() to start another")
            missing = [a for a in self.agents if a not in actions]
            if missing:
                raise EnvError(f"actions has no entry for {', '.join(missing)}: give an action "
                               "for every live agent")
            ep = self.episode
            a = np.stack([ep.check(actions[ag], f"for {ag}", (2,), ep.low[i], ep.high[i])
                          for ag, i in self._index.items()])
            obs, r, d, info = ep.step(a)
            term, trunc = bool(info["terminated"]), bool(info["truncated"])
            names = list(self.agents)
            infos = {ag: {"shape_error": float(info["shape_error"]),
                          "collision": float(info["collision"][i]),
                          "effort": float(info["effort"][i]),
                          "settled": bool(info["settled"]), "diverged": bool(info["diverged"])}
                     for ag, i in self._index.items() if ag in names}
            out = ({ag: obs[self._index[ag]] for ag in names},
                   {ag: float(r[self._index[ag]]) for ag in names},
                   {ag: term for ag in names}, {ag: trunc for ag in names}, infos)
            if term or trunc:
                self.agents = []
            return out

        def render(self):
            return self.episode.render()

        def close(self):
            self.episode.close()

        def state(self):
            """The global state: every robot's plant state (N, 5) flattened."""
            return self.episode.carry().plant.ravel()

    return FormationParallelEnv()


# --- Gymnasium --------------------------------------------------------------------------


@functools.cache
def _gym_classes():
    gym = _need("gymnasium", "phalanx.env.gym_env")
    from gymnasium import spaces

    class FormationGymEnv(gym.Env):
        """The whole swarm as one agent; see :mod:`phalanx.env.wrappers`."""

        metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 20}

        def __init__(self, env: FormationEnv, **mine):
            self.core = env
            self.episode = _Episode(env, **mine)
            self.render_mode = self.episode.render_mode
            self.metadata = dict(self.metadata, render_fps=1.0 / env.dt)
            dt = np.dtype(env.dtype)
            low, high = self.episode.low, self.episode.high
            self.observation_space = spaces.Box(-np.inf, np.inf, (env.n, env.obs_dim), dt)
            self.action_space = spaces.Box(low.astype(dt), high.astype(dt), (env.n, 2), dt)
            self._first = True

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            if seed is None and self._first:
                key = _seed_key(None, None, self.core.built.scenario.simulation.seed)[0]
            else:
                key = _key_of(self.np_random)
            self._first = False
            return self.episode.reset(key), {}

        def step(self, action):
            ep = self.episode
            a = ep.check(action, "", (self.core.n, 2), ep.low, ep.high)
            obs, r, d, info = ep.step(a)
            out_info = {"shape_error": float(info["shape_error"]),
                        "potential": float(info["potential"]),
                        "collision": np.asarray(info["collision"]),
                        "settled": bool(info["settled"]), "diverged": bool(info["diverged"]),
                        "t": float(info["t"])}
            return (obs, float(np.sum(r)), bool(info["terminated"]), bool(info["truncated"]),
                    out_info)

        def render(self):
            return self.episode.render()

        def close(self):
            self.episode.close()

    class FormationVectorEnv(gym.vector.VectorEnv):
        """``num_envs`` environments stepped together; see :mod:`phalanx.env.wrappers`."""

        metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP, "render_modes": []}

        def __init__(self, env: FormationEnv, num_envs: int, clip_actions: bool = False,
                     params=None):
            import jax

            if not (isinstance(num_envs, int) and num_envs >= 1):
                raise EnvError(f"num_envs = {num_envs!r}: give a whole number >= 1")
            self.core, self.num_envs, self.clip_actions = env, num_envs, bool(clip_actions)
            p = env.default_params if params is None else params
            dt = np.dtype(env.dtype)
            low, high = np.asarray(p.action_low), np.asarray(p.action_high)
            self.low, self.high = low, high
            self.single_observation_space = spaces.Box(-np.inf, np.inf, (env.n, env.obs_dim), dt)
            self.single_action_space = spaces.Box(low.astype(dt), high.astype(dt), (env.n, 2), dt)
            self.observation_space = gym.vector.utils.batch_space(
                self.single_observation_space, num_envs)
            self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)

            (self._reset, self._step, _, self._unpack_out) = env.compiled(
                p, batch=True, autoreset=True, packed=True)
            # (the next key, the environments' keys) in one compiled call: indexing a JAX
            # array from Python is an eager operation of its own
            self._split = jax.jit(lambda key: (lambda k: (k[0], k[1:]))(
                jax.random.split(key, num_envs + 1)))
            self._key = self._states = None

        def reset(self, *, seed=None, options=None):
            from phalanx.arrays import prng_key

            super().reset(seed=seed)
            self._key, keys = self._split(prng_key(int(self.np_random.integers(0, 2**63))))
            obs, self._states = self._reset(keys)
            return np.asarray(obs), {}

        def step(self, actions):
            import jax

            if self._states is None:
                raise EnvError("step before reset: call reset() first")
            a = np.asarray(actions)
            shape = (self.num_envs, self.core.n, 2)
            if a.shape != shape:
                raise EnvError(f"actions has shape {a.shape}: give a (num_envs, N, 2) = {shape} "
                               "array")
            if not np.all(np.isfinite(a)):
                raise EnvError("actions has non-finite entries: give finite numbers")
            if not self.clip_actions and (np.any(a < self.low) or np.any(a > self.high)):
                raise EnvError("actions has entries outside the action space "
                               "(single_action_space.low / .high): give values within it, or "
                               "make the environment with clip_actions=True")
            self._key, keys = self._split(self._key)
            self._states, out = self._step(keys, self._states, a.astype(self.core.dtype))
            obs, r, _, info = self._unpack_out(jax.device_get(out))
            r = np.sum(r, axis=1)
            term, trunc = np.asarray(info["terminated"]), np.asarray(info["truncated"])
            done = term | trunc
            out = {"shape_error": info["shape_error"], "_shape_error": np.ones_like(done),
                   "settled": info["settled"], "_settled": np.ones_like(done),
                   "final_obs": info["final_obs"], "_final_obs": done}
            return obs, r, term, trunc, out

    return FormationGymEnv, FormationVectorEnv


def gym_env(scenario, **options):
    """A Gymnasium ``Env`` of a scenario, the swarm as one centralised agent.

    Parameters
    ----------
    scenario : str, Path, Scenario, BuiltRun or FormationEnv
    **options
        As :func:`parallel_env`.
    """
    cls = _gym_classes()[0]
    mine, env_opts = _split_options(dict(options))
    env = _env_of(scenario, env_opts)
    return cls(env, **mine)


def vector_env(scenario, num_envs: int, **options):
    """A Gymnasium ``VectorEnv`` of ``num_envs`` environments of a scenario, batched with
    ``jax.vmap`` in one compiled step (options as :func:`gym_env`, without rendering)."""
    cls = _gym_classes()[1]
    mine, env_opts = _split_options(dict(options))
    if mine.get("render_mode") is not None:
        raise EnvError("vector_env renders nothing: drop render_mode (use gym_env to render)")
    env = _env_of(scenario, env_opts)
    return cls(env, num_envs, clip_actions=mine.get("clip_actions", False),
               params=mine.get("params"))
