"""Batched runs: one compilation per shape, each member with its own status, members equal
to their single runs."""

import copy

import jax
import numpy as np
import pytest

import phalanx
from phalanx.config.scenario import build, scenario_from_dict
from phalanx.studies import batch

jax.config.update("jax_enable_x64", True)

SMALL = {
    "name": "small",
    "robots": {"count": 4, "m": 0.2, "J": 1.0, "L": 0.1, "random": {"seed": 0}},
    "formation": {"shape": "polygon"},
    "controller": {"kind": "feedback_linearization"},
    "simulation": {"dt": 0.01, "duration": 1.0},
}


def variant(seed=0, **changes):
    d = copy.deepcopy(SMALL)
    d["robots"]["random"]["seed"] = seed
    d["simulation"]["seed"] = seed
    for path, value in changes.items():
        node = d
        keys = path.split("__")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return scenario_from_dict(d)


@pytest.fixture(scope="module")
def batch_and_singles():
    """Five variants (seeds, one far start that diverges, a gain and a mass) run as batches of
    three (the second padded), and the same five as single runs."""
    scen = [
        variant(0),
        variant(1),
        variant(2, robots__random={"x": [-40.0, 40.0], "y": [-40.0, 40.0], "seed": 2}),
        variant(3, controller__k1=10.0),
        variant(4, robots__m=0.3),
    ]
    before = batch.compilations()
    metrics, trajs = batch.run_many(scen, batch_size=3, keep_trajectories=True)
    compiled = batch.compilations() - before
    singles = [phalanx.run(s).metrics for s in scen]
    return scen, metrics, trajs, singles, compiled


@pytest.fixture(scope="module")
def lane_batch(batch_and_singles):
    """The same five variants as one batch padded to 8: it runs on lanes."""
    scen = batch_and_singles[0]
    before = dict(batch._STATS)
    r = batch.run_batch([build(s) for s in scen], pad_to=8, keep_trajectories=True)
    return r.metrics, r.trajectories, {k: batch._STATS[k] - before[k] for k in before}


def test_lane_batch_matches_single_runs(batch_and_singles, lane_batch):
    _, _, _, singles, _ = batch_and_singles
    metrics, trajs, stats = lane_batch
    assert stats == {"compilations": 1, "lanes": 1}
    assert metrics[2]["diverged"] and metrics[2]["status"] != "ok"
    assert singles[2]["divergence"]["time_s"] == metrics[2]["divergence"]["time_s"]
    keys = ("final_potential", "shape_error", "min_distance", "peak_force", "control_effort")
    for i, (m, s) in enumerate(zip(metrics, singles, strict=True)):
        assert m["diverged"] == s["diverged"]
        if i == 2:
            continue
        for k in keys:
            assert m[k] == pytest.approx(s[k], rel=1e-9, abs=1e-12), k


def test_one_compilation_for_padded_batches(batch_and_singles):
    _, metrics, _, _, compiled = batch_and_singles
    assert len(metrics) == 5
    assert compiled == 1


def test_diverging_member_is_marked_alone(batch_and_singles):
    _, metrics, trajs, _, _ = batch_and_singles
    assert metrics[2]["diverged"] and metrics[2]["status"] != "ok"
    assert metrics[2]["divergence"]["time_s"] <= 0.05
    for i in (0, 1, 3, 4):
        assert metrics[i]["status"] == "ok" and not metrics[i]["diverged"]
        assert np.isfinite(trajs[i].plant).all()


def test_members_match_their_single_runs(batch_and_singles):
    _, metrics, _, singles, _ = batch_and_singles
    keys = ("final_potential", "shape_error", "min_distance", "peak_force", "control_effort")
    for m, s in zip(metrics, singles, strict=True):
        assert m["diverged"] == s["diverged"]
        for k in keys:
            assert m[k] == pytest.approx(s[k], rel=1e-9, abs=1e-12), k
    assert singles[2]["divergence"]["time_s"] == metrics[2]["divergence"]["time_s"]


def test_signature_separates_shapes_not_values():
    a, b = build(variant(0)), build(variant(5, controller__k1=3.0, sensing__snr_db=20.0))
    assert batch.static_signature(a) == batch.static_signature(b)
    c = build(variant(0, robots__count=5))
    d = build(variant(0, simulation__duration=2.0))
    assert batch.static_signature(c) != batch.static_signature(a)
    assert batch.static_signature(d) != batch.static_signature(a)
    groups = batch.group_by_signature([a, c, b, d])
    assert sorted(groups.values()) == [[0, 2], [1], [3]]


def test_stack_and_member_round_trip():
    runs = [build(variant(s)) for s in range(3)]
    st = batch.stack_runs(runs, pad_to=4)
    assert st.plant0.shape == (4, 4, 5) and st.keys.shape[0] == 4
    np.testing.assert_array_equal(st.plant0[3], st.plant0[2])  # padding repeats the last member
    one = jax.tree.unflatten(st.treedef, batch.member(st.leaves, 1))
    np.testing.assert_array_equal(np.asarray(one.robots.m), np.asarray(runs[1].system.robots.m))
    with pytest.raises(ValueError, match="different shapes"):
        batch.stack_runs([runs[0], build(variant(0, robots__count=5))])
