"""Safety metrics (contact events, clearances, wheel limits) and the scene in results,
figures and animations.

Contact events are checked on hand-made trajectories (discs crossing, staying overlapped,
touching twice, walls and obstacles), on both ways of finding the pairs (all pairs at once
and a k-d tree per record) against a brute-force count, for a large swarm without an
N x N array, and on a TurtleBot3 run from a scenario file against the same quantities
computed by hand from its result file.
"""

import json
import time
import tracemalloc
from collections import namedtuple

import numpy as np
import pytest
from conftest import cli

from phalanx.analysis import metrics as M
from phalanx.model.robots import PRESETS
from phalanx.model.scene import (
    Scene,
    closest_pair,
    obstacle_clearances,
    pair_clearances,
    wall_clearances,
)

BURGER = PRESETS["turtlebot3_burger"]


def plant_of(xy) -> np.ndarray:
    """Plant states (R, N, 5) at centres xy (R, N, 2), heading 0, at rest."""
    xy = np.asarray(xy, float)
    return np.concatenate([xy, np.zeros(xy.shape[:2] + (3,))], axis=-1)


def metrics_of(xy, scene, preset=None, cstate=None) -> dict:
    plant = plant_of(xy)
    return M.safety_metrics(plant, np.zeros(plant.shape[:2] + (2,)), scene, preset, cstate)


def brute_force(xy, scene) -> tuple[int, float]:
    """(events, min clearance) by every clearance of every record, one record at a time."""
    events, low, before = 0, np.inf, None
    for p in np.asarray(xy, float):
        c = np.concatenate([pair_clearances(p, scene.radius),
                            obstacle_clearances(p, scene).ravel(),
                            wall_clearances(p, scene).ravel()])
        if c.size:
            low = min(low, float(c.min()))
        hit = c < 0
        if before is not None:
            events += int(np.sum(hit & ~before))
        before = hit
    return events, low


@pytest.fixture(params=["dense", "kdtree"])
def pair_path(request, monkeypatch):
    """Run a test with all pairs compared at once, and again with a k-d tree per record."""
    if request.param == "kdtree":
        monkeypatch.setattr(M, "_DENSE_MAX_N", 0)
    return request.param


def two_discs(gaps) -> np.ndarray:
    """Two discs on the x axis, centres ``gap`` apart at each record: (R, 2, 2)."""
    g = np.asarray(gaps, float)
    return np.stack([np.zeros((len(g), 2)), np.c_[g, np.zeros(len(g))]], axis=1)


# --- contact events -----------------------------------------------------------------


def test_two_discs_crossing_are_one_event(pair_path):
    scene = Scene(np.array([0.1, 0.1]))
    gaps = np.linspace(1.0, -1.0, 41)  # through each other and out the other side
    m = metrics_of(two_discs(gaps), scene)
    assert m["collisions"] == 1
    assert m["min_clearance"] == pytest.approx(np.min(np.abs(gaps)) - 0.2)
    assert m["min_distance"] == pytest.approx(np.min(np.abs(gaps)))


def test_an_overlap_that_lasts_is_one_event(pair_path):
    scene = Scene(np.array([0.1, 0.15]))
    gaps = np.r_[np.linspace(1.0, 0.1, 10), np.full(30, 0.1)]  # overlapped to the end
    m = metrics_of(two_discs(gaps), scene)
    assert m["collisions"] == 1
    assert m["min_clearance"] == pytest.approx(0.1 - 0.25)


def test_touching_twice_is_two_events_and_touching_is_no_contact(pair_path):
    scene = Scene(np.array([0.1, 0.1]))
    gaps = [1.0, 0.19, 0.5, 0.2, 0.15, 0.18, 0.6]  # 0.2: touching (clearance 0), not overlap
    m = metrics_of(two_discs(gaps), scene)
    assert m["collisions"] == 2
    assert m["min_clearance"] == pytest.approx(0.15 - 0.2)
    assert metrics_of(two_discs([1.0, 0.2, 1.0]), scene)["collisions"] == 0
    assert metrics_of(two_discs([1.0, 0.2, 1.0]), scene)["min_clearance"] == pytest.approx(0.0)


def test_an_overlap_at_the_first_record_is_no_event(pair_path):
    scene = Scene(np.array([0.1, 0.1]))
    assert metrics_of(two_discs([0.1, 0.1, 0.5, 0.1]), scene)["collisions"] == 1


