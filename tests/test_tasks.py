"""Heterogeneous teams (one robot preset per robot) and shape switching
(``[[formation.schedule]]``, :mod:`phalanx.model.schedule`): per-robot parameters reach the
System and the actuators, runs settle within each robot's wheel limits and in each
segment, the target changes at the scheduled time, the scheduled gradient against
autodiff, a batch against single runs, and bad input refused in one line."""

from __future__ import annotations

import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import cli

import phalanx.sim as sim
from phalanx.analysis.metrics import lookahead_points, wheel_limit_ratios_by_robot
from phalanx.config.scenario import build, load_scenario, scenario_from_dict
from phalanx.model.formations import (
    bearing_formation,
    displacement_formation,
    distance_table,
    polynomial_formation,
    regular_polygon,
)
from phalanx.model.robots import PRESETS
from phalanx.model.schedule import ScheduledFormation, ScheduleStructureError, scheduled_formation
from phalanx.runner import metrics_of, simulate_built
from phalanx.sim import batch as sim_batch
from phalanx.sim._fast import lanes

ROOT = Path(__file__).resolve().parents[1]
HETEROGENEOUS = ROOT / "examples" / "tasks" / "heterogeneous.toml"
SWITCHING = ROOT / "examples" / "tasks" / "switching.toml"
TEAM = ["turtlebot3_burger"] * 3 + ["epuck"] * 3


@pytest.fixture(scope="module")
def heterogeneous():
    s = load_scenario(HETEROGENEOUS)
    built = build(s)
    traj, _ = simulate_built(built)
    return s, built, traj, metrics_of(built, traj)


@pytest.fixture(scope="module")
def switching():
    s = load_scenario(SWITCHING)
    built = build(s)
    traj, _ = simulate_built(built)
    return s, built, traj, metrics_of(built, traj)


# --- heterogeneous teams -------------------------------------------------------------


def test_each_robots_preset_reaches_the_system_and_the_actuators(heterogeneous):
    s, built, _, _ = heterogeneous
    assert s.robots.preset_names() == TEAM
    presets = [PRESETS[name] for name in TEAM]
    rob, act = built.system.robots, built.system.actuators

    def each(field):
        return np.array([getattr(p, field) for p in presets], float)

    for got, field in ((rob.m, "m"), (rob.J, "J"), (rob.L, "L"), (act.wheel_radius,
                       "wheel_radius"), (act.track, "track"),
                       (act.wheel_torque_limit, "max_wheel_torque"),
                       (act.max_wheel_speed, "max_wheel_speed")):
        np.testing.assert_array_equal(np.asarray(got), each(field), err_msg=field)
    np.testing.assert_array_equal(s.robots.radii(), each("radius"))
    np.testing.assert_array_equal(built.scene.radius, each("radius"))
    # the controller's model is each robot's too (it is given the plant's m, J, L)
    ctrl = built.system.controller
    np.testing.assert_array_equal(np.asarray(ctrl.m_model), each("m"))
    np.testing.assert_array_equal(np.asarray(ctrl.L), each("L"))


def test_given_values_replace_each_presets():
    data = tomllib.loads(HETEROGENEOUS.read_text())
    data["robots"]["m"] = 0.5
    data["robots"]["radius"] = [0.1, 0.1, 0.1, 0.04, 0.04, 0.04]
    s = scenario_from_dict(data)
    m, J, L = s.robots.parameters()
    np.testing.assert_array_equal(m, np.full(6, 0.5))
    np.testing.assert_array_equal(J, [PRESETS[p].J for p in TEAM])
    np.testing.assert_array_equal(s.robots.radii(), [0.1, 0.1, 0.1, 0.04, 0.04, 0.04])
    # one name for all is as before
    data = tomllib.loads(HETEROGENEOUS.read_text())
    data["robots"]["preset"] = "epuck"
    s = scenario_from_dict(data)
    assert s.robots.preset_names() == ["epuck"] * 6
    np.testing.assert_array_equal(s.robots.parameters()[0], np.full(6, PRESETS["epuck"].m))


