"""The learning environments (phalanx.env): the physics is phalanx.run's (the scenario's
controller as the policy reproduces its trajectory to round-off, with noise, disturbances,
failures, wheels, obstacles and the safety filter), observations hold what the robots measure
(the formation gradient is the potential's gradient), actions are clipped to the limits,
rewards and episode ends follow their definitions, bad input is one clear line, and the
PettingZoo and Gymnasium forms pass those libraries' API checkers."""

import json
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phalanx
import phalanx.env as penv
from phalanx.config.scenario import scenario_from_dict
from phalanx.env.core import overlaps, shape_error

ROOT = Path(__file__).resolve().parents[1]
EPUCK = ROOT / "examples/robots/epuck.toml"
ARENA = ROOT / "examples/safety/gritsbot_arena.toml"
POSES = [[0.6, -0.8, 0.3], [0.9, 0.4, 2.0], [-1.0, 0.9, -0.8], [-0.5, -0.2, 1.2],
         [0.1, 0.9, -2.5], [-0.7, -0.9, 0.5]]

# feedback linearization in the sampled loop, with everything random a scenario can have:
# measurement noise, a white disturbance, a failed robot, saturated actuators
FL_NOISY = {
    "name": "fl_noisy",
    "robots": {"count": 6, "preset": "gritsbot", "poses": POSES},
    "formation": {"shape": "hexagon", "radius": 0.4},
    "controller": {"kind": "feedback_linearization", "error_start": "zero",
                   "limits": "gritsbot", "gradient_limit": "auto", "anti_windup": True},
    "sensing": {"snr_db": 40.0},
    "failures": [{"robot": 3, "time": 2.0}],
    "disturbances": [{"kind": "random", "force": 0.001, "torque": 1e-5}],
    "actuators": {"force_limit": 0.5, "torque_limit": 0.005},
    "simulation": {"loop": "sampled", "dt": 0.02, "substeps": 2, "duration": 4.0, "seed": 3},
}


@pytest.fixture(scope="module")
def epuck():
    """E-pucks (wheel motors' envelope, kinematic loop) with velocity actions."""
    return penv.make(EPUCK, action="velocity", max_steps=120)


@pytest.fixture(scope="module")
def arena():
    """GRITSbots past obstacles in an arena, kinematic safety filter, wheel-speed actions."""
    return penv.make(ARENA, action="wheels")


@pytest.fixture(scope="module")
def fl():
    """Feedback linearization, force actions, noise, disturbance, failure, saturation."""
    return penv.make(scenario_from_dict(FL_NOISY))


def _rollout(env, steps, params=None):
    """The scenario's controller as the policy from reset, the scenario's key at every step:
    (plants (steps + 1, N, 5), clipped actions (steps, N, 2))."""
    policy = penv.controller_policy(env)
    key = env.built.key
    p = env.default_params if params is None else params
    act = jax.jit(policy.act)
    _, st = env.jit_reset(key, p)
    ps = jax.jit(policy.init)(st, p)
    plants, acts = [np.asarray(st.carry.plant)], []
    for _ in range(steps):
        a, ps = act(st, ps, p)
        _, st, _, _, info = env.jit_step(key, st, a, p)
        plants.append(np.asarray(st.carry.plant))
        acts.append(np.asarray(info["actions"]))
    return np.stack(plants), np.stack(acts)


def _run_plants(scenario):
    ds = phalanx.run(scenario).dataset
    return np.stack([ds[v].values for v in ("x", "y", "theta", "v", "omega")], -1)


@pytest.mark.parametrize("name,steps", [("epuck", 800), ("arena", 300)])
def test_controller_policy_reproduces_run(name, steps, request):
    """Kinematic scenarios through the velocity and wheel-speed spaces and the robot's
    low-level loop (e-pucks: the wheel motors' envelope; GRITSbots: obstacles, arena and the
    kinematic safety filter): phalanx.run's records to round-off."""
    env = request.getfixturevalue(name)
    s = env.built.scenario
    plants, acts = _rollout(env, steps)
    ref = _run_plants(s)
    every = s.simulation.record_every
    mine = plants[::every]
    n = min(len(mine), len(ref))
    assert n > 50
    np.testing.assert_allclose(mine[:n], ref[:n], rtol=0, atol=1e-9)
    assert np.ptp(ref[:n, :, 0]) > 0.1  # the robots moved
    lo, hi = env.action_bounds
    assert np.all(acts >= lo) and np.all(acts <= hi)