def test_wall_contacts_count_each_wall():
    scene = Scene(np.array([0.1]), arena=np.array([-1.0, 1.0, -1.0, 1.0]))
    x = np.r_[np.linspace(0.0, 0.95, 20), np.linspace(0.95, 0.0, 20)]
    m = metrics_of(np.c_[x, np.zeros_like(x)][:, None, :], scene)
    assert m["collisions"] == 1
    assert m["min_clearance"] == pytest.approx(1.0 - 0.95 - 0.1)
    # into the corner: the right and top walls, one event each; a second visit counts again
    path = np.array([[0.0, 0.0], [0.95, 0.95], [0.95, 0.95], [0.0, 0.0], [0.95, 0.0]])
    m = metrics_of(path[:, None, :], scene)
    assert m["collisions"] == 3
    assert m["min_clearance"] == pytest.approx(-0.05)


def test_obstacle_contacts_circle_and_polygon():
    square = np.array([[2.0, -0.5], [3.0, -0.5], [3.0, 0.5], [2.0, 0.5]])
    scene = Scene(np.array([0.1]), circles=np.array([[0.0, 0.0, 0.3]]), polygons=(square,))
    x = np.linspace(-1.0, 4.0, 101)  # along y = 0 through both
    m = metrics_of(np.c_[x, np.zeros_like(x)][:, None, :], scene)
    assert m["collisions"] == 2
    # deepest: the centre of the circle (-0.3 - 0.1), the middle of the square (-0.5 - 0.1)
    assert m["min_clearance"] == pytest.approx(-0.6)
    # passing beside both: no contact, the clearance is the gap to the square's edge
    m = metrics_of(np.c_[x, np.full_like(x, 0.65)][:, None, :], scene)
    assert m["collisions"] == 0
    assert m["min_clearance"] == pytest.approx(0.65 - 0.5 - 0.1)


def test_pairs_obstacles_and_walls_together_match_brute_force(pair_path):
    rng = np.random.default_rng(3)
    n, r = 9, 60
    steps = rng.normal(scale=0.15, size=(r, n, 2))
    xy = np.cumsum(steps, axis=0) + rng.uniform(-1.5, 1.5, size=(1, n, 2))
    tri = np.array([[0.5, 0.5], [1.2, 0.6], [0.7, 1.3]])
    scene = Scene(rng.uniform(0.08, 0.25, n), circles=np.array([[-0.8, 0.2, 0.4]]),
                  polygons=(tri,), arena=np.array([-2.0, 2.0, -2.0, 2.0]))
    events, low = brute_force(xy, scene)
    m = metrics_of(xy, scene)
    assert events > 3  # the walk does hit things
    assert m["collisions"] == events
    assert m["min_clearance"] == pytest.approx(low)


def test_closest_pair_with_unequal_radii():
    rng = np.random.default_rng(7)
    p = rng.uniform(0, 3, size=(200, 2))
    rho = rng.uniform(0.01, 0.3, 200)
    c, d = closest_pair(p, rho)
    i, j = np.triu_indices(200, 1)
    dist = np.linalg.norm(p[i] - p[j], axis=1)
    assert c == pytest.approx(float(np.min(dist - rho[i] - rho[j])))
    assert d == pytest.approx(float(dist.min()))
    assert closest_pair(p[:1], rho[:1]) == (np.inf, np.inf)


def test_large_swarm_is_quick_and_needs_no_n_by_n_array():
    n = 2000
    g = np.stack(np.meshgrid(np.arange(45.0), np.arange(45.0)), -1).reshape(-1, 2)[:n]
    xy = np.repeat(g[None], 4, axis=0)
    xy[1, 1] = g[0] + [0.05, 0.0]  # robot 2 onto robot 1
    xy[2, 1] = g[0] + [0.05, 0.0]  # (still: the same event)
    xy[2, 3] = g[2] + [0.0, 0.12]  # robot 4 onto robot 3
    xy[3, 0] = [-0.3, 5.0]  # robot 1 into the left wall
    scene = Scene(np.full(n, 0.1), circles=np.array([[20.5, 20.5, 0.2]]),
                  arena=np.array([-0.35, 45.0, -0.5, 45.0]))
    tracemalloc.start()
    t0 = time.perf_counter()
    m = metrics_of(xy, scene)
    wall = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert m["collisions"] == 3
    assert m["min_clearance"] == pytest.approx(0.05 - 0.2)
    assert m["min_distance"] == pytest.approx(0.05)
    assert wall < 5.0
    assert peak < n * n * 8 / 4, f"{peak / 1e6:.0f} MB: an N x N array?"
    assert M.min_robot_distance(plant_of(xy)) == pytest.approx(0.05)


# --- wheel limits, the filter's counter ---------------------------------------------


