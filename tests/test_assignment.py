"""The formation's slots assigned from the start (``formation.assign``,
``phalanx.model.assignment``): optimal against brute force, non-crossing paths, the
scenario key, and the knot it undoes under the safety filter."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from phalanx.config.scenario import build, load_scenario, scenario_from_dict
from phalanx.errors import ScenarioError
from phalanx.model.assignment import _best_rotation, aligned_targets, assign_targets
from phalanx.model.formations import regular_polygon

ROOT = Path(__file__).resolve().parents[1]


def _least_sum(p, t, perm, rotate, translate):
    """The least sum of squared distances of an assignment over the free motions."""
    if translate:
        p, t = p - p.mean(0), t - t.mean(0)
    tt = t[list(perm)]
    if not rotate:
        return float(((p - tt) ** 2).sum())
    best = np.inf
    for flip in (1.0, -1.0):
        tf = tt * np.array([1.0, flip])
        best = min(best, float(((p - tf @ _best_rotation(tf, p).T) ** 2).sum()))
    return best


@pytest.mark.parametrize("rotate,translate", [(True, True), (False, True), (True, False)])
def test_assignment_is_the_brute_force_optimum(rotate, translate):
    rng = np.random.default_rng(7)
    for _ in range(40):
        n = int(rng.integers(3, 7))
        p, t = rng.uniform(-1, 1, (n, 2)), rng.uniform(-1, 1, (n, 2))
        perm = assign_targets(p, t, rotate=rotate, translate=translate)
        assert sorted(perm) == list(range(n))
        best = min(_least_sum(p, t, q, rotate, translate)
                   for q in itertools.permutations(range(n)))
        assert _least_sum(p, t, perm, rotate, translate) <= best + 1e-9


@pytest.mark.parametrize("rotate", [True, False])
def test_synchronised_straight_paths_keep_every_pair_apart(rotate):
    """CAPT's property: at the least sum of squares (p_i - p_j) . (q_i - q_j) >= 0 for every
    pair (else swapping their targets would lower the sum), so robots on straight lines
    x(s) = (1 - s) p + s q keep |x_i - x_j| >= |dp| |dq| / sqrt(|dp|^2 + |dq|^2); with
    the targets as written pairs meet closer than that."""
    rng = np.random.default_rng(3)
    s = np.linspace(0.0, 1.0, 201)[:, None, None]
    closer_as_written = 0
    for _ in range(60):
        n = 8
        p = rng.uniform(-1, 1, (n, 2))
        t = regular_polygon(n, 0.5)
        for perm, mine in ((assign_targets(p, t, rotate=rotate), True), (np.arange(n), False)):
            q = aligned_targets(p, t, perm, rotate=rotate)
            x = (1 - s) * p + s * q  # (S, N, 2)
            i, j = np.triu_indices(n, 1)
            gap = np.linalg.norm(x[:, i] - x[:, j], axis=-1).min(0)
            dp = np.linalg.norm(p[i] - p[j], axis=-1)
            dq = np.linalg.norm(q[i] - q[j], axis=-1)
            bound = dp * dq / np.sqrt(dp ** 2 + dq ** 2)
            if mine:
                assert np.all(((p[i] - p[j]) * (q[i] - q[j])).sum(-1) >= -1e-12)
                assert np.all(gap >= bound - 1e-9)
            else:
                closer_as_written += bool(np.any(gap < bound - 1e-6))
    assert closer_as_written > 30


def test_a_moved_and_renumbered_shape_is_recovered():
    """Starts that are the targets rotated, reflected, moved and renumbered get their own
    points back."""
    t = regular_polygon(7, 1.0) + np.array([[0.1, 0.0]] * 7) * np.arange(7)[:, None]
    a = 0.9
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    order = np.array([3, 0, 6, 1, 5, 2, 4])
    p = (t * np.array([1.0, -1.0])) @ rot.T + np.array([2.0, -1.0])
    perm = assign_targets(p[order], t)
    np.testing.assert_array_equal(perm, order)
    np.testing.assert_allclose(aligned_targets(p[order], t, perm), p[order], atol=1e-12)


def _ring_scenario(assign: str, **formation) -> dict:
    sig = [0, 2, 4, 1, 3, 5]
    a = 2 * np.pi * np.asarray(sig) / 6
    poses = np.stack([np.cos(a), np.sin(a), a + np.pi], 1).tolist()
    return {"name": "ring", "robots": {"count": 6, "poses": poses},
            "formation": {"shape": "hexagon", "radius": 0.5, "assign": assign, **formation}}


def test_scenario_assign_start_reorders_the_targets():
    s = scenario_from_dict(_ring_scenario("start"))
    b = build(s)
    perm = s.assigned_slots()
    # robot i starts at the hexagon's vertex sig[i] (scaled up): that vertex, rotated by
    # the same angle for every robot
    z0 = np.asarray(b.plant0)[:, :2] + 0.1 * np.stack(
        [np.cos(np.asarray(b.plant0)[:, 2]), np.sin(np.asarray(b.plant0)[:, 2])], 1)
    assert sorted(perm) == list(range(6))
    np.testing.assert_allclose(b.target_points, regular_polygon(6, 0.5)[perm])
    # the targets' distances in the built formation are those of the reordered points
    d = np.linalg.norm(b.target_points[:, None] - b.target_points[None], axis=-1)
    dz = np.linalg.norm(z0[:, None] - z0[None], axis=-1)
    assert np.corrcoef(d.ravel(), dz.ravel())[0, 1] > 0.999  # the same shape, scaled
    assert scenario_from_dict(_ring_scenario("none")).assigned_slots() is None


@pytest.mark.parametrize("extra,needle", [
    ({"shape": "distances", "distances": [[0, 1], [1, 0]]}, "no target points"),
    ({"distance_mode": "literal"}, "distance_mode = 'literal'"),
    ({"schedule": [{"time": 1.0, "radius": 0.6}]}, "shape switching"),
    ({"leaders": [1]}, "shape switching"),
])
def test_assign_start_refuses_what_it_cannot_reorder(extra, needle):
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict(_ring_scenario("start", **extra))
    msg = str(e.value)
    assert "formation.assign = 'start'" in msg and needle in msg and "\n" not in msg


def test_the_knot_example_stalls_without_assignment():
    """examples/safety/knot.toml with assign = 'none': the filter keeps every body apart and
    the swarm stops short of the hexagon (its test in test_example_claims.py: with
    'start' it forms)."""
    from phalanx.runner import metrics_of, simulate_built

    s = load_scenario(ROOT / "examples" / "safety" / "knot.toml")
    knot = s.model_copy(update={"formation": s.formation.model_copy(update={"assign": "none"})})
    b = build(knot)
    traj, _ = simulate_built(b)
    m = metrics_of(b, traj, extra=False)
    assert m["collisions"] == 0 and m["min_clearance"] > 0
    assert m["settling_time_s"] is None
    assert m["shape_error"] > 5 * m["settling_threshold_m"]


def test_safe_turtlebot3_comparison_case():
    """examples/studies/compare_turtlebot3_safe.toml, "10 Hz, start 2": with the filter and
    the slots assigned, the kinematic baseline and the adaptive controller settle with no
    contact and within the wheel limits, the adaptive one within 1.5x the baseline's time
    (the README's table: every controller at every rate)."""
    import tomllib

    import phalanx
    from phalanx.config.compare import load_study
    from phalanx.studies.compare import deep_merge

    study = load_study(ROOT / "examples" / "studies" / "compare_turtlebot3_safe.toml")
    variant = next(v for v in study.variants if v.name == "10 Hz, start 2")
    path = ROOT / "examples" / "robots" / "turtlebot3_burger.toml"
    base = deep_merge(deep_merge(tomllib.loads(path.read_text()), study.study.set), variant.set)
    base["simulation"]["duration"] = 12.0
    times = {}
    for name in ("kinematic", "adaptive_fuzzy_hinf"):
        d = dict(base, controller={"kind": name, "limits": "turtlebot3_burger",
                                   **study.controllers.get(name, {})})
        m = phalanx.run(scenario_from_dict(d)).metrics
        assert m["collisions"] == 0 and m["min_clearance"] > 0
        assert m["safety_infeasible_steps"] == 0
        assert m["peak_wheel_speed_ratio"] <= 1.0 + 1e-9
        assert m["peak_wheel_torque_ratio"] <= 1.0 + 1e-9
        times[name] = m["settling_time_s"]
    assert None not in times.values(), times
    assert times["adaptive_fuzzy_hinf"] <= 1.5 * times["kinematic"], times


@pytest.mark.parametrize("name", ["compare_turtlebot3", "compare_small_robots"])
def test_safe_studies_are_their_originals_with_the_filter_and_the_slots(name):
    """The *_safe study files change only [study] set (filter and slots), name and
    description: the same scenarios, controllers, designs and variants as the originals."""
    from phalanx.config.compare import load_study

    a = load_study(ROOT / "examples" / "studies" / f"{name}.toml")
    b = load_study(ROOT / "examples" / "studies" / f"{name}_safe.toml")
    assert b.study.set == {"safety": {"kind": "cbf"}, "formation": {"assign": "start"}}
    assert a.variants == b.variants and a.controllers == b.controllers
    assert a.nominal == b.nominal
    keep = ("scenarios", "controllers", "include_base", "duration")
    assert [getattr(a.study, k) for k in keep] == [getattr(b.study, k) for k in keep]
