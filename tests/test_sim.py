"""The loop's public API: init, step, run; resuming, batching, differentiating.

Checks: a run of 3000 steps ends where three runs of 1000 from the returned carries end
(with measurement noise: the draws follow the step index); ``step`` is one step of ``run``;
vmap of ``run`` is the runs one by one; ``jax.grad`` through ``run`` matches central finite
differences, with respect to the initial state and to a floating leaf of the System
(tests/test_gradient.py).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phalanx
from phalanx import sim
from phalanx.config.scenario import build


def _built(**changes):
    d = phalanx.load_scenario("examples/paper/example1.toml").model_dump()
    for section, values in changes.items():
        d.setdefault(section, {}).update(values)
    return build(phalanx.scenario_from_dict(d))


@pytest.fixture(scope="module")
def noisy():
    return _built(sensing={"snr_db": 20.0}, simulation={"duration": 30.0})


_run = jax.jit(sim.run, static_argnames=("cfg", "steps"))

# the properties of the loop (chunks, vmap) hold for every program it compiles; where a test
# need not check the CPU's faster forms (polynomial sin/cos, rewritten reductions: tested in
# tests/test_lanes.py and tests/test_single_run.py) it compiles without them, in half the time
PLAIN_CPU = {"fast_trig": False, "cpu_rewrites": False}
_init = jax.jit(sim.init, static_argnames=("cfg",))


@pytest.mark.parametrize("loop", ["continuous", "sampled"])
def test_three_runs_of_1000_steps_end_where_one_run_of_3000_ends(noisy, loop):
    b = noisy
    cfg = b.cfg._replace(loop=loop, record_every=10,
                         **(PLAIN_CPU if loop == "continuous" else {}))
    c0 = _init(b.system, b.plant0, b.key, cfg=cfg)
    whole, traj = _run(b.system, c0, cfg=cfg, steps=3000)
    c = c0
    parts = []
    for _ in range(3):
        c, t = _run(b.system, c, cfg=cfg, steps=1000)
        parts.append(t)
    assert int(whole.step) == int(c.step) == 3000
    for name in ("t", "plant", "status", "t_fail", "robot_fail"):
        np.testing.assert_allclose(np.asarray(getattr(c, name)), np.asarray(getattr(whole, name)),
                                   rtol=0, atol=1e-12, err_msg=name)
    for a, w in zip(jax.tree.leaves(c.cstate), jax.tree.leaves(whole.cstate), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(w), rtol=0, atol=1e-12)
    # the records: each part's last record is the next part's first
    joined = np.concatenate([np.asarray(p.plant)[:-1] for p in parts[:-1]]
                            + [np.asarray(parts[-1].plant)])
    assert joined.shape == np.asarray(traj.plant).shape == (301, 6, 5)
    np.testing.assert_allclose(joined, np.asarray(traj.plant), rtol=0, atol=1e-12)
    # the noise is really there: the same program with another key ends elsewhere
    other = _run(b.system, c0._replace(key=jax.random.fold_in(b.key, 1)), cfg=cfg,
                 steps=1000)[0]
    assert np.max(np.abs(np.asarray(other.plant) - np.asarray(parts[0].plant[-1]))) > 1e-6


def test_step_is_one_step_of_run(noisy):
    b = noisy
    cfg = b.cfg
    c = _init(b.system, b.plant0, b.key, cfg=cfg)
    stepped = jax.jit(sim.step, static_argnames="cfg")
    for _ in range(3):
        c = stepped(b.system, c, cfg=cfg)
    ran, traj = _run(b.system, _init(b.system, b.plant0, b.key, cfg=cfg), cfg=cfg, steps=3)
    np.testing.assert_allclose(np.asarray(c.plant), np.asarray(ran.plant), rtol=0, atol=1e-13)
    assert float(c.t) == pytest.approx(3 * cfg.dt) and int(c.step) == 3
    np.testing.assert_allclose(np.asarray(traj.t), [0.0, cfg.dt, 2 * cfg.dt, 3 * cfg.dt])


def test_run_refuses_a_step_count_that_is_not_a_multiple_of_record_every(noisy):
    cfg = noisy.cfg._replace(record_every=10)
    c = _init(noisy.system, noisy.plant0, noisy.key, cfg=cfg)
    with pytest.raises(ValueError, match="steps=15: use a non-negative multiple of record_every"):
        sim.run(noisy.system, c, cfg, 15)


def test_vmap_of_run_is_each_run_alone(noisy):
    b = noisy
    cfg = b.cfg._replace(record_every=50, **PLAIN_CPU)
    rng = np.random.default_rng(7)
    plant0s = jnp.asarray(np.asarray(b.plant0)[None] + 0.05 * rng.standard_normal((3, 6, 5)))
    keys = jax.vmap(lambda i: jax.random.fold_in(b.key, i))(jnp.arange(3))

    def one(p, k):
        return sim.run(b.system, sim.init(b.system, p, k, cfg), cfg, 500)[0].plant

    batched = jax.jit(jax.vmap(one))(plant0s, keys)
    for i in range(3):
        alone = jax.jit(one)(plant0s[i], keys[i])
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(alone), rtol=0, atol=1e-11)


@pytest.mark.parametrize("substeps", [1, 5])
def test_sampled_substeps_are_one_looped_copy_and_integrate_as_written_out(substeps):
    # the time loop integrates a period with one copy of a sub-step in a loop (compiling the
    # copies written out took XLA:CPU several times longer); a caller's single held step
    # writes them out: the same RK4 sub-steps, so the same plant to round-off
    from phalanx.sim import field
    from phalanx.sim.compiled import _LastFeatures

    b = build(phalanx.load_scenario("examples/robots/epuck.toml"))
    cfg = b.cfg._replace(substeps=substeps, features=_LastFeatures()(b.system))
    mode = field.mode_of(cfg, cfg.features, "single")
    plant = jnp.asarray(b.plant0).at[:, 3].set(0.05).at[:, 4].set(0.4)  # moving
    cstate = field.initial_cstate(b.system, plant)
    t = jnp.asarray(0.0, plant.dtype)

    def period(unroll):
        first, _ = field.first_stage(b.system, mode, cfg, t, plant, cstate, None, None)
        return field.finish_step(b.system, mode, cfg, t, plant, cstate, None, None, first,
                                 unroll_substeps=unroll)[0]

    loops = {u: sum(e.primitive.name in ("while", "scan") for e in jax.make_jaxpr(
        lambda u=u: period(u))().jaxpr.eqns) for u in (False, True)}
    assert loops == ({False: 1, True: 0} if substeps > 1 else {False: 0, True: 0})
    looped, written = (np.asarray(jax.jit(lambda u=u: period(u))()) for u in (False, True))
    assert np.max(np.abs(looped - np.asarray(plant))) > 1e-4  # the period moved the robots
    np.testing.assert_allclose(looped, written, rtol=0, atol=1e-12)