def test_a_heterogeneous_team_settles_within_each_robots_wheel_limits(heterogeneous):
    s, built, traj, m = heterogeneous
    assert not m["diverged"]
    assert m["settling_time_s"] is not None and m["settling_time_s"] < 20.0
    assert m["shape_error"] < m["settling_threshold_m"]
    assert m["collisions"] == 0
    plant, u = np.asarray(traj.plant), np.asarray(traj.u)
    speed, torque = wheel_limit_ratios_by_robot(plant, u, s.robots.presets())
    assert np.all(speed <= 1.0 + 1e-9) and np.all(torque <= 1.0 + 1e-9), (speed, torque)
    assert m["peak_wheel_speed_ratio"] == pytest.approx(np.max(speed), rel=1e-12)
    assert m["peak_wheel_torque_ratio"] == pytest.approx(np.max(torque), rel=1e-12)
    # each robot against its own limit: the e-pucks' wheels (20.5 mm, 53 mm track) stay
    # within 2 pi rad/s, which the Burger's limit (6.67 rad/s) would not hold them to
    ep = PRESETS["epuck"]
    w = np.abs((plant[:, 3:, 3:4] + np.array([0.5, -0.5]) * ep.track * plant[:, 3:, 4:5])
               / ep.wheel_radius)
    assert np.max(w) <= ep.max_wheel_speed * (1 + 1e-9)
    assert np.max(w) > 0.9 * ep.max_wheel_speed  # the limit is reached, and held


# --- shape switching -----------------------------------------------------------------


def test_the_switching_run_settles_in_every_segment(switching):
    s, built, traj, m = switching
    segs = m["segments"]
    assert [g["start_s"] for g in segs] == [0.0, 10.0, 20.0]
    assert [g["end_s"] for g in segs] == [10.0, 20.0, 30.0]
    for g in segs:
        assert g["settling_time_s"] is not None and g["settling_time_s"] < 5.0, g
        assert g["shape_error"] < g["settling_threshold_m"], g
    last = segs[-1]
    assert m["shape_error"] == last["shape_error"]
    assert m["settling_time_s"] == pytest.approx(20.0 + last["settling_time_s"])
    assert m["collisions"] == 0 and not m["diverged"]


def test_the_target_changes_at_the_scheduled_time(switching):
    s, built, traj, m = switching
    f = built.system.formation
    assert isinstance(f, ScheduledFormation) and f.n_segments == 3
    t = np.asarray(traj.t)
    z = jnp.asarray(lookahead_points(np.asarray(traj.plant), np.asarray(built.system.robots.L)))
    each = np.stack([np.asarray(jax.vmap(f.segment(k).potential)(z)) for k in range(3)])  # (3, R)
    pot = np.asarray(traj.potential)
    for k, start in enumerate([0.0, 10.0, 20.0]):
        end = start + 10.0
        inside = (t >= start - 1e-9) & (t < end - 1e-9)
        # the recorded potential is the segment's own while it holds
        np.testing.assert_allclose(pot[inside], each[k, inside], rtol=1e-12, atol=1e-12)
        first, last = np.nonzero(inside)[0][[0, -1]]
        # the segment's shape is what is minimised: far from it at its start (for k > 0),
        # reached by its end, while the shapes before and after are not held
        if k:
            assert each[k, first] > 1.0
        assert each[k, last] < 1e-4 * max(each[k, first], 1.0)
        others = [j for j in range(3) if j != k]
        assert np.all(each[others, last] > 1.0)
    # the jump happens at the first record from 10 s on
    i = int(np.searchsorted(t, 10.0 - 1e-9))
    assert pot[i - 1] < 1e-6 < 1.0 < pot[i]


