"""The looped RK4 stages (SimConfig.stages = "looped", used for runs compiled to be run
once) are the same RK4 as the unrolled ones: exact on a linear system to fourth order,
and the same trajectories as the unrolled loop for the paper's examples."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phalanx.sim as sim
from phalanx.config.scenario import build, load_scenario
from phalanx.runner import once, simulate_built
from phalanx.sim import rk4


def test_looped_step_is_rk4_on_a_linear_system():
    """For y' = A y one RK4 step is y + h A y + (hA)^2/2 y + (hA)^3/6 y + (hA)^4/24 y;
    both forms give it to round-off, with a tree state of two leaves."""
    rng = np.random.default_rng(3)
    A = jnp.asarray(rng.normal(size=(4, 4)))
    B = jnp.asarray(rng.normal(size=(2, 2)))
    y = (jnp.asarray(rng.normal(size=4)), jnp.asarray(rng.normal(size=2)))
    h = jnp.asarray(0.07)

    def field(t, y):
        return (A @ y[0], B @ y[1] * (1.0 + 0.0 * t)), None

    def taylor(M, v):
        term, total = v, v
        for k in range(1, 5):
            term = h * M @ term / k
            total = total + term
        return total

    k1, _ = field(0.0, y)
    for step in (rk4.rk4_from_k1, rk4.rk4_from_k1_looped):
        got = jax.jit(lambda y, k1, f=step: f(field, 0.0, y, h, k1))(y, k1)
        np.testing.assert_allclose(got[0], taylor(A, y[0]), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(got[1], taylor(B, y[1]), rtol=1e-14, atol=1e-14)


def test_looped_stages_see_the_stage_times():
    """A time-dependent field y' = t^3 (exactly integrated by RK4): the stage times are
    t, t + h/2, t + h/2, t + h."""
    def field(t, y):
        return t**3 * jnp.ones_like(y), None

    t, h = 0.3, 0.2
    y = jnp.zeros(1)
    k1, _ = field(t, y)
    want = ((t + h) ** 4 - t**4) / 4
    for step in (rk4.rk4_from_k1, rk4.rk4_from_k1_looped):
        got = step(field, jnp.asarray(t), y, jnp.asarray(h), k1)
        np.testing.assert_allclose(got, [want], rtol=1e-14)


@pytest.mark.parametrize("name, seconds", [("example1", 5.0), ("example2", 1.0)])
def test_looped_runs_match_unrolled_runs(name, seconds):
    s = load_scenario(f"examples/paper/{name}.toml").model_copy(deep=True)
    s.simulation.duration = seconds
    built = build(s)
    a = sim.simulate_jit(built.system, built.plant0, built.key, built.cfg)
    b = sim.simulate_jit(built.system, built.plant0, built.key, once(built.cfg))
    assert built.cfg.stages == "unrolled" and once(built.cfg).stages == "looped"
    np.testing.assert_allclose(b.plant, a.plant, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.u_cmd, a.u_cmd, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(b.potential, a.potential, rtol=1e-9, atol=1e-18)
    for x, y in zip(jax.tree.leaves(b.cstate), jax.tree.leaves(a.cstate), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12)
    assert int(a.status) == int(b.status) == 0


def test_one_off_runs_compile_the_looped_stages():
    s = load_scenario("examples/paper/example1.toml").model_copy(deep=True)
    s.simulation.duration = 0.5
    built = build(s)
    traj, _ = simulate_built(built)
    run_cfg = once(built.cfg, 6)
    assert run_cfg.stages == "looped" and run_cfg.opt_level == 0  # a short run: quick compile
    ref = sim.simulate_jit(built.system, built.plant0, built.key, run_cfg)
    np.testing.assert_array_equal(traj.plant, ref.plant)  # the same executable
    unrolled = sim.simulate_jit(built.system, built.plant0, built.key, built.cfg)
    assert np.any(np.asarray(unrolled.plant) != np.asarray(traj.plant))  # (round-off apart)


def test_quick_compilation_is_for_short_runs_and_agrees_to_round_off():
    """once(cfg, robots) compiles at XLA's level 0 up to QUICK_COMPILE_WORK robot-steps
    (weighted by robots / 6), never over a level the config sets; the level-0 run equals
    the default-level run to round-off (Example II, 2 s: the adaptive controller)."""
    cfg = sim.SimConfig(dt=0.01, n_records=3000)
    assert once(cfg).opt_level is None  # no robot count: XLA's default
    assert once(cfg, 6).opt_level == 0  # 18,000
    assert once(cfg._replace(n_records=10_000), 6).opt_level == 0  # 60,000: the bound
    assert once(cfg._replace(n_records=10_001), 6).opt_level is None
    assert once(cfg, 20).opt_level is None  # 3000 * 20 * 20 / 6 = 200,000
    assert once(cfg._replace(opt_level=2), 6).opt_level == 2
    assert once(cfg._replace(substeps=5), 6).opt_level is None  # 90,000
    with pytest.raises(ValueError, match="opt_level=7"):
        cfg._replace(opt_level=7).check()
    s = load_scenario("examples/paper/example2.toml").model_copy(deep=True)
    s.simulation.duration = 2.0
    built = build(s)
    a = sim.simulate_jit(built.system, built.plant0, built.key, once(built.cfg))
    b = sim.simulate_jit(built.system, built.plant0, built.key, once(built.cfg, 6))
    assert once(built.cfg, 6).opt_level == 0
    assert np.any(np.asarray(a.plant) != np.asarray(b.plant))  # two programs ...
    np.testing.assert_allclose(b.plant, a.plant, rtol=0, atol=1e-12)  # ... one run
    for x, y in zip(jax.tree.leaves(b.cstate), jax.tree.leaves(a.cstate), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12)


def test_unknown_stages_are_refused():
    s = load_scenario("examples/paper/example1.toml")
    built = build(s)
    with pytest.raises(ValueError, match="stages='fused'"):
        sim.simulate(built.system, built.plant0, built.key, built.cfg._replace(stages="fused"))