def test_wheel_ratios_by_hand_for_a_turtlebot3():
    R, W = BURGER.wheel_radius, BURGER.track
    plant = np.zeros((3, 2, 5))
    plant[1, 0, 3:] = [0.2, 1.0]  # v [m/s], omega [rad/s]
    plant[2, 1, 3:] = [-0.1, -2.5]
    u = np.zeros((3, 2, 2))
    u[0, 1] = [10.0, -0.5]  # F [N], tau [N m]
    u[2, 0] = [-3.0, 0.2]
    speed, torque = M.wheel_limit_ratios(plant, u, BURGER)
    w = max(abs(0.2 + 1.0 * W / 2), abs(0.2 - 1.0 * W / 2),
            abs(-0.1 - 2.5 * W / 2), abs(-0.1 + 2.5 * W / 2)) / R
    tw = max(abs(0.5 * (10.0 * R - 2 * 0.5 * R / W)), abs(0.5 * (10.0 * R + 2 * 0.5 * R / W)),
             abs(0.5 * (-3.0 * R + 2 * 0.2 * R / W)), abs(0.5 * (-3.0 * R - 2 * 0.2 * R / W)))
    assert speed == pytest.approx(w / (0.22 / 0.033), rel=1e-12)
    assert torque == pytest.approx(tw / 1.4, rel=1e-12)
    assert M.wheel_limit_ratios(plant, u, PRESETS["paper"]) == (None, None)
    assert M.wheel_limit_ratios(plant, u, None) == (None, None)


def test_infeasible_steps_read_from_the_controller_state_when_it_has_them():
    scene = Scene(np.array([0.1, 0.1]))
    xy = two_discs([1.0, 1.0])
    State = namedtuple("State", "infeasible other")
    assert metrics_of(xy, scene, cstate=State(np.array([2, 0, 3]), 1.0))[
        "safety_infeasible_steps"] == 5.0
    assert metrics_of(xy, scene, cstate=namedtuple("Plain", "x")(1.0))[
        "safety_infeasible_steps"] == 0.0
    assert metrics_of(xy, scene, cstate=None)["safety_infeasible_steps"] == 0.0


# --- a run from a scenario file ------------------------------------------------------

SCENARIO = """
name = "burgers_among_obstacles"

[robots]
count = 4
preset = "turtlebot3_burger"
poses = [[0.9, -1.2, 0.3], [1.35, 0.6, 2.0], [-1.5, 1.5, -0.8], [-0.75, -0.3, 1.2]]

[formation]
shape = "polygon"
radius = 0.6

[controller]
kind = "kinematic"
limits = "turtlebot3_burger"

[actuators]
wheels = true

[simulation]
loop = "sampled"
dt = 0.05
substeps = 2
duration = 2.0

[[obstacles]]
kind = "circle"
center = [0.0, 0.0]
radius = 0.15

[[obstacles]]   # in robot 2's way: no filter, so it drives into it
kind = "circle"
center = [1.0, 0.6]
radius = 0.05

[[obstacles]]
kind = "polygon"
vertices = [[-1.0, -1.6], [-0.4, -1.6], [-0.4, -1.1]]

[arena]
x = [-2.5, 2.5]
y = [-2.2, 2.2]

"""


def test_run_from_a_scenario_file_writes_safety_metrics_and_draws_the_scene(tmp_path, capsys):
    from phalanx.io.plotting import plot_trajectory
    from phalanx.io.results import load_result

    path = tmp_path / "burgers.toml"
    path.write_text(SCENARIO)
    out = tmp_path / "out"
    code, _, err = cli(capsys, "run", path, "--out", out, "--quiet")
    assert code == 0, err
    m = json.loads((out / "metrics.json").read_text())
    for k in ("collisions", "min_clearance", "peak_wheel_speed_ratio",
              "peak_wheel_torque_ratio", "safety_infeasible_steps"):
        assert k in m, k
    for f in ("trajectory.png", "report.html", "result.nc"):
        assert (out / f).stat().st_size > 0, f
    assert "smallest clearance" in (out / "report.html").read_text()

    res = load_result(out / "result.nc")
    scene = res.scene
    assert scene is not None
    assert np.allclose(scene.radius, 0.105)
    assert np.allclose(scene.circles, [[0.0, 0.0, 0.15], [1.0, 0.6, 0.05]])
    assert len(scene.polygons) == 1 and np.allclose(scene.arena, [-2.5, 2.5, -2.2, 2.2])
    # the metrics again, by hand from the file
    ds = res.dataset
    xy = np.stack([ds["x"].values, ds["y"].values], -1)
    events, low = brute_force(xy, scene)
    assert m["collisions"] == events >= 1  # robot 2 and the small disc
    assert m["min_clearance"] == pytest.approx(low) and low < 0
    R, W = BURGER.wheel_radius, BURGER.track
    v, om, u = ds["v"].values, ds["omega"].values, ds["u"].values
    w = np.abs(np.stack([(v + om * W / 2) / R, (v - om * W / 2) / R])).max()
    tw = np.abs(np.stack([(u[..., 0] * R + 2 * u[..., 1] * R / W) / 2,
                          (u[..., 0] * R - 2 * u[..., 1] * R / W) / 2])).max()
    assert m["peak_wheel_speed_ratio"] == pytest.approx(w / BURGER.max_wheel_speed, rel=1e-9)
    assert m["peak_wheel_torque_ratio"] == pytest.approx(tw / BURGER.max_wheel_torque, rel=1e-9)
    assert m["safety_infeasible_steps"] == 0.0

    # the trajectory figure draws the obstacles, the arena and the body discs
    import matplotlib.pyplot as plt
    from matplotlib.collections import EllipseCollection

    fig = plot_trajectory(res)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "obstacle" in labels and "arena" in labels
    discs = [c for c in ax.collections if isinstance(c, EllipseCollection)]
    assert len(discs) == 2 and all(len(c.get_offsets()) == 4 for c in discs)
    x0, x1 = ax.get_xlim()
    assert x0 <= -2.5 and x1 >= 2.5  # the whole arena is in view
    plt.close(fig)