def test_a_scheduled_formations_gradient_and_rate_are_those_of_its_potential():
    n = 5
    rng = np.random.default_rng(4)
    a, b = regular_polygon(n, 1.0), rng.normal(size=(n, 2))
    c = np.stack([np.arange(n) * 0.5, np.zeros(n)], 1)
    families = {
        "distance": [polynomial_formation(distance_table(p), kappa=0.3, c=1.0) for p in (a, b, c)],
        "displacement": [displacement_formation(p) for p in (a, b, c)],
        "bearing": [bearing_formation(p, scale_edge=(0, 1)) for p in (a, b, c)],
    }
    z, zd = jnp.asarray(rng.normal(size=(n, 2))), jnp.asarray(rng.normal(size=(n, 2)))
    for name, segs in families.items():
        f = scheduled_formation(segs, [0.0, 1.5, 4.0])
        for t, k in ((0.0, 0), (1.4999, 0), (1.5, 1), (3.0, 1), (4.0, 2), (99.0, 2)):
            assert int(f.index(t)) == k
            g, gd = f.gradient_rate_at(t, z, zd)
            want, want_d = jax.jvp(jax.grad(lambda x, t=t, f=f: f.potential_at(t, x)), (z,), (zd,))
            np.testing.assert_allclose(np.asarray(g), np.asarray(want), rtol=1e-12, atol=1e-12,
                                       err_msg=f"{name} t={t}")
            np.testing.assert_allclose(np.asarray(gd), np.asarray(want_d), rtol=1e-12,
                                       atol=1e-12, err_msg=f"{name} t={t}")
            assert float(f.potential_at(t, z)) == pytest.approx(float(segs[k].potential(z)))
        # without a time: the first segment
        assert float(f.potential(z)) == pytest.approx(float(segs[0].potential(z)))
        np.testing.assert_array_equal(f.shape_pairs()[2], segs[0].shape_pairs()[2])
        assert len(f.segment_pairs()) == 3
        # it is a pytree: jit and vmap over times
        pots = jax.jit(jax.vmap(f.potential_at, in_axes=(0, None)))(jnp.array([0.0, 2.0, 5.0]), z)
        np.testing.assert_allclose(np.asarray(pots), [float(s.potential(z)) for s in segs])
    with pytest.raises(ScheduleStructureError):
        scheduled_formation([families["distance"][0], polynomial_formation(distance_table(a[:4]))],
                            [0.0, 1.0])
    with pytest.raises(ScheduleStructureError):
        scheduled_formation([families["distance"][0], families["displacement"][0]], [0.0, 1.0])


def test_a_switching_batch_of_eight_matches_single_runs():
    data = tomllib.loads(SWITCHING.read_text())
    data["simulation"]["duration"] = 3.0
    data["formation"]["schedule"][0]["time"] = 1.0
    data["formation"]["schedule"][1]["time"] = 2.0
    builts = []
    for seed in range(8):
        data["robots"]["random"]["seed"] = seed
        builts.append(build(scenario_from_dict(data)))
    cfg = builts[0].cfg._replace(stages="looped")  # compiled once: less to compile
    sb = jax.tree.map(lambda *xs: jnp.stack(xs), *[b.system for b in builts])
    pb = jnp.stack([b.plant0 for b in builts])
    keys = jnp.stack([b.key for b in builts])
    # a time-dependent formation does not run on lanes: the batch runs with vmap
    feats = sim.system_features(sb)
    flags = sim_batch.lane_flags(sb)
    leaves, tree = jax.tree.flatten(sb)
    shared = jax.tree.unflatten(
        tree, [x if fl else np.asarray(x)[0] for x, fl in zip(leaves, flags, strict=True)])
    with pytest.raises(lanes.NotLaneable):
        sim_batch.lanes_call(shared, pb, keys, cfg._replace(features=feats), feats, flags)
    got = sim.simulate_batch(sb, pb, keys, cfg)
    for k, b in enumerate(builts):
        one = sim.simulate_jit(b.system, b.plant0, b.key, cfg)
        for name in ("plant", "u", "potential"):
            np.testing.assert_allclose(np.asarray(getattr(got, name))[k],
                                       np.asarray(getattr(one, name)), rtol=1e-9, atol=1e-10,
                                       err_msg=f"member {k}: {name}")
    pot = np.asarray(got.potential)
    t = np.asarray(got.t)[0]
    i = int(np.searchsorted(t, 1.0 - 1e-9))
    assert np.all(pot[:, i] > pot[:, i - 1])  # every member's target changed at 1 s


