"""phalanx.env beside VMAS: the same swarm, batch and steps (``python bench/run.py --only env``).

The swarm: N e-puck-sized differential-drive robots (body radius 0.035 m, top speed
0.129 m/s, turn rate 4.86 rad/s) asked for a hexagon, commanded in (v, omega), stepped at
dt = 0.05 s with 5 sub-steps, bodies colliding, each agent observing its own state and
every other robot's relative position and velocity and rewarded with minus the RMS shape
error and its overlap depth.

- phalanx: ``phalanx.env.make`` of that scenario with ``action="velocity"``: the unicycle
  with mass and inertia (8)-(9), the robot's PI velocity loop, wheel torques within the
  motors' speed-torque envelope, RK4 sub-steps; float32 (as VMAS) unless asked.
- VMAS: a scenario of ``DiffDrive`` agents (RK4 of the kinematic unicycle per step, then
  VMAS's force-based physics with collisions over ``substeps``), PyTorch on CPU, float32.

Both are stepped from Python one step per call (what a learning loop does); phalanx is
also timed with the whole rollout compiled (``lax.scan``).
"""

from __future__ import annotations

import time

import numpy as np

DT, SUBSTEPS, RADIUS, VMAX, WMAX = 0.05, 5, 0.035, 2 * np.pi * 0.0205, 4.86
HEX_R = 0.3


def start_poses(n: int) -> np.ndarray:
    """(n, 3) starts on a ring of radius 0.5 m, headings spread (no overlaps)."""
    a = 2 * np.pi * np.arange(n) / n
    return np.stack([0.5 * np.cos(a), 0.5 * np.sin(a), a + 1.0], 1)


def phalanx_env(n: int = 6, dtype: str = "float32"):
    """The phalanx environment of the swarm (a hexagon: n = 6)."""
    import phalanx.env
    from phalanx.config.scenario import scenario_from_dict

    s = scenario_from_dict({
        "name": "bench_env",
        "robots": {"count": n, "preset": "epuck", "poses": start_poses(n).tolist()},
        "formation": {"shape": "hexagon", "radius": HEX_R},
        "controller": {"kind": "kinematic", "limits": "epuck"},
        "actuators": {"wheels": True},
        "simulation": {"loop": "sampled", "dt": DT, "substeps": SUBSTEPS, "duration": 1000.0,
                       "dtype": dtype},
    })
    return phalanx.env.make(s, action="velocity")


def vmas_env(n: int, batch: int, seed: int = 0):
    """A VMAS environment of n DiffDrive agents in ``batch`` copies (CPU, float32)."""
    import torch
    import vmas
    from vmas.simulator.core import Agent, Sphere, World
    from vmas.simulator.dynamics.diff_drive import DiffDrive
    from vmas.simulator.scenario import BaseScenario

    poses = torch.tensor(start_poses(n), dtype=torch.float32)
    a = 2 * np.pi * np.arange(n) / n
    pts = np.stack([HEX_R * np.cos(a), HEX_R * np.sin(a)], 1)
    target = torch.tensor(np.linalg.norm(pts[:, None] - pts[None], axis=-1), dtype=torch.float32)
    iu = torch.triu_indices(n, n, 1)

    class Formation(BaseScenario):
        def make_world(self, batch_dim, device, **kwargs):
            world = World(batch_dim, device, dt=DT, substeps=SUBSTEPS)
            for i in range(n):
                world.add_agent(Agent(name=f"robot_{i}", collide=True, shape=Sphere(RADIUS),
                                      u_range=[VMAX, WMAX], dynamics=DiffDrive(world, "rk4")))
            self._shared = None
            return world

        def reset_world_at(self, env_index=None):
            for i, ag in enumerate(self.world.agents):
                if env_index is None:
                    ag.set_pos(poses[i, :2].expand(self.world.batch_dim, 2).clone(), None)
                    ag.set_rot(poses[i, 2:].expand(self.world.batch_dim, 1).clone(), None)
                else:
                    ag.set_pos(poses[i, :2].clone(), env_index)
                    ag.set_rot(poses[i, 2:].clone(), env_index)

        def _terms(self):
            pos = torch.stack([ag.state.pos for ag in self.world.agents], 1)  # (B, n, 2)
            d = torch.linalg.norm(pos[:, :, None] - pos[:, None], dim=-1)
            err = torch.sqrt(torch.mean((d[:, iu[0], iu[1]] - target[iu[0], iu[1]]) ** 2, 1))
            over = torch.clamp(2 * RADIUS - d, min=0)
            over = over - torch.diag_embed(torch.diagonal(over, dim1=1, dim2=2))
            return err, over.sum(-1)

        def reward(self, agent):
            if agent is self.world.agents[0]:
                self._shared = self._terms()
            err, over = self._shared
            i = self.world.agents.index(agent)
            return -DT * (err + 10.0 * over[:, i])

        def observation(self, agent):
            others = [o for o in self.world.agents if o is not agent]
            return torch.cat([agent.state.pos, agent.state.vel, torch.cos(agent.state.rot),
                              torch.sin(agent.state.rot), agent.state.ang_vel]
                             + [o.state.pos - agent.state.pos for o in others]
                             + [o.state.vel - agent.state.vel for o in others], dim=-1)

    return vmas.make_env(Formation(), num_envs=batch, device="cpu", continuous_actions=True,
                         seed=seed)


