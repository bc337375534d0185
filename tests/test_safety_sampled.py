"""The sampled form of the safety filter (``form = "sampled"``): a discrete-time CBF on the
look-ahead velocity at the end of each control period, for robots on speed-limited wheels.

Checked against the plant itself, integrated finely (RK4 at 0.25 ms, the motor envelope at
every stage, the wheel speeds held after every sub-step): over one held period the commanded
wheel torques stay inside the motors' envelope (the plant does what the filter planned), and
every barrier obeys h(k + 1) >= exp(-gamma dt) h(k) where the filter found a feasible input,
while the nominal inputs break that condition. Then whole runs of TurtleBot3 Burgers at
10, 20 and 50 Hz: no contact and h >= 0 at every step where the unfiltered runs touch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phalanx.config.scenario import build, scenario_from_dict
from phalanx.errors import ScenarioError
from phalanx.model.actuators import apply_actuators, hold_wheel_speeds, preset_actuators
from phalanx.model.robots import PRESETS, unicycle_dynamics
from phalanx.model.safety import cbf_filter
from phalanx.runner import metrics_of, simulate_built

DT = 0.05
FINE = 200  # RK4 sub-steps of the reference plant over one period


def _lookahead(plant, L):
    th = plant[..., 2]
    e = jnp.stack([jnp.cos(th), jnp.sin(th)], -1)
    ep = jnp.stack([-jnp.sin(th), jnp.cos(th)], -1)
    z = plant[..., :2] + L[:, None] * e
    zd = plant[..., 3:4] * e + (L * plant[..., 4])[:, None] * ep
    return z, zd


def _hold(plant, u, act, m, J):
    """One period of the plant under the held command u, finely; also whether the motors
    passed u unchanged at every stage."""
    h = DT / FINE

    def f(s):
        ua = apply_actuators(u, act, s)
        ds = jax.vmap(unicycle_dynamics)(s, ua, m, J)
        return ds, jnp.max(jnp.abs(ua - u), axis=-1)

    def sub(s, _):
        k1, d1 = f(s)
        k2, d2 = f(s + 0.5 * h * k1)
        k3, d3 = f(s + 0.5 * h * k2)
        k4, d4 = f(s + h * k3)
        s = hold_wheel_speeds(s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), act)
        return s, jnp.maximum(jnp.maximum(d1, d2), jnp.maximum(d3, d4))

    s, dev = jax.lax.scan(sub, plant, None, length=FINE)
    return s, jnp.max(dev, axis=0)


@pytest.fixture(scope="module")
def burger_periods():
    """400 random scenes of six Burgers near each other, a disc and the walls, each with
    large random nominal commands: (h(k), h(k+1) filtered, h(k+1) nominal, feasible, free,
    largest |u reaching the plant - u| per robot over the period)."""
    n = 6
    p = PRESETS["turtlebot3_burger"]
    act = preset_actuators(p, n)
    L, m, J = np.full(n, p.L), np.full(n, p.m), np.full(n, p.J)
    filt = cbf_filter(radius=np.full(n, p.radius), L=L, m=m, J=J, circles=[(0.0, 0.0, 0.2)],
                      arena=(-1.0, 1.0, -1.0, 1.0), gamma=3.0, margin=0.02, range_m=1.5,
                      neighbors=6, form="sampled", actuators=act)
    Lj, mj, Jj = (jnp.asarray(x) for x in (L, m, J))
    R, W, wm = p.wheel_radius, p.track, p.max_wheel_speed

    def scene(plant, u_nom):
        z, zd = _lookahead(plant, Lj)
        u, ok = filt.filter_held(z, zd, plant[:, 2], plant[:, 3], plant[:, 4], u_nom, DT)
        free = jnp.all(u == u_nom, axis=-1)
        nxt, dev = _hold(plant, u, act, mj, Jj)
        raw, _ = _hold(plant, u_nom, act, mj, Jj)
        hb = filt.barriers
        return (hb(z), hb(_lookahead(nxt, Lj)[0]), hb(_lookahead(raw, Lj)[0]), ok, free, dev)

    rng = np.random.default_rng(7)
    plants, noms = [], []
    while len(plants) < 400:
        xy = rng.uniform(-0.75, 0.75, (n, 2))
        th = rng.uniform(-np.pi, np.pi, n)
        z = xy + p.L * np.stack([np.cos(th), np.sin(th)], -1)
        reach = p.radius + p.L + 0.02
        d = np.linalg.norm(z[:, None] - z[None], axis=-1) + 10 * np.eye(n)
        inner = np.all(np.abs(z) <= 1.0 - reach) and np.all(np.linalg.norm(z, axis=1) > 0.2 + reach)
        if not (inner and d.min() > 2 * reach):  # every barrier positive at the start
            continue
        w = rng.uniform(-wm, wm, (n, 2))  # wheel speeds inside the box
        v, om = R * (w[:, 0] + w[:, 1]) / 2, R * (w[:, 0] - w[:, 1]) / W
        plants.append(np.concatenate([xy, th[:, None], v[:, None], om[:, None]], 1))
        noms.append(rng.normal(0, [5.0, 0.3], (n, 2)))
    out = jax.jit(jax.vmap(scene))(jnp.asarray(np.stack(plants)), jnp.asarray(np.stack(noms)))
    return filt, [np.asarray(o) for o in out]


def test_the_plant_does_what_the_sampled_filter_plans(burger_periods):
    """Where the filter acts, its command stays inside the motor envelope for the whole
    period: the plant receives exactly the planned (F, tau)."""
    _, (_, _, _, ok, free, dev) = burger_periods
    acted = ok & ~free
    assert acted.sum() > 500  # the scenes make it act
    assert np.max(dev[acted]) < 1e-9
    assert np.max(dev[free]) > 1.0  # the nominal commands are far outside the envelope


def test_sampled_filter_keeps_the_discrete_barrier_condition(burger_periods):
    """h(k + 1) >= exp(-gamma dt) h(k) for every pair, the disc and each wall, with a
    tolerance of 2e-4 m^2 (the O(dt^3) of the velocity ramp's curved path); the nominal
    commands break it by more than 1e-3 in many scenes."""
    filt, (h0, h1, hr, ok, _, _) = burger_periods
    decay = np.exp(-float(filt.gamma) * DT)
    act = np.isfinite(h0)
    # a pair's row needs both robots feasible; rows are per robot, pairs listed twice
    scene_ok = np.all(ok, axis=1)
    h0 = np.where(act, h0, 0.0)
    slack = np.where(act, h1 - decay * h0, np.inf)[scene_ok]
    raw = np.where(act, hr - decay * h0, np.inf)[scene_ok]
    assert np.min(slack) > -2e-4
    assert np.sum(np.min(raw, axis=(1, 2)) < -1e-3) > 50
    assert scene_ok.mean() > 0.9


def test_sampled_filter_leaves_a_free_robot_alone():
    """Far from everything every velocity the wheels allow keeps every barrier: the nominal
    command passes unchanged (bit for bit), however large."""
    n = 2
    p = PRESETS["turtlebot3_burger"]
    filt = cbf_filter(radius=np.full(n, p.radius), L=np.full(n, p.L), m=np.full(n, p.m),
                      J=np.full(n, p.J), gamma=3.0, margin=0.02, range_m=1.5, form="sampled",
                      actuators=preset_actuators(p, n))
    z = jnp.array([[0.0, 0.0], [5.0, 0.0]])
    u_nom = jnp.array([[40.0, 1.0], [-3.0, 0.02]])
    zero = jnp.zeros(n)
    u, ok = jax.jit(filt.filter_held, static_argnums=())(z, jnp.zeros((n, 2)), zero, zero,
                                                         zero, u_nom, DT)
    assert bool(jnp.all(ok)) and np.array_equal(np.asarray(u), np.asarray(u_nom))


def _burgers(controller: str, safety: bool, hz: float, seed: int = 2):
    dt = 1.0 / hz
    return {
        "name": "burgers", "description": "six Burgers, random start, disc in the middle",
        "robots": {"count": 6, "preset": "turtlebot3_burger",
                   "random": {"seed": seed, "x": [-2.0, 2.0], "y": [-2.0, 2.0]}},
        "formation": {"shape": "hexagon", "radius": 1.0},
        "controller": {"kind": controller, "limits": "turtlebot3_burger",
                       "gradient_limit": "auto"},
        "actuators": {"wheels": True},
        "obstacles": [{"kind": "circle", "center": [0.0, 0.0], "radius": 0.3}],
        "arena": {"x": [-3.5, 3.5], "y": [-3.5, 3.5]},
        "safety": {"kind": "cbf"} if safety else {"kind": "none"},
        "simulation": {"loop": "sampled", "dt": dt, "substeps": max(1, round(dt / 0.01)),
                       "duration": 30.0, "record_every": 1},
        "outputs": {"plots": False, "report": False},
    }


@pytest.mark.parametrize("hz", [pytest.param(10.0, marks=pytest.mark.slow), 20.0,
                                pytest.param(50.0, marks=pytest.mark.slow)])
def test_burgers_with_the_filter_never_touch(hz):
    """PD on six Burgers from a start whose unfiltered run has contacts: with the filter
    (``form = "auto"`` resolves to ``sampled``) the discrete barrier condition at every
    feasible step, h >= 0 once the start's overlaps of the margin have recovered, no contact,
    the wheel limits kept, and the hexagon still forms."""
    b0 = build(scenario_from_dict(_burgers("pd_gradient", False, hz)))
    m0 = metrics_of(b0, simulate_built(b0)[0])
    assert m0["collisions"] > 0
    b = build(scenario_from_dict(_burgers("pd_gradient", True, hz)))
    assert b.system.controller.safety.form == "sampled"
    traj, _ = simulate_built(b)
    m = metrics_of(b, traj)
    safety, L = b.system.controller.safety, b.system.robots.L
    h = np.asarray(jax.jit(jax.vmap(lambda p: safety.barriers(_lookahead(p, L)[0])))(
        jnp.asarray(traj.plant)))
    # per step: h(k + 1) >= exp(-gamma dt) h(k) for each robot's rows where its filter (and,
    # for a pair, the other robot's) had a feasible input; the O(dt^3) tolerance in m^2
    n = h.shape[1]
    ok = np.asarray(traj.aux["safety_feasible"])[:-1] > 0.5  # (steps, N)
    both = np.concatenate([ok[:, :, None] & ok[:, None, :],
                           np.repeat(ok[:, :, None], h.shape[2] - n, 2)], 2)
    decay = np.exp(-float(safety.gamma) / hz)
    fin = np.isfinite(h[:-1]) & np.isfinite(h[1:])
    step = np.where(fin & both, h[1:] - decay * np.where(fin, h[:-1], 0.0), np.inf)
    assert np.min(step) >= -3e-4 * (10.0 / hz) ** 3
    # the random start keeps the bodies apart, not the look-ahead discs with their margin
    # (the first step is infeasible for a robot inside one); after that every h >= 0
    assert h[0].min() < 0 and np.min(h[np.asarray(traj.t) > 3.0]) >= 0.0
    assert m["safety_infeasible_steps"] <= 2
    assert m["collisions"] == 0 and m["min_clearance"] > 0
    assert m["peak_wheel_speed_ratio"] <= 1.0 + 1e-9 and m["peak_wheel_torque_ratio"] <= 1.0
    assert m["settling_time_s"] is not None and not m["diverged"]


@pytest.mark.parametrize("patch, words", [
    ({"simulation": {"loop": "continuous", "dt": 0.01, "duration": 1.0}},
     "set simulation.loop = 'sampled'"),
    ({"actuators": {"wheels": False}}, "needs every robot on wheels"),
])
def test_sampled_form_where_it_cannot_apply_is_refused_in_one_line(patch, words):
    d = _burgers("pd_gradient", True, 20.0)
    d["safety"] = {"kind": "cbf", "form": "sampled"}
    d.update(patch)
    with pytest.raises((ScenarioError, ValueError)) as e:
        build(scenario_from_dict(d))
    msg = str(e.value)
    assert words in msg and "\n" not in msg


def test_auto_form_is_dynamic_where_the_sampled_form_does_not_apply():
    d = _burgers("pd_gradient", True, 20.0)
    d["simulation"] = {"loop": "continuous", "dt": 0.01, "duration": 1.0}
    assert build(scenario_from_dict(d)).system.controller.safety.form == "dynamic"


def test_the_turtlebot3_example_touches_without_its_filter():
    """examples/safety/turtlebot3_cbf.toml says its unfiltered run has a contact (the filtered
    run's claims are in tests/test_example_claims.py)."""
    from pathlib import Path

    from phalanx.config.scenario import load_scenario

    s = load_scenario(Path(__file__).parents[1] / "examples/safety/turtlebot3_cbf.toml")
    b = build(s.model_copy(update={"safety": s.safety.model_copy(update={"kind": "none"})}))
    m = metrics_of(b, simulate_built(b)[0])
    assert m["collisions"] >= 1 and m["min_clearance"] < -0.1


def test_the_safety_study_script_runs_and_its_filter_rows_have_no_contact(tmp_path):
    """examples/studies/safety_study.py, cut to two starts of six Burgers under PD: it writes
    its table and figures, and (as its README table says) the filtered runs have no contact
    where the unfiltered ones do."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).parents[1] / "examples/studies/safety_study.py"
    spec = importlib.util.spec_from_file_location("safety_study", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(["--starts", "2", "--robots", "turtlebot3_burger", "--sizes", "6",
              "--controllers", "pd_gradient", "--out", str(tmp_path)])
    rows = json.loads((tmp_path / "safety_study.json").read_text())
    table = (tmp_path / "safety_study.md").read_text()
    assert [r["filter"] for r in rows] == ["none", "cbf"] and "| turtlebot3_burger | 6 |" in table
    none, cbf = rows
    assert none["runs_with_collision"] >= 1 and cbf["collisions"] == 0
    assert cbf["min_clearance_p5"] > 0