# --- bad input -----------------------------------------------------------------------


def _replace(path: Path, old: str, new: str) -> str:
    text = path.read_text()
    assert old in text, old
    return text.replace(old, new, 1)


BURGERS_AND_EPUCKS = ('["turtlebot3_burger", "turtlebot3_burger", "turtlebot3_burger", '
                      '"epuck", "epuck", "epuck"]')
BAD = {
    "preset list too short": (HETEROGENEOUS, BURGERS_AND_EPUCKS, '["turtlebot3_burger", "epuck"]',
                              "robots.preset has 2 names for robots.count = 6"),
    "unknown preset in the list": (HETEROGENEOUS, '"epuck", "epuck", "epuck"]',
                                   '"epuck", "epuk", "epuck"]',
                                   'robots.preset[4] = "epuk": unknown robot preset'),
    "a preset without wheels": (HETEROGENEOUS, '"epuck", "epuck", "epuck"]',
                                '"epuck", "paper", "epuck"]',
                                "robot 5 (robots.preset[4] = 'paper') has none"),
    "times out of order": (SWITCHING, "time = 20.0", "time = 5.0",
                           "formation.schedule[1].time = 5 is not after"),
    "a time of 0": (SWITCHING, "time = 10.0", "time = 0.0",
                    "formation.schedule[0].time = 0.0: a schedule entry starts after t = 0"),
    "a negative time": (SWITCHING, "time = 10.0", "time = -2.0",
                        "formation.schedule[0].time = -2.0"),
    "a time at the end": (SWITCHING, "time = 20.0", "time = 30.0",
                          "formation.schedule[1].time = 30 is not before the end of the run"),
    "a segment for another robot count": (SWITCHING, "points = [[-0.809, -0.588], ", "points = [",
                                          "formation.schedule[1] (from t = 20 s"),
    "a hexagon segment for five robots": (
        SWITCHING, 'count = 6\npreset = "paper"', 'count = 5\npreset = "paper"',
        "formation.shape = 'hexagon' needs robots.count = 6, got 5"),
    "an unknown key": (SWITCHING, "spacing = 0.5", "spacing = 0.5\nradiuss = 2.0",
                       "unknown key 'formation.schedule[0].radiuss'"),
    "another kind": (SWITCHING, "spacing = 0.5", 'spacing = 0.5\nkind = "displacement"',
                     "formation.schedule[0].kind = 'displacement' but formation.kind"),
    "another graph": (SWITCHING, "spacing = 0.5", 'spacing = 0.5\ngraph = "knn"',
                      "formation.schedule[0].graph = 'knn' but formation.graph"),
    "no time": (SWITCHING, "time = 10.0\n", "", "missing key 'formation.schedule[0].time'"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_input_is_refused_in_one_line(capsys, tmp_path, case):
    path, old, new, says = BAD[case]
    text = _replace(path, old, new)
    if case == "a hexagon segment for five robots":  # the base for five, the segment not
        text = text.replace('shape = "hexagon"', 'shape = "polygon"').replace(
            'shape = "line"', 'shape = "hexagon"')
    f = tmp_path / "bad.toml"
    f.write_text(text)
    out = tmp_path / "out"
    code, stdout, err = cli(capsys, "run", f, "--out", out)
    lines = err.strip().splitlines()
    assert code == 2, (code, stdout, err)
    assert len(lines) == 1 and lines[0].startswith(f"error: {f}: "), err
    assert "Traceback" not in stdout + err
    assert says in lines[0], lines[0]
    assert not out.exists()