def test_controller_policy_reproduces_run_with_noise_and_failures(fl):
    """Force actions, the controller's own state advanced by the policy; noise, the white
    disturbance and the failure drawn as phalanx.run draws them (one key for all steps)."""
    s = fl.built.scenario
    plants, acts = _rollout(fl, s.simulation.n_steps)
    ref = _run_plants(s)
    np.testing.assert_allclose(plants, ref, rtol=0, atol=1e-9)
    # robot 3 failed at 2 s: held still from then on
    k = int(round(2.0 / s.simulation.dt)) + 1
    assert np.ptp(ref[k:, 2, :3], axis=0).max() == 0.0
    # the torque limit was reached, and the actions were clipped to it
    assert np.isclose(np.abs(acts[:, :, 1]).max(), 0.005)
    # another key: other noise
    p = fl.default_params
    _, st1 = fl.jit_reset(fl.built.key, p)
    _, st2 = fl.jit_reset(jax.random.PRNGKey(99), p)
    assert not np.allclose(st1.meas.z, st2.meas.z)


def test_observation_layout_and_gradient(epuck):
    """Observations hold the measurement (noise-free here), f is the potential's gradient
    (autodiff), f' its rate along the motion, and the neighbours' relative states."""
    env = epuck
    p = env.default_params
    _, st = env.jit_reset(jax.random.PRNGKey(0), p)
    lay = env.observation_layout()
    a = jnp.tile(jnp.array([[0.05, 0.3]]), (6, 1))
    obs, st, *_ = env.jit_step(jax.random.PRNGKey(0), st, a, p)
    obs = np.asarray(obs)
    assert obs.shape == (6, env.obs_dim) == (6, 12 + 4 * 5)
    m = st.meas
    np.testing.assert_allclose(obs[:, lay["z"]], m.z)
    np.testing.assert_allclose(obs[:, lay["heading"]], np.c_[np.cos(m.theta), np.sin(m.theta)])
    np.testing.assert_allclose(obs[:, lay["velocity"]], np.c_[m.v, m.omega])
    form = p.system.formation
    grad = jax.jit(jax.grad(form.potential))
    np.testing.assert_allclose(obs[:, lay["f"]], grad(m.z), rtol=1e-10, atol=1e-12)
    _, fdot = jax.jit(lambda z, v: jax.jvp(jax.grad(form.potential), (z,), (v,)))(m.z, m.zdot)
    np.testing.assert_allclose(obs[:, lay["fdot"]], fdot, rtol=1e-9, atol=1e-12)
    # neighbour 0 of robot 1 is robot 2, neighbour 0 of robot 2 is robot 1
    np.testing.assert_allclose(obs[0, lay["neighbor_0"]][:2], m.z[1] - m.z[0])
    np.testing.assert_allclose(obs[1, lay["neighbor_0"]][:2], m.z[0] - m.z[1])
    np.testing.assert_allclose(obs[0, lay["neighbor_0"]][2:], m.zdot[1] - m.zdot[0])


def test_nearest_neighbours_are_sorted():
    env = penv.make(EPUCK, neighbors=3)
    obs, st = env.jit_reset(jax.random.PRNGKey(0), env.default_params)
    assert obs.shape == (6, 12 + 12)
    z = np.asarray(st.meas.z)
    for i in range(6):
        rel = np.asarray(obs[i, 12:]).reshape(3, 4)[:, :2]
        d = np.linalg.norm(rel, axis=1)
        assert np.all(np.diff(d) >= 0)
        others = np.sort(np.linalg.norm(np.delete(z, i, 0) - z[i], axis=1))
        np.testing.assert_allclose(d, others[:3])


