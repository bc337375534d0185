"""Batches on lanes (phalanx.sim._fast.lanes) against vmap, and the float64 sin/cos of
phalanx.sim._fast.fastmath."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from lanes_pair import lanes_and_vmap

import phalanx.sim as sim
from phalanx import pytrees
from phalanx.config.scenario import build, load_scenario
from phalanx.controllers import FeedbackLinearization
from phalanx.sim import batch as sim_batch
from phalanx.sim._fast import fastmath, lanes

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples", "paper")


# --- fastmath -----------------------------------------------------------------------


@pytest.mark.parametrize("fn,ref", [(fastmath.sin, np.sin), (fastmath.cos, np.cos)])
@pytest.mark.parametrize("scale", [1.0, 40.0, 2000.0, 1e5, 1e8])
def test_fast_trig_within_two_ulp_of_libm(fn, ref, scale):
    x = np.random.default_rng(7).uniform(-scale, scale, 200_000)
    x = np.concatenate([x, np.arange(-8, 9) * np.pi / 4, [0.0, 1e-300, -1e-300, 5e-9]])
    got = np.asarray(jax.jit(fn)(jnp.asarray(x)))
    want = ref(x)
    ulp = np.abs(got - want) / np.spacing(np.maximum(np.abs(want), 1e-300))
    # near the zeros of sin/cos the relative measure is meaningless: compare absolutely there
    small = np.abs(want) < 1e-8
    assert np.max(ulp[~small]) <= 2.0
    assert np.max(np.abs(got - want)) <= 2.3e-16


@pytest.mark.parametrize("fn,ref", [(fastmath.sin, np.sin), (fastmath.cos, np.cos)])
def test_float32_fast_trig_within_two_ulp_of_the_exact_value(fn, ref):
    # float32 x: Cephes' reduction and polynomials, against the float64 value of that x
    rng = np.random.default_rng(11)
    x = np.concatenate([rng.uniform(-8.0, 8.0, 200_000), rng.uniform(-8192, 8192, 200_000),
                        rng.uniform(-1e5, 1e5, 50_000), np.arange(-8, 9) * np.pi / 4,
                        [0.0, 1e-30, -1e-30, 5e-4]]).astype(np.float32)
    got = np.asarray(jax.jit(fn)(jnp.asarray(x)))
    assert got.dtype == np.float32
    want = ref(x.astype(np.float64))
    ulp = np.spacing(np.abs(want).astype(np.float32)).astype(np.float64)
    err = np.abs(got.astype(np.float64) - want)
    # relative measure away from the zeros, within the exact reduction (|x| < 12868)
    rel = (np.abs(want) > 1e-3) & (np.abs(x) <= 8192)
    assert np.max(err[rel] / ulp[rel]) <= 2.0
    assert np.max(err) <= 1.2e-7  # float32's own spacing at 1 is 1.19e-7


def test_fast_trig_identities_and_non_finite():
    x = jnp.asarray(np.random.default_rng(3).uniform(-50, 50, 10_000))
    s, c = fastmath.sin(x), fastmath.cos(x)
    np.testing.assert_allclose(np.asarray(s**2 + c**2), 1.0, atol=5e-16)
    np.testing.assert_allclose(np.asarray(fastmath.sin(-x)), -np.asarray(s), atol=0)
    np.testing.assert_allclose(np.asarray(fastmath.cos(-x)), np.asarray(c), atol=0)
    bad = jnp.asarray([np.inf, -np.inf, np.nan])
    assert np.all(np.isnan(np.asarray(fastmath.sin(bad))))
    assert np.all(np.isnan(np.asarray(fastmath.cos(bad))))


def test_fast_trig_derivative():
    # the polynomial is differentiable: its derivative is cos (sin) to a few ulp
    x = jnp.linspace(-7.0, 7.0, 301)
    ds = jax.vmap(jax.grad(fastmath.sin))(x)
    dc = jax.vmap(jax.grad(fastmath.cos))(x)
    np.testing.assert_allclose(np.asarray(ds), np.cos(np.asarray(x)), atol=1e-15)
    np.testing.assert_allclose(np.asarray(dc), -np.sin(np.asarray(x)), atol=1e-15)


# --- lane evaluation of a jaxpr --------------------------------------------------------


def _member_fn(a, m, k):
    """Uses the rules lanes has: elementwise, broadcasts, dots, reductions, slices, ..."""
    x = a[:, 0] * jnp.cos(a[:, 1]) + m @ a[:, 1]
    y = jnp.stack([x, jnp.sin(x)], axis=1)  # (N, 2)
    z = jnp.concatenate([y, a], axis=1)  # (N, 5)
    g = jnp.einsum("ij,jk->ik", m, z) + k[:, None]
    r = jnp.transpose(g)[1:3].reshape(-1)
    s = jnp.where(r > 0, r, -2.0 * r) + jnp.max(g, axis=0).sum()
    t = jax.lax.dynamic_slice_in_dim(z, 1, 3, axis=0)
    return (s, jnp.sum(t * t, axis=1), jnp.argmax(g, axis=1),
            jnp.take(z, jnp.array([2, 0, 1]), axis=0))


def test_lane_eval_matches_vmap():
    rng = np.random.default_rng(11)
    B, N = 5, 4
    a = jnp.asarray(rng.normal(size=(B, N, 3)))
    m = jnp.asarray(rng.normal(size=(N, N)))  # shared by every member
    k = jnp.asarray(rng.normal(size=(B, N)))
    want = jax.vmap(_member_fn, in_axes=(0, None, 0))(a, m, k)
    member = (jax.ShapeDtypeStruct((N, 3), a.dtype), jax.ShapeDtypeStruct((N, N), m.dtype),
              jax.ShapeDtypeStruct((N,), k.dtype))
    g = lanes.lane_function(_member_fn, member, (True, False, True), B)
    got = g((jnp.moveaxis(a, 0, -1), m, jnp.moveaxis(k, 0, -1)))
    for w, o in zip(want, got, strict=True):
        np.testing.assert_allclose(np.moveaxis(np.asarray(o), -1, 0), np.asarray(w), rtol=1e-13,
                                   atol=1e-13)


def _scanning_fn(a, m, k):
    """Loops lanes evaluates as a scan: a carry that starts shared and becomes per member,
    one that stays shared, batched xs and ys, a reversed scan, a fori_loop."""
    def body(c, x):
        acc, shared, i = c
        acc = acc * 0.9 + jnp.sin(x) * k + m @ acc
        return (acc, shared * 1.5, i + 1), (acc[0] + x[1], shared)

    (acc, shared, i), (ys, ss) = jax.lax.scan(body, (jnp.zeros(k.shape), jnp.ones(()), 0),
                                              a.T, reverse=True)
    f = jax.lax.fori_loop(0, 4, lambda j, v: jnp.cos(v) + j * k, acc)
    return acc, shared, i, ys, ss, f


def test_lane_eval_scan_matches_vmap():
    rng = np.random.default_rng(12)
    B, N = 5, 4
    a = jnp.asarray(rng.normal(size=(B, N, 3)))
    m = 0.1 * jnp.asarray(rng.normal(size=(N, N)))
    k = jnp.asarray(rng.normal(size=(B, N)))
    want = jax.vmap(_scanning_fn, in_axes=(0, None, 0))(a, m, k)
    member = (jax.ShapeDtypeStruct((N, 3), a.dtype), jax.ShapeDtypeStruct((N, N), m.dtype),
              jax.ShapeDtypeStruct((N,), k.dtype))
    g = lanes.lane_function(_scanning_fn, member, (True, False, True), B)
    got = jax.jit(g)((jnp.moveaxis(a, 0, -1), m, jnp.moveaxis(k, 0, -1)))
    for w, o in zip(want, got, strict=True):
        np.testing.assert_allclose(np.moveaxis(np.asarray(o), -1, 0), np.asarray(w), rtol=1e-13,
                                   atol=1e-13)
    assert float(np.abs(np.asarray(want[3])).max()) > 0.1  # the loops did something


def test_lane_eval_refuses_what_it_cannot_do():
    def fn(x):
        return jax.lax.while_loop(lambda v: v[0] < 10.0, lambda v: v * 2.0, x)

    g = lanes.lane_function(fn, (jax.ShapeDtypeStruct((3,), jnp.float64),), (True,), 4)
    with pytest.raises(lanes.NotLaneable):
        g((jnp.ones((3, 4)),))


# --- batches: lanes against vmap ---------------------------------------------------------


def _example1_batch(B, seed=0, vary_params=True):
    built = build(load_scenario(os.path.join(EXAMPLES, "example1.toml")))
    system, plant0 = built.system, np.asarray(built.plant0)
    rng = np.random.default_rng(seed)
    sb = jax.tree.map(lambda a: np.broadcast_to(np.asarray(a), (B,) + np.shape(a)).copy(), system)
    if vary_params:  # per-member gains and masses: batched leaves
        ctrl = sb.controller
        sb = sb._replace(
            controller=type(ctrl)(
                k1=ctrl.k1 * rng.uniform(0.8, 1.2, B), k2=ctrl.k2, m_model=ctrl.m_model,
                J_model=ctrl.J_model, L=ctrl.L, error_start=ctrl.error_start),
            robots=sb.robots._replace(m=sb.robots.m * rng.uniform(0.9, 1.1, (B, 1))),
        )
    p = plant0[None].repeat(B, 0)
    p[:, :, :3] += rng.uniform(-0.05, 0.05, (B, p.shape[1], 3))
    return sb, jnp.asarray(p)


def _both(sb, pb, cfg):
    keys = jax.random.split(jax.random.PRNGKey(0), pb.shape[0])
    feats = sim.system_features(sb)
    assert sim_batch.lanes_supported(feats, cfg)
    return lanes_and_vmap(sb, pb, keys, cfg)


@pytest.mark.parametrize("loop, stages", [("continuous", "unrolled"), ("sampled", "unrolled"),
                                          ("continuous", "looped")])
def test_lanes_batch_matches_vmap(loop, stages):
    # stages = "looped": the RK4 stages as a scan (as sweeps compile them), on lanes too
    sb, pb = _example1_batch(6)
    cfg = sim.SimConfig(dt=0.005, n_records=20, record_every=25, loop=loop,
                        stages=stages)  # 2.5 s
    got, want = _both(sb, pb, cfg)
    assert sum(_lane_flags_true(sb)) >= 2  # the varied gains and masses are batched
    for name in ("t", "plant", "u_cmd", "u", "d", "potential", "status", "n_valid"):
        g, w = np.asarray(getattr(got, name)), np.asarray(getattr(want, name))
        assert g.shape == w.shape, name
        np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-11, err_msg=name)
    for g, w in zip(jax.tree.leaves(got.aux), jax.tree.leaves(want.aux), strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-9, atol=1e-10)
    for g, w in zip(jax.tree.leaves(got.cstate), jax.tree.leaves(want.cstate), strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-9, atol=1e-11)
    # and the runs did something: the formation error fell by orders of magnitude
    pot = np.asarray(got.potential)
    assert np.all(pot[:, -1] < 1e-2 * pot[:, 0])


def _lane_flags_true(sb):
    return [f for f in sim_batch.lane_flags(sb) if f]


def test_lanes_noise_disturbance_divergence_and_failure_match_vmap():
    # everything that branches per member in one batch (one program per path): measurement
    # noise at 20 dB and a random disturbance (the same draws on both paths), a member with
    # a gain that makes RK4 at 0.01 s unstable (it diverges, the others do not), and a robot
    # that fails at 0.5 s (an indexed update of its velocities: the scatter rule)
    from phalanx.model.sensing import sensing_from_snr

    sb, pb = _example1_batch(4, vary_params=False)
    k1 = np.array(sb.controller.k1)
    k1[2] = 400.0
    sens = sensing_from_snr(20.0)
    sb = sb._replace(
        controller=dataclasses.replace(sb.controller, k1=jnp.asarray(k1)),
        sensing=jax.tree.map(lambda a: jnp.broadcast_to(a, (4,) + jnp.shape(a)), sens),
        disturbance=sb.disturbance._replace(std=jnp.full(sb.disturbance.std.shape, 0.3)),
        failures=sb.failures._replace(fail_time=jnp.asarray(
            np.where(np.arange(6) == 3, 0.5, np.inf)[None].repeat(4, 0))),
    )
    cfg = sim.SimConfig(dt=0.01, n_records=20, record_every=10, bound=1e4)
    got, want = _both(sb, pb, cfg)
    feats = sim.system_features(sb)
    assert feats.noise and feats.noise_draws and feats.random_disturbance and feats.failures
    status = np.asarray(got.status)
    assert status[2] != sim.STATUS_OK and np.all(status[[0, 1, 3]] == sim.STATUS_OK)
    for name in ("status", "t_fail", "robot_fail", "n_valid"):
        np.testing.assert_array_equal(np.asarray(getattr(got, name)),
                                      np.asarray(getattr(want, name)), err_msg=name)
    ok = [0, 1, 3]
    np.testing.assert_allclose(np.asarray(got.d)[ok], np.asarray(want.d)[ok], rtol=0,
                               atol=1e-15)
    np.testing.assert_allclose(np.asarray(got.plant)[ok], np.asarray(want.plant)[ok],
                               rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(np.asarray(got.u_cmd)[ok], np.asarray(want.u_cmd)[ok],
                               rtol=1e-7, atol=1e-7)
    n = int(got.n_valid[2])
    np.testing.assert_allclose(np.asarray(got.plant[2, :n]), np.asarray(want.plant[2, :n]),
                               rtol=1e-9, atol=1e-9)
    # the members differ (their own keys), so the draws are not shared by mistake
    assert np.max(np.abs(np.asarray(got.d[0]) - np.asarray(got.d[1]))) > 1e-3
    # the failed robot stops and stays where it was at 0.5 s
    plant = np.asarray(got.plant)[ok]
    assert np.all(plant[:, -1, 3, 3:] == 0.0)
    np.testing.assert_allclose(plant[:, 6:, 3, :3], plant[:, -1:, 3, :3].repeat(15, 1),
                               atol=1e-12)


def _sorted_potential(z, d):
    """A user potential whose gradient sorts (sort and data-dependent gathers: no lane rule)."""
    r = jnp.sort(jnp.sum((z[:, None, :] - z[None, :, :]) ** 2, axis=-1).reshape(-1))
    return 0.05 * jnp.sum((r - d) ** 2)


def test_simulate_batch_falls_back_where_lanes_cannot_run(monkeypatch):
    from phalanx.model.formations import PotentialFormation

    built = build(load_scenario(os.path.join(EXAMPLES, "example1.toml")))
    form = built.system.formation
    d = jnp.sort(jnp.asarray(form.target_distance).reshape(-1) ** 2)
    system = built.system._replace(
        formation=PotentialFormation(_sorted_potential, d, form.target_distance))
    B = sim.LANES_MIN_BATCH
    sb = jax.tree.map(lambda a: jnp.broadcast_to(a, (B,) + jnp.shape(a)), system)
    pb = jnp.asarray(np.asarray(built.plant0)[None].repeat(B, 0))
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    cfg = sim.SimConfig(dt=0.01, n_records=10, record_every=10)
    sim.simulate_batch._not_laneable.clear()
    out = sim.simulate_batch(sb, pb, keys, cfg)
    assert len(sim.simulate_batch._not_laneable) == 1  # lanes tried, refused, vmap ran it
    ref = sim.simulate_batch(sb, pb, keys, cfg._replace(lanes=False))
    np.testing.assert_array_equal(np.asarray(out.plant), np.asarray(ref.plant))
    assert np.all(np.asarray(out.status) == sim.STATUS_OK)


def test_adaptive_batches_run_on_lanes_in_chunks(monkeypatch):
    """The adaptive controller's class holds its lanes programs to 64 members (its state
    outgrows the caches beyond, bench/README.md), also through a safety filter; a batch
    larger than a controller's chunk runs chunk by chunk with one compiled program, the last
    chunk padded, and equals the vmap batch to round-off."""
    from phalanx.controllers.safe import SafeController

    built = build(load_scenario(os.path.join(EXAMPLES, "example2.toml")))
    ctrl = built.system.controller
    assert sim_batch.prefers_lanes(ctrl) and sim_batch.lanes_chunk(ctrl) == 64
    assert sim_batch.lanes_chunk(SafeController(ctrl, None, 0.01)) == 64
    assert sim_batch.chunk_sizes(64, 64) == (1, 64)
    assert sim_batch.chunk_sizes(65, 64) == (2, 64)
    assert sim_batch.chunk_sizes(10, None) == (1, 10)
    # lanes programs run multiples of LANE_WIDTH members, never more than the chunk
    assert sim_batch.chunk_sizes(10, None, 8) == (1, 16)
    assert sim_batch.chunk_sizes(19, 64, 8) == (1, 24)
    assert sim_batch.chunk_sizes(70, 64, 8) == (2, 64)
    assert sim_batch.chunk_sizes(10, 4, 8) == (3, 4)
    # where the lanes loop records the final state: after the loop for the adaptive
    # controller, as the last trip for Example I's (each measured faster, bench/README.md)
    assert sim_batch.final_after_loop(ctrl)
    assert not sim_batch.final_after_loop(_example1_batch(2)[0].controller)

    sb, pb = _example1_batch(10)
    monkeypatch.setattr(type(sb.controller), "lanes_chunk", 4, raising=False)
    assert sim_batch.lanes_chunk(sb.controller) == 4
    calls = []
    inner = sim_batch._lanes_jit

    def counted(leaves, tree, plant0, keys, **kw):
        calls.append(plant0.shape[0])
        return inner(leaves, tree, plant0, keys, **kw)

    monkeypatch.setattr(sim_batch, "_lanes_jit", counted)
    cfg = sim.SimConfig(dt=0.005, n_records=8, record_every=25)
    got, want = _both(sb, pb, cfg)
    assert calls == [4, 4, 4]  # 10 members: chunks of 4, the last padded with member 9
    assert sim_batch.final_after_loop(sb.controller)  # this path records after the loop
    _assert_same_runs(got, want)
    # without a chunk the 10 members run as one program of 16 (LANE_WIDTH), cut back to 10
    monkeypatch.setattr(type(sb.controller), "lanes_chunk", None, raising=False)
    calls.clear()
    got16 = _both(sb, pb, cfg)[0]
    assert calls == [16]
    _assert_same_runs(got16, want)


def _assert_same_runs(got, want):
    for name in ("plant", "u_cmd", "potential", "status", "n_valid", "t_fail"):
        g, w = np.asarray(getattr(got, name)), np.asarray(getattr(want, name))
        assert g.shape == w.shape, name
        np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-11, err_msg=name)
    pot = np.asarray(got.potential)
    assert np.all(pot[:, -1] < 0.5 * pot[:, 0])  # the runs did something


def _switching_fn(x, k):
    """A cond whose branch differs between members, one branch invalid where not taken."""
    return jax.lax.cond(jnp.all(x > 0), lambda: jnp.log(x) * k, lambda: x * x - k)


@pytest.mark.parametrize("signs", [(1, 1, 1, 1), (-1, -1, -1, -1), (1, -1, 1, -1)])
def test_lane_cond_with_an_index_per_member_matches_vmap(signs):
    # every member in the first branch, every member in the second, and a mix: each
    # branch runs only where some member takes it, and each lane gets its own branch's value
    rng = np.random.default_rng(13)
    B = len(signs)
    x = jnp.asarray(np.abs(rng.normal(size=(B, 3))) + 0.1) * jnp.asarray(signs)[:, None]
    k = jnp.asarray(rng.normal(size=(B,)))
    want = jax.vmap(_switching_fn)(x, k)
    member = (jax.ShapeDtypeStruct((3,), x.dtype), jax.ShapeDtypeStruct((), k.dtype))
    g = lanes.lane_function(_switching_fn, member, (True, True), B)
    got = jax.jit(g)((jnp.moveaxis(x, 0, -1), k))
    np.testing.assert_allclose(np.moveaxis(np.asarray(got), -1, 0), np.asarray(want),
                               rtol=1e-15, atol=0)
    assert np.all(np.isfinite(np.asarray(got)))
    # each branch sits in a cond of its own, on whether any member takes it
    text = str(jax.make_jaxpr(g)((jnp.moveaxis(x, 0, -1), k)))
    assert text.count("cond[") >= 2




def test_lane_gather_with_an_index_per_member_matches_vmap():
    def fn(d, z):
        i = jnp.argmin(d)
        j = jnp.argmax(d)
        return d[i] * z[j] + jnp.take_along_axis(z, jnp.stack([i, j])[:, None], axis=0)[:, 0]

    rng = np.random.default_rng(14)
    B = 6
    d, z = jnp.asarray(rng.normal(size=(B, 5))), jnp.asarray(rng.normal(size=(B, 5, 2)))
    want = jax.vmap(fn)(d, z)
    member = (jax.ShapeDtypeStruct((5,), d.dtype), jax.ShapeDtypeStruct((5, 2), z.dtype))
    g = lanes.lane_function(fn, member, (True, True), B)
    got = jax.jit(g)((jnp.moveaxis(d, 0, -1), jnp.moveaxis(z, 0, -1)))
    np.testing.assert_allclose(np.moveaxis(np.asarray(got), -1, 0), np.asarray(want),
                               rtol=1e-14, atol=1e-15)


@dataclasses.dataclass(frozen=True)
class _HalvedFL(FeedbackLinearization):
    """A user's subclass that overrides ``step`` only: half the parent's command."""

    def step(self, t, state, meas, signals, *args, **kwargs):
        u, ds, aux = super().step(t, state, meas, signals, *args, **kwargs)
        return 0.5 * u, ds, aux


jax.tree_util.register_dataclass(
    _HalvedFL, meta_fields=["error_start"],
    data_fields=[f.name for f in dataclasses.fields(_HalvedFL) if f.name != "error_start"])


def _halved(ctrl):
    return _HalvedFL(**{f.name: getattr(ctrl, f.name) for f in dataclasses.fields(ctrl)})


def test_a_subclass_with_its_parents_fields_gets_its_own_lanes_program():
    """Two controller classes registered with the same fields have equal treedefs
    (PyTreeDef equality does not compare a dataclass node's class); the lanes batch, which
    passes the structure as a static argument, must not hand the subclass its parent's
    compiled program."""
    sb, pb = _example1_batch(8, vary_params=False)
    half = _halved(sb.controller)
    assert jax.tree.structure(half) == jax.tree.structure(sb.controller)  # why the key
    assert pytrees.structure(half) != pytrees.structure(sb.controller)
    keys = jax.random.split(jax.random.PRNGKey(0), pb.shape[0])
    cfg = sim.SimConfig(dt=0.01, n_records=2, record_every=5)
    parent = sim.simulate_batch(sb, pb, keys, cfg)
    child = sim.simulate_batch(sb._replace(controller=half), pb, keys, cfg)
    # the same start, half the command: the child's own program ran
    np.testing.assert_allclose(np.asarray(child.u_cmd[:, 0]),
                               0.5 * np.asarray(parent.u_cmd[:, 0]), rtol=1e-12)
    assert np.max(np.abs(np.asarray(child.plant[:, -1]) - np.asarray(parent.plant[:, -1]))) > 1e-6


def test_studies_do_not_stack_a_subclass_with_its_parent():
    """A sweep or comparison groups its runs by signature and stacks a group into one
    batch: a subclass and its parent, same fields, must land in separate groups."""
    from phalanx.studies import batch as study_batch

    built = build(load_scenario(os.path.join(EXAMPLES, "example1.toml")))
    child = build(load_scenario(os.path.join(EXAMPLES, "example1.toml")))
    child.system = child.system._replace(controller=_halved(child.system.controller))
    groups = study_batch.group_by_signature([built, child, built])
    assert list(groups.values()) == [[0, 2], [1]]
    with pytest.raises(ValueError, match="different shapes"):
        study_batch.stack_runs([built, child])


def test_adaptive_batches_compute_their_rates_once_and_equal_single_runs():
    """Batches of the adaptive controller compute its state rates once per RK4 stage
    (``share_rates``: XLA would otherwise recompute the laws in each kernel that reads a
    rate); the values are the same, so a batch on lanes still equals each member's single
    run to round-off."""
    from phalanx.controllers.safe import SafeController
    from phalanx.sim import field
    from phalanx.sim._fast.rewrite import shared

    built = build(load_scenario(os.path.join(EXAMPLES, "example2.toml")))
    ctrl = built.system.controller
    assert field.rates_shared(ctrl) and field.rates_shared(SafeController(ctrl, None, 0.01))
    assert not field.rates_shared(_example1_batch(2)[0].controller)
    x = np.random.default_rng(3).normal(size=(6, 21, 2))
    x[0, 0, 0] = 0.0
    got = jax.jit(shared)({"a": jnp.asarray(x), "n": jnp.arange(3)})
    np.testing.assert_array_equal(np.asarray(got["a"]), x)
    np.testing.assert_array_equal(np.asarray(got["n"]), np.arange(3))

    B = 8
    cfg = built.cfg._replace(n_records=21)  # 0.2 s
    p0 = np.asarray(built.plant0)
    starts = np.stack([p0 + 0.02 * i for i in range(B)])
    sb = jax.tree.map(lambda a: jnp.stack([a] * B), built.system)
    keys = jnp.stack([built.key] * B)
    batch = sim.simulate_batch(sb, jnp.asarray(starts), keys, cfg)
    for i in (0, 5):
        one = sim.simulate_jit(built.system, jnp.asarray(starts[i]), built.key, cfg)
        np.testing.assert_allclose(np.asarray(batch.plant[i]), np.asarray(one.plant),
                                   rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(np.asarray(batch.u[i]), np.asarray(one.u),
                                   rtol=1e-9, atol=1e-11)
