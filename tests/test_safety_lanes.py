"""Filtered batches (the CBF safety filter after a controller) on lanes against vmap: the
QP's pick, the polygon's nearest edge and the neighbour search index per member."""

from __future__ import annotations

import os
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from lanes_pair import lanes_and_vmap

from phalanx.config.scenario import build, scenario_from_dict

HERE = os.path.dirname(__file__)


def _filtered_batch(path, B, seed, **safety):
    """Scenario ``path`` (examples/), B members with starts moved by up to 5 cm."""
    with open(os.path.join(HERE, "..", "examples", path), "rb") as f:
        d = tomllib.load(f)
    d["safety"] = dict(d["safety"], **safety)
    d["simulation"] = dict(d["simulation"], duration=2.0)
    built = build(scenario_from_dict(d))
    rng = np.random.default_rng(seed)
    sb = jax.tree.map(lambda a: np.broadcast_to(np.asarray(a), (B,) + np.shape(a)).copy(),
                      built.system)
    p = np.asarray(built.plant0)[None].repeat(B, 0)
    p[:, :, :2] += rng.uniform(-0.05, 0.05, (B, p.shape[1], 2))
    steps = built.cfg.n_records * built.cfg.record_every  # 2 s
    cfg = built.cfg._replace(record_every=10, n_records=steps // 10)
    return built, sb, jnp.asarray(p), cfg


@pytest.mark.parametrize("path, safety", [
    # the dynamic form with the neighbour search, a disc, a polygon and walls
    ("safety/crossing_cbf.toml", {"max_neighbors": 3}),
    ("safety/turtlebot3_cbf.toml", {}),  # the sampled form, wheel limits
])
def test_filtered_batches_run_on_lanes_and_match_vmap(path, safety):
    built, sb, pb, cfg = _filtered_batch(path, 4, 5, **safety)
    keys = jax.random.split(jax.random.PRNGKey(0), pb.shape[0])
    got, want = lanes_and_vmap(sb, pb, keys, cfg)  # raises NotLaneable off lanes
    for name in ("plant", "u_cmd", "u", "status"):
        np.testing.assert_allclose(np.asarray(getattr(got, name)),
                                   np.asarray(getattr(want, name)), rtol=1e-8, atol=1e-9,
                                   err_msg=name)
    for g, w in zip(jax.tree.leaves(got.aux), jax.tree.leaves(want.aux), strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-8, atol=1e-8)
    # the filter acted in these runs (the QP branch ran), and the barriers held
    assert float(np.max(np.asarray(got.aux["safety_correction"]))) > 1e-3
    assert np.all(np.asarray(got.aux["safety_feasible"]) == 1.0)


def test_filters_that_search_for_neighbours_batch_with_vmap(monkeypatch):
    """A filter that searches for each robot's nearest neighbours (more robots than
    ``max_neighbors`` + 1) runs its batches with vmap, measured faster than lanes; one that
    constrains every pair, and a swarm no larger than the search, stay on lanes."""
    import phalanx.sim as sim
    from phalanx.sim import batch as sim_batch

    built, sb, pb, cfg = _filtered_batch("safety/crossing_cbf.toml", 8, 5, max_neighbors=3)
    n = pb.shape[1]
    assert n - 1 > 3
    ctrl = built.system.controller
    assert not sim_batch.prefers_lanes(ctrl, n)
    assert sim_batch.prefers_lanes(ctrl, 4) and sim_batch.prefers_lanes(ctrl)
    every, _, _, _ = _filtered_batch("safety/crossing_cbf.toml", 1, 5, max_neighbors=n - 1)
    assert sim_batch.prefers_lanes(every.system.controller, n)
    tried = []
    monkeypatch.setattr(sim.simulate_batch, "_lanes", lambda *a, **k: tried.append(1))
    keys = jax.random.split(jax.random.PRNGKey(0), pb.shape[0])
    out = sim.simulate_batch(sb, pb, keys, cfg._replace(n_records=2))
    assert not tried and np.all(np.asarray(out.status) == sim.STATUS_OK)