def test_result_without_a_scene_still_loads_and_plots(tmp_path):
    """A result file of an earlier version (no ``scene`` attribute) loads, plots and
    animates, without obstacles or body discs; one with a scene round-trips it."""
    import matplotlib.pyplot as plt
    import xarray as xr
    from matplotlib.collections import EllipseCollection

    from phalanx.io.animation import FrameRenderer
    from phalanx.io.plotting import plot_trajectory
    from phalanx.io.resultfile import FORMAT_VERSION
    from phalanx.io.results import Result, load_result

    r, n = 5, 3
    t = np.linspace(0.0, 0.4, r)
    xy = np.stack([np.linspace(0, 1, r)[:, None] + np.arange(n), np.zeros((r, n))], -1)
    z = xy + [0.1, 0.0]
    ds = xr.Dataset(
        {
            "x": (("time", "robot"), xy[..., 0]), "y": (("time", "robot"), xy[..., 1]),
            "theta": (("time", "robot"), np.zeros((r, n))),
            "z": (("time", "robot", "axis"), z),
            "potential": (("time",), np.linspace(1.0, 0.1, r)),
            "target_points": (("robot", "axis"), z[-1]),
            "fail_time": (("robot",), np.full(n, np.inf)),
        },
        coords={"time": t, "robot": np.arange(1, n + 1), "axis": ["x", "y"]},
        attrs={"title": "old", "phalanx_version": "0", "format_version": FORMAT_VERSION,
               "metrics": "{}"},
    )
    old = Result(ds, {}).save(tmp_path / "old.nc")
    res = load_result(old)
    assert res.scene is None
    fig = plot_trajectory(res)
    assert not [c for c in fig.axes[0].collections if isinstance(c, EllipseCollection)]
    plt.close(fig)
    fr = FrameRenderer(res.dataset, size=160)
    assert fr.discs is None and fr.render(r - 1).shape == (160, 160, 3)
    fr.close()

    scene = Scene(np.array([0.05, 0.1, 0.2]), circles=np.array([[0.5, 2.0, 0.3]]),
                  polygons=(np.array([[3.0, 1.0], [4.0, 1.0], [3.5, 2.0]]),),
                  arena=np.array([-1.0, 5.0, -3.0, 3.0]))
    ds2 = ds.copy()
    ds2.attrs["scene"] = scene.to_json()
    back = load_result(Result(ds2, {}).save(tmp_path / "new.nc")).scene
    assert np.array_equal(back.radius, scene.radius)
    assert np.array_equal(back.circles, scene.circles)
    assert np.array_equal(back.polygons[0], scene.polygons[0])
    assert np.array_equal(back.arena, scene.arena)
    fr = FrameRenderer(load_result(tmp_path / "new.nc").dataset, size=160)
    assert fr.discs is not None
    fr.render(r - 1)
    assert np.allclose(fr.discs.get_offsets(), xy[-1])
    fr.close()


def test_overlapping_pairs_dense_and_tree_agree():
    """Small swarms compare every pair, large ones use a k-d tree: the same pairs either way."""
    from phalanx.model import scene as sc

    rng = np.random.default_rng(11)
    p = rng.uniform(0, 3.0, (300, 2))
    rho = rng.uniform(0.02, 0.08, 300)
    tree = {tuple(x) for x in sc.overlapping_pairs(p, rho)}  # 300 > DENSE_MAX_N: the tree
    i, j = np.triu_indices(300, 1)
    brute = {(int(a), int(b)) for a, b in zip(i, j, strict=True)
             if np.linalg.norm(p[a] - p[b]) < rho[a] + rho[b]}
    assert tree == brute and len(brute) > 10
    sub = sc.overlapping_pairs(p[:200], rho[:200])  # dense
    assert {tuple(x) for x in sub} == {(a, b) for a, b in brute if b < 200}