def actions(n: int, batch: int, steps: int, seed: int = 0) -> np.ndarray:
    """(steps, batch, n, 2) commands (v, omega) within the limits."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (steps, batch, n, 2)) * np.array([VMAX, WMAX])


def time_phalanx(env, acts: np.ndarray) -> float:
    """Seconds for len(acts) steps of a batch (acts (S, B, N, 2); B = 1: the single env's
    step), one compiled call per step from Python, the state and outputs packed as the
    Gymnasium and PettingZoo forms step (``env.compiled(..., packed=True)``). Each step's
    actions are a device array made before the clock starts (on the VMAS side: its list of
    per-agent tensors), so that neither side times the slicing of the action table."""
    import jax
    import jax.numpy as jnp

    p = env.default_params
    steps, b = acts.shape[:2]
    a = jnp.asarray(acts, env.dtype)
    key = jax.random.PRNGKey(0)
    if b == 1:
        a = a[:, 0]
    else:
        key = jax.random.split(key, b)
    per_step = list(a)
    reset, step, _, _ = env.compiled(p, batch=b > 1, packed=True)
    _, st = reset(key)
    jax.block_until_ready(step(key, st, per_step[0]))
    t0 = time.perf_counter()
    for k in range(steps):
        st, out = step(key, st, per_step[k])
    jax.block_until_ready(out)
    return time.perf_counter() - t0


def time_phalanx_scan(env, acts: np.ndarray) -> float:
    """Seconds for the same steps as one compiled rollout (``lax.scan``; compiled first)."""
    import jax
    import jax.numpy as jnp

    p = env.default_params
    steps, b = acts.shape[:2]
    a = jnp.asarray(acts, env.dtype)
    keys = jax.random.split(jax.random.PRNGKey(0), b)

    @jax.jit
    def roll(keys, a):
        _, st = jax.vmap(env.reset, in_axes=(0, None))(keys, p)

        def body(st, ak):
            _, st, r, _, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(keys, st, ak, p)
            return st, r

        return jax.lax.scan(body, st, a)[1]

    jax.block_until_ready(roll(keys, a))
    t0 = time.perf_counter()
    jax.block_until_ready(roll(keys, a))
    return time.perf_counter() - t0


def time_vector_env(env, acts: np.ndarray) -> float:
    """Seconds for len(acts) steps of the Gymnasium vector env (``phalanx.env.vector_env``:
    its actions checked, the step, the outputs on the host as NumPy arrays), acts (S, B, N,
    2); each step's actions a NumPy array made before the clock starts."""
    import phalanx.env

    steps, b = acts.shape[:2]
    venv = phalanx.env.vector_env(env, b)
    per_step = [np.ascontiguousarray(a, np.float32) for a in acts]
    venv.reset(seed=0)
    venv.step(per_step[0])
    t0 = time.perf_counter()
    for k in range(steps):
        venv.step(per_step[k])
    return time.perf_counter() - t0


def time_vmas(env, acts: np.ndarray) -> float:
    """Seconds for len(acts) steps of a VMAS environment (acts (S, B, N, 2))."""
    import torch

    a = torch.tensor(acts, dtype=torch.float32)
    n = acts.shape[2]
    per_step = [[a[k, :, i].contiguous() for i in range(n)] for k in range(acts.shape[0])]
    env.reset()
    env.step(per_step[0])
    t0 = time.perf_counter()
    for k in range(acts.shape[0]):
        env.step(per_step[k])
    return time.perf_counter() - t0