def test_jit_and_vmap_match_single_steps(epuck):
    """A batch (vmap over keys and states, params shared) steps each member as a single
    environment does; start jitter draws different starts within its bounds."""
    env = epuck
    p = env.default_params._replace(start_jitter=jnp.asarray(np.array([0.05, 0.05, 0.2])))
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    reset_b, step_b = env.compiled(p, batch=True)
    _, st_b = reset_b(keys)
    start = np.asarray(st_b.carry.plant)
    dev = start[:, :, :3] - np.asarray(p.plant0)[None, :, :3]
    assert np.all(np.abs(dev[..., :2]) <= 0.05) and np.all(np.abs(dev[..., 2]) <= 0.2)
    assert np.abs(start[0] - start[1]).max() > 1e-3
    acts = jnp.asarray(np.stack([np.full((6, 2), 0.02 * (b + 1)) for b in range(3)]))
    out_b = step_b(keys, st_b, acts)
    for b in range(3):
        _, st = env.jit_reset(keys[b], p)
        np.testing.assert_allclose(st.carry.plant, start[b], rtol=0, atol=1e-15)
        out = env.jit_step(keys[b], st, acts[b], p)
        np.testing.assert_allclose(out_b[0][b], out[0], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(out_b[2][b], out[2], rtol=1e-12, atol=1e-14)


def test_actions_are_clipped_to_the_limits(epuck, fl):
    env = epuck
    p = env.default_params
    lo, hi = env.action_bounds
    np.testing.assert_allclose(hi[:, 0], 2.0 * np.pi * 0.0205)  # the e-puck's top speed
    _, st = env.jit_reset(jax.random.PRNGKey(0), p)
    big = jnp.tile(jnp.array([[5.0, -40.0]]), (6, 1))
    at = jnp.asarray(np.c_[hi[:, 0], lo[:, 1]])
    _, s1, _, _, i1 = env.jit_step(jax.random.PRNGKey(0), st, big, p)
    _, s2, _, _, i2 = env.jit_step(jax.random.PRNGKey(0), st, at, p)
    np.testing.assert_array_equal(i1["actions"], at)
    np.testing.assert_array_equal(s1.carry.plant, s2.carry.plant)
    # force actions: the actuators' limits of the scenario
    np.testing.assert_allclose(fl.action_bounds[1], np.tile([0.5, 0.005], (6, 1)))
    _, fst = fl.jit_reset(jax.random.PRNGKey(0), fl.default_params)
    _, _, _, _, info = fl.jit_step(jax.random.PRNGKey(0), fst, jnp.asarray(np.full((6, 2), 3.0)),
                                   fl.default_params)
    np.testing.assert_allclose(info["u"], np.tile([0.5, 0.005], (6, 1)))


def _quiet(fl, **changes):
    """fl's params without noise, disturbance or failure (the same compiled step)."""
    p = fl.default_params
    sys_ = p.system._replace(
        sensing=p.system.sensing._replace(noise_scale=jnp.asarray(np.zeros(()))),
        disturbance=p.system.disturbance._replace(std=jnp.asarray(np.zeros((6, 2)))),
        failures=p.system.failures._replace(fail_time=jnp.asarray(np.full(6, np.inf))))
    return p._replace(system=sys_, **changes)


def test_rewards_and_episode_end(fl, monkeypatch):
    """At the target formation, at rest: shape error 0, settled on the first step. A time
    limit truncates; the reward is its formula; overlap depths and shape errors by hand."""
    w = penv.Weights(*(jnp.asarray(np.float64(x)) for x in (2.0, 5.0, 0.1)))
    p = _quiet(fl, max_steps=jnp.asarray(np.int32(3)), weights=w)
    L = np.asarray(p.system.robots.L)
    plant0 = np.zeros((6, 5))
    plant0[:, :2] = np.asarray(fl.built.target_points) - L[:, None] * np.array([1.0, 0.0])
    p0 = p._replace(plant0=jnp.asarray(plant0))  # heading 0: z = r + (L, 0) on the target
    key = jax.random.PRNGKey(0)
    _, st = fl.jit_reset(key, p0)
    _, st, r, dones, info = fl.jit_step(key, st, jnp.zeros((6, 2)), p0)
    assert float(info["shape_error"]) < 1e-12 and bool(info["settled"])
    assert bool(info["terminated"]) and not bool(info["truncated"]) and np.all(dones)
    np.testing.assert_allclose(r, 0.0, atol=1e-14)
    _, st = fl.jit_reset(key, p)
    for k in range(3):
        _, st, r, dones, info = fl.jit_step(key, st, jnp.asarray(np.full((6, 2), 0.01)), p)
        assert bool(info["truncated"]) == (k == 2) and not bool(info["terminated"])
    e, effort = float(info["shape_error"]), np.asarray(info["effort"])
    np.testing.assert_allclose(effort, 0.01**2 + 0.005**2)  # tau clipped to 0.005 N m
    np.testing.assert_allclose(info["collision"], 0.0)
    np.testing.assert_allclose(r, -fl.dt * (2.0 * e + 0.1 * effort), rtol=1e-12)
    # overlap depths: two bodies 0.02 into each other; one 0.05 into a disc and a wall
    depth = overlaps(jnp.array([[0.0, 0.0], [0.08, 0.0], [5.0, 5.0]]),
                     jnp.array([0.05, 0.05, 0.1]), jnp.array([[5.0, 5.15, 0.1]]),
                     jnp.zeros((0, 3, 2)), jnp.array([-1.0, 5.05, -1.0, 10.0]))
    np.testing.assert_allclose(depth, [0.02, 0.02, 0.05 + 0.05], atol=1e-15)
    # a crowded swarm: the pair-by-pair form (small swarms) and the (N, N) form (large ones)
    # give the brute-force sums
    rng = np.random.default_rng(5)
    pos, rad = rng.uniform(0.0, 0.6, (10, 2)), rng.uniform(0.03, 0.1, 10)
    want = [sum(max(rad[i] + rad[j] - np.hypot(*(pos[i] - pos[j])), 0.0)
                for j in range(10) if j != i) for i in range(10)]
    assert np.count_nonzero(want) >= 5
    args = (jnp.asarray(pos), jnp.asarray(rad), jnp.zeros((0, 3)), jnp.zeros((0, 3, 2)),
            jnp.array([-10.0, 10.0, -10.0, 10.0]))
    for pair_sums in (16, 0):
        monkeypatch.setattr("phalanx.env.core._PAIR_SUMS", pair_sums)
        np.testing.assert_allclose(overlaps(*args), want, rtol=1e-13, atol=1e-16)
    err = shape_error(jnp.array([[0.0, 0.0], [1.1, 0.0]]), jnp.array([0]), jnp.array([1]),
                      jnp.array([1.0]))
    np.testing.assert_allclose(err, 0.1)


def test_rewards_written_pair_by_pair_equal_the_general_forms(fl, monkeypatch):
    """With the params fixed, the shape error and the potential are written pair by pair:
    equal to :func:`shape_error` and the formation's own potential (a sparse graph with
    global terms), and used only where the params are concrete and the swarm small."""
    from phalanx.env.core import _fixed_terms, _potential_unrolled, _shape_error_unrolled
    from phalanx.model.formations import PolynomialFormation

    rng = np.random.default_rng(11)
    n = 7
    w = np.triu(rng.uniform(0.5, 2.0, (n, n)) * (rng.uniform(size=(n, n)) < 0.6), 1)
    w = w + w.T
    d = np.triu(rng.uniform(0.2, 1.5, (n, n)), 1)
    d = d + d.T
    kappa = np.where(np.arange(n) % 3 == 0, 0.7, 0.0)
    c = rng.uniform(0.1, 1.0, n)
    form = PolynomialFormation(*(jnp.asarray(x) for x in (d, w, kappa, c, np.sqrt(d))))
    z = jnp.asarray(rng.normal(size=(n, 2)))
    want = form.potential(z)
    np.testing.assert_allclose(_potential_unrolled(z, w, d, kappa, c), want, rtol=1e-13)
    i, j = np.nonzero(np.triu(w > 0, 1))
    t = rng.uniform(0.2, 1.0, i.size)
    np.testing.assert_allclose(
        _shape_error_unrolled(z, i.tolist(), j.tolist(), t.tolist()),
        shape_error(z, jnp.asarray(i), jnp.asarray(j), jnp.asarray(t)), rtol=1e-13)
    pairs, coefficients = _fixed_terms(fl.default_params)
    assert len(pairs[0]) == 15 and coefficients[0].shape == (6, 6)
    traced = []
    jax.jit(lambda p: traced.append(_fixed_terms(p)) or 0.0)(fl.default_params)
    assert traced == [(None, None)]  # params as arguments: the general forms
    monkeypatch.setattr("phalanx.env.core._PAIR_SUMS", 5)
    assert _fixed_terms(fl.default_params) == (None, None)


def test_divergence_ends_the_episode(fl):
    inf = jnp.asarray(np.full(6, np.inf))
    p = _quiet(fl, action_high=jnp.asarray(np.full((6, 2), np.inf)))
    p = p._replace(system=p.system._replace(
        actuators=p.system.actuators._replace(force_limit=inf, torque_limit=inf)))
    _, st = fl.jit_reset(jax.random.PRNGKey(0), p)
    _, st, _, dones, info = fl.jit_step(jax.random.PRNGKey(0), st,
                                        jnp.tile(jnp.array([[1e9, 0.0]]), (6, 1)), p)
    assert bool(info["diverged"]) and bool(info["terminated"]) and np.all(dones)
    np.testing.assert_array_equal(st.carry.plant, p.plant0)  # frozen at the last good state


def test_bad_input_is_one_clear_line(epuck, fl):
    _, st = epuck.jit_reset(jax.random.PRNGKey(0), epuck.default_params)
    with pytest.raises(ValueError, match=r"shape \(6,\): give an \(N, 2\) = \(6, 2\) array"):
        epuck.step(jax.random.PRNGKey(0), st, jnp.zeros(6))
    for opts, pattern in [({"action": "torque"}, "action"), ({"neighbors": 9}, "neighbors = 9"),
                          ({"weights": {"formation": -1.0}}, "weights.formation"),
                          ({"speed": 1.0}, "unknown key 'speed'")]:
        with pytest.raises(ValueError, match=pattern) as e:
            penv.make(epuck.built, **opts)
        assert "\n" not in str(e.value)
    paper = dict(FL_NOISY, robots={"count": 6, "poses": POSES})
    with pytest.raises(ValueError, match="robot 1 .*preset 'paper'.* has none"):
        penv.make(scenario_from_dict(paper), action="wheels")
    with pytest.raises(ValueError, match="commands \\(F, tau\\), not velocities"):
        penv.controller_policy(penv.make(fl.built, action="velocity"))
    with pytest.raises(ValueError, match="give them to phalanx.env.make"):
        penv.gym_env(epuck, action="force")


def test_import_is_light():
    code = ("import sys, phalanx, phalanx.env, phalanx.env.core\n"
            "bad = [m for m in ('gymnasium', 'pettingzoo', 'torch') if m in sys.modules]\n"
            "assert not bad, bad\n"
            "import jax; assert not jax.config.jax_enable_x64\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


# --- PettingZoo and Gymnasium --------------------------------------------------------------


def test_pettingzoo_parallel_api(epuck):
    pytest.importorskip("pettingzoo")
    from pettingzoo.test import parallel_api_test

    env = penv.parallel_env(epuck)
    parallel_api_test(env, num_cycles=150)
    obs, infos = env.reset(seed=1)
    assert set(obs) == {f"robot_{i}" for i in range(1, 7)}
    assert obs["robot_1"].shape == env.observation_space("robot_1").shape == (32,)
    with pytest.raises(ValueError, match=r"for robot_2 has shape \(3,\): give a \(2,\) array"):
        env.step({a: np.zeros(3 if a == "robot_2" else 2) for a in env.agents})
    with pytest.raises(ValueError, match=r"for robot_1\[0\] = 1 is outside the action space"):
        env.step({a: np.array([1.0, 0.0]) for a in env.agents})
    with pytest.raises(ValueError, match="no entry for robot_6"):
        env.step({a: np.zeros(2) for a in env.agents[:5]})
    with pytest.raises(ValueError, match="not finite"):
        env.step({a: np.array([np.nan, 0.0]) for a in env.agents})
    clipped = penv.parallel_env(epuck, clip_actions=True)
    clipped.reset(seed=0)
    _, rew, *_ = clipped.step({a: np.array([1.0, 0.0]) for a in clipped.agents})
    assert all(np.isfinite(v) for v in rew.values())


def test_gymnasium_check_env_and_render(arena):
    pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    env = penv.gym_env(arena, render_mode="rgb_array", render_size=320)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker's advice on unbounded observations
        check_env(env, skip_render_check=False)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (6, 32)
    obs, rew, term, trunc, info = env.step(np.zeros((6, 2)))
    assert isinstance(rew, float) and rew < 0 and not term and not trunc
    frame = env.render()
    assert frame.shape == (320, 320, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 20  # drawn, not blank
    with pytest.raises(ValueError, match=r"shape \(2,\): give a \(6, 2\) array"):
        env.step(np.zeros(2))
    env.close()


def test_human_render_needs_a_display(monkeypatch, epuck):
    pytest.importorskip("gymnasium")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ValueError, match="needs a display"):
        penv.gym_env(epuck, render_mode="human")


def test_vector_env_resets_where_episodes_end(epuck):
    pytest.importorskip("gymnasium")
    p = epuck.default_params._replace(max_steps=jnp.asarray(np.int32(4)))
    venv = penv.vector_env(epuck, 3, params=p)
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (3, 6, 32)
    first = obs.copy()
    for _ in range(4):
        obs, rew, term, trunc, info = venv.step(np.full((3, 6, 2), 0.05))
        assert rew.shape == (3,)
    assert np.all(trunc) and np.all(info["_final_obs"])
    np.testing.assert_allclose(obs, first)  # reset: the scenario's start again (no jitter)
    assert not np.allclose(info["final_obs"], first)
    with pytest.raises(ValueError, match=r"\(num_envs, N, 2\) = \(3, 6, 2\)"):
        venv.step(np.zeros((6, 2)))


def test_readme_section_runs(capsys):
    text = (ROOT / "README.md").read_text()
    section = text.split("## Learning environments", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.DOTALL)
    assert blocks
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        for i, code in enumerate(blocks):
            exec(compile(code, f"README learning block {i + 1}", "exec"), {"__name__": "readme"})  # noqa: S102
    finally:
        os.chdir(cwd)
    assert "return" in capsys.readouterr().out


def test_packed_calls_give_the_plain_calls_states_and_outputs(epuck):
    """``compiled(..., packed=True)``: the state and outputs through a few flat arrays are
    the plain step's, bit for bit, single and batched; the Packer round-trips any tree."""
    from phalanx.env.packed import Packer

    tree = {"a": np.arange(6.0).reshape(2, 3), "b": (np.int32(4), np.zeros(0)),
            "c": np.array([True, False])}
    pk = Packer(tree)
    assert len(pk.pack(tree)) == 3  # float64, int32, bool
    back = pk.unpack(pk.pack(tree))
    for x, y in zip(jax.tree.leaves(back), jax.tree.leaves(tree), strict=True):
        np.testing.assert_array_equal(np.asarray(x), y)
        assert np.asarray(x).dtype == np.asarray(y).dtype
    # at most 64 bytes an array: the (5, 7) leaf goes in row blocks, the pieces fill arrays
    tree = {"a": np.arange(35.0).reshape(5, 7), "b": np.arange(3.0), "c": np.float64(2.0),
            "d": np.arange(12, dtype=np.int32).reshape(3, 4)}
    pk = Packer(tree, max_bytes=64)
    packed = pk.pack(tree)
    assert all(x.size * x.dtype.itemsize <= 64 for x in packed) and len(packed) == 7
    for arrays in (packed, tuple(np.asarray(x) for x in packed),
                   tuple(jnp.stack([x, x]) for x in packed)):  # JAX, NumPy, a leading axis
        back = pk.unpack(arrays)
        for x, y in zip(jax.tree.leaves(back), jax.tree.leaves(tree), strict=True):
            lead = np.asarray(x).shape[:np.ndim(x) - np.ndim(y)]
            np.testing.assert_array_equal(np.asarray(x), np.broadcast_to(y, lead + np.shape(y)))
    p = epuck.default_params
    a = jnp.asarray(np.full((6, 2), 0.01), epuck.dtype)
    # a single environment on CPU: every array in and out at most 512 bytes
    preset, pstep, _, _ = epuck.compiled(p, packed=True)
    _, pst = preset(jax.random.PRNGKey(2))
    for x in jax.tree.leaves((pst, pstep(jax.random.PRNGKey(2), pst, a))):
        assert x.size * x.dtype.itemsize <= 512
    # batched (3 runs with vmap, 8 on lanes), the packed arrays hold the batch last
    for batch, B in ((False, 0), (True, 3), (True, 8)):
        key = jax.random.split(jax.random.PRNGKey(2), B) if batch else jax.random.PRNGKey(2)
        acts = jnp.broadcast_to(a, (B, 6, 2)) if batch else a
        # (a params object of its own for B = 8: the compiled functions are cached per
        # params object, and other tests check what a fresh batch of 8 caches)
        pb = p._replace() if B == 8 else p
        reset, step = epuck.compiled(pb, batch=batch)
        preset, pstep, unpack_state, unpack_out = epuck.compiled(pb, batch=batch, packed=True)
        _, st = reset(key)
        obs0, pst = preset(key)
        for _ in range(3):
            obs, st, r, d, info = step(key, st, acts)
            pst, out = pstep(key, pst, acts)
        if batch:
            assert all(x.shape[-1] == B for x in jax.tree.leaves((pst, out)))
            assert pstep.layout(B) == ("lanes" if B >= 8 else "vmap")
        pobs, pr, pd, pinfo = unpack_out(jax.device_get(out))
        for x, y in zip(jax.tree.leaves((obs, r, d, info, st)),
                        jax.tree.leaves((pobs, pr, pd, pinfo, unpack_state(pst))), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# the plain step on lanes is also checked by the two-device test below (default run)
@pytest.mark.parametrize("autoreset", [pytest.param(False, marks=pytest.mark.slow), True])
def test_batches_of_eight_or_more_step_on_lanes_as_vmap_does(fl, autoreset):
    """A compiled batch of 8 or more environments steps on lanes (the members on the
    minor axis inside: noise, the white disturbance, the failure and the automatic reset's
    draws included) with the states and outputs of ``jax.vmap(env.step)`` to round-off; a
    smaller batch runs with vmap."""
    env = fl
    inf = jnp.asarray(np.full(6, np.inf))
    p = env.default_params._replace(start_jitter=jnp.asarray(np.array([0.05, 0.05, 0.2])),
                                    max_steps=jnp.asarray(3, jnp.int32),
                                    action_high=jnp.asarray(np.full((6, 2), np.inf)))
    p = p._replace(system=p.system._replace(  # no limits: member 0 diverges at step 1
        actuators=p.system.actuators._replace(force_limit=inf, torque_limit=inf)))
    B = 8
    keys = jax.random.split(jax.random.PRNGKey(4), B)
    reset, step = env.compiled(p, batch=True, autoreset=autoreset)
    plain = env.step_autoreset if autoreset else env.step
    ref = jax.jit(jax.vmap(lambda k, s, a: plain(k, s, a, p)))
    _, st = reset(keys)
    st_ref = st
    rng = np.random.default_rng(5)
    for k in range(5):  # episodes of 3 steps: the automatic reset happens
        acts = rng.uniform(-0.4, 0.4, (B, env.n, 2)) * np.array([1.0, 0.01])
        if k == 1:
            acts[0] = [1e9, 0.0]
        acts = jnp.asarray(acts)
        ks = jax.vmap(jax.random.fold_in, (0, None))(keys, k)
        obs, st, r, d, info = step(ks, st, acts)
        want = ref(ks, st_ref, acts)
        st_ref = want[1]
        # the step's check of the new state (its details only when some member fails)
        np.testing.assert_array_equal(info["diverged"], np.arange(B) == 0 if k == 1 else False)
        for got, exp in zip(jax.tree.leaves((obs, st, r, d, info)), jax.tree.leaves(want),
                            strict=True):
            np.testing.assert_allclose(np.asarray(got), np.asarray(exp), rtol=1e-9,
                                       atol=1e-12)
    assert step.layout(B) == "lanes"
    if autoreset:  # the episodes ended at max_steps and started again
        assert np.asarray(st.carry.step).max() <= 3
    step(keys[:3], jax.tree.map(lambda x: x[:3], st), acts[:3])
    assert step.layout(3) == "vmap"


TWO_DEVICES = r"""
import json, sys
import phalanx.sim as sim
sim.configure_xla_cpu(devices=2)
import jax, jax.numpy as jnp, numpy as np
import phalanx.env as penv
env = penv.make(sys.argv[1], action="velocity")
p = env.default_params._replace(start_jitter=jnp.asarray(np.array([0.05, 0.05, 0.2])))
keys = jax.random.split(jax.random.PRNGKey(3), 16)
reset, step = env.compiled(p, batch=True)
ref = jax.jit(jax.vmap(lambda k, s, a: env.step(k, s, a, p)))
_, st = reset(keys)
st_ref, err = st, 0.0
acts = jnp.asarray(np.random.default_rng(1).uniform(-0.05, 0.05, (16, env.n, 2)), env.dtype)
for _ in range(3):
    obs, st, r, d, info = step(keys, st, acts)
    want = ref(keys, st_ref, acts)
    st_ref = want[1]
    for g, w in zip(jax.tree.leaves((obs, st, r)), jax.tree.leaves(want[:3])):
        g, w = np.asarray(g, float), np.asarray(w, float)
        ok = np.isfinite(w)
        assert np.array_equal(ok, np.isfinite(g))
        err = max(err, float(np.max(np.abs(g[ok] - w[ok]), initial=0.0)))
moved = np.abs(np.asarray(st.carry.plant) - np.asarray(reset(keys)[1].carry.plant)).max()
print(json.dumps({"devices": len(jax.devices()), "layout": step.layout(16),
                  "parts": len(obs.sharding.device_set), "err": err, "moved": float(moved)}))
"""


def test_batched_steps_split_over_two_cpu_devices():
    """In a process with two CPU devices, a batch of 16 environments steps on lanes in two
    parts of 8, one per device, with vmap's states and outputs to round-off."""
    r = subprocess.run([sys.executable, "-c", TWO_DEVICES, str(EPUCK)], capture_output=True,
                       text=True, cwd=ROOT, check=False,
                       env={k: v for k, v in os.environ.items() if k != "XLA_FLAGS"})
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["devices"] == 2 and res["layout"] == "lanes" and res["parts"] == 2
    assert res["err"] < 1e-9
    assert res["moved"] > 1e-4  # the robots moved


def test_a_batch_of_wrong_actions_is_one_clear_error(epuck):
    """Actions of the wrong shape in a compiled batch of 8 get the step's own message
    (naming the expected shape), not an error from inside the lanes program."""
    reset, step = epuck.compiled(epuck.default_params, batch=True)
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    _, st = reset(keys)
    for bad in (jnp.zeros((8, 6, 3)), jnp.zeros((8, 5, 2))):
        with pytest.raises(ValueError, match=r"give an \(N, 2\) = \(6, 2\) array"):
            step(keys, st, bad)
    assert step.layout(8) is None  # nothing was cached for the bad calls
