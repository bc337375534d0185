"""Actuator limits, in the loop and in the controllers.

- the sampled loop holds every wheel within its speed limit (motors at every RK4 stage,
  wheel speeds projected after every sub-step), and is unchanged where there is no limit;
- the bounded formation gradient f_b and its rate f_b' (finite differences);
- the back-calculation anti-windup keeps the integral (24) bounded under saturation;
- the saturation-aware adaptive controller's auxiliary system;
- the shipped TurtleBot3 examples settle within their limits.
"""

from __future__ import annotations

import copy
import os
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phalanx.sim as sim
from phalanx.config.controllers import parse_controller
from phalanx.config.scenario import build, scenario_from_dict
from phalanx.controllers.base import Signals
from phalanx.controllers.limits import bounded_gradient
from phalanx.errors import ScenarioError
from phalanx.model.actuators import hold_wheel_speeds, wheel_speeds
from phalanx.model.robots import PRESETS
from phalanx.model.sensing import Measurement
from phalanx.runner import once

ROBOTS = os.path.join(os.path.dirname(__file__), "..", "examples", "robots")
BURGER = PRESETS["turtlebot3_burger"]
W_MAX = BURGER.max_wheel_speed
TOL = 1e-12  # relative: the projection puts a wheel exactly at the limit, up to round-off

# three Burgers, a triangle of radius 0.5 m, starts 1 m out: the PD law with the paper's
# gains demands tens of times what the wheels can do
SMALL = {
    "name": "limits",
    "robots": {"count": 3, "preset": "turtlebot3_burger",
               "poses": [[1.0, -0.2, 0.3], [-0.6, 0.9, 2.0], [-0.4, -1.0, -0.8]]},
    "formation": {"shape": "polygon", "radius": 0.5},
    "controller": {"kind": "pd_gradient"},
    "actuators": {"wheels": True},
    "simulation": {"loop": "sampled", "dt": 0.1, "substeps": 2, "duration": 3.0},
}


def small(**controller):
    d = copy.deepcopy(SMALL)
    if controller:
        d["controller"] = controller
    b = build(scenario_from_dict(d))
    b.cfg = once(b.cfg)  # looped RK4 stages and sub-steps: the same RK4, compiled faster
    return b


@pytest.fixture(scope="module")
def pd_run():
    b = small()
    return b, sim.simulate_jit(b.system, b.plant0, b.key, b.cfg)


def peak_wheel_speed(plant):
    w = wheel_speeds(plant[..., 3], plant[..., 4], BURGER.wheel_radius, BURGER.track)
    return float(np.max(np.abs(np.asarray(w))))


# --- the sampled loop --------------------------------------------------------------------


def test_sampled_loop_holds_wheel_speeds_within_the_limit(pd_run):
    b, traj = pd_run
    plant = np.asarray(traj.plant)
    assert peak_wheel_speed(plant) <= W_MAX * (1 + TOL)
    assert peak_wheel_speed(plant) > 0.999 * W_MAX  # the demand does drive them to it
    # the commands ask for far more than the motors give, and the motors stay in their
    # envelope: |tau_wheel| <= stall torque at every record
    u = np.asarray(traj.u)
    tw = np.stack([0.5 * (u[..., 0] * BURGER.wheel_radius + 2 * u[..., 1] * BURGER.wheel_radius
                          / BURGER.track),
                   0.5 * (u[..., 0] * BURGER.wheel_radius - 2 * u[..., 1] * BURGER.wheel_radius
                          / BURGER.track)], -1)
    assert np.max(np.abs(tw)) <= BURGER.max_wheel_torque * (1 + 1e-9)
    assert np.max(np.abs(np.asarray(traj.u_cmd))) > 5 * np.max(np.abs(u))


def test_without_a_wheel_speed_limit_the_held_input_is_what_it_was(pd_run):
    b, traj = pd_run
    act = b.system.actuators
    # no envelope (max_wheel_speed None): the actuators' output at the start is held
    s_none = b.system._replace(actuators=act._replace(max_wheel_speed=None))
    # an infinite limit: the motors act at every stage, with constant bounds: the same
    s_inf = b.system._replace(actuators=act._replace(max_wheel_speed=jnp.full(3, np.inf)))
    a = sim.simulate_jit(s_none, b.plant0, b.key, b.cfg)
    c = sim.simulate_jit(s_inf, b.plant0, b.key, b.cfg)
    np.testing.assert_allclose(np.asarray(c.plant), np.asarray(a.plant), rtol=1e-13, atol=1e-15)
    assert peak_wheel_speed(np.asarray(a.plant)) > 2 * W_MAX  # the limit is not enforced
    # without actuators (Features.actuators off) the command itself is held: the wheels
    # follow the command, far beyond the limit, and the record u is the command
    off = b.cfg._replace(features=sim.Features(noise=False, disturbance=False,
                                               random_disturbance=False, failures=False,
                                               actuators=False))
    d = sim.simulate_jit(b.system, b.plant0, b.key, off)
    np.testing.assert_array_equal(np.asarray(d.u), np.asarray(d.u_cmd))
    assert peak_wheel_speed(np.asarray(d.plant)) > 5 * W_MAX


def test_wheel_speed_projection():
    act = small().system.actuators
    v, w = np.array([0.1, 0.5, -0.3]), np.array([0.5, 0.0, 6.0])
    plant = jnp.asarray(np.stack([np.zeros(3), np.zeros(3), np.zeros(3), v, w], 1))
    out = np.asarray(hold_wheel_speeds(plant, act))
    np.testing.assert_array_equal(out[0], np.asarray(plant)[0])  # within: unchanged
    ws = np.asarray(wheel_speeds(out[:, 3], out[:, 4], BURGER.wheel_radius, BURGER.track))
    ws0 = np.asarray(wheel_speeds(v, w, BURGER.wheel_radius, BURGER.track))
    np.testing.assert_allclose(ws, np.clip(ws0, -W_MAX, W_MAX), rtol=1e-14)
    np.testing.assert_array_equal(out[:, :3], 0.0)


@pytest.mark.skipif(not os.environ.get("PHALANX_SLOW_TESTS"),
                    reason="compiles the lanes layout (about 1 min): set PHALANX_SLOW_TESTS=1")
def test_lanes_layout_matches_vmap_with_the_motors():
    from phalanx.sim import batch as sim_batch

    b = small()
    b.cfg = b.cfg._replace(stages="unrolled")  # as batches run
    n = 8
    scale = jnp.linspace(0.8, 1.2, n)
    sb = jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), b.system)
    sb = sb._replace(robots=sb.robots._replace(m=sb.robots.m * scale[:, None]))
    pb = jnp.broadcast_to(b.plant0, (n,) + b.plant0.shape)
    cfg = b.cfg._replace(n_records=6, record_every=2)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    feats = sim.system_features(sb)
    if not sim_batch.lanes_supported(feats, cfg):
        pytest.skip("no lanes layout for this configuration")
    from lanes_pair import lanes_and_vmap

    got, want = lanes_and_vmap(sb, pb, keys, cfg)
    np.testing.assert_allclose(np.asarray(got.plant), np.asarray(want.plant), rtol=1e-9,
                               atol=1e-11)
    assert peak_wheel_speed(np.asarray(got.plant)) <= W_MAX * (1 + TOL)


# --- the bounded gradient -----------------------------------------------------------------


def test_bounded_gradient_rate_against_finite_differences():
    rng = np.random.default_rng(11)
    n = 64
    f = rng.normal(size=(n, 2)) * np.exp(rng.uniform(-4, 3, (n, 1)))  # |f| from ~0.02 to ~20
    f[0] = 0.0  # the origin, where the bound is smooth too
    f[1] = [1e-9, -2e-9]
    fdot = rng.normal(size=(n, 2))
    f_max = jnp.asarray(rng.uniform(0.1, 2.0, n))
    sig = bounded_gradient(Signals(jnp.asarray(f), jnp.asarray(fdot)), f_max)
    h = 1e-6

    def fb(x):
        return np.asarray(bounded_gradient(Signals(jnp.asarray(x), jnp.zeros((n, 2))), f_max).f)

    fd = (fb(f + h * fdot) - fb(f - h * fdot)) / (2 * h)
    np.testing.assert_allclose(np.asarray(sig.fdot), fd, rtol=1e-6, atol=1e-8)
    # |f_b| = f_max tanh(|f| / f_max) < f_max, along f; the same f near 0
    r = np.linalg.norm(f, axis=1)
    rb = np.linalg.norm(np.asarray(sig.f), axis=1)
    np.testing.assert_allclose(rb, np.asarray(f_max) * np.tanh(r / np.asarray(f_max)),
                               rtol=1e-12, atol=1e-300)
    assert np.all(rb <= np.asarray(f_max) * (1 + 1e-15))
    np.testing.assert_allclose(np.sum(np.asarray(sig.f) * f, axis=1), rb * r, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(sig.f)[:2], f[:2], rtol=1e-15, atol=0)
    np.testing.assert_allclose(np.asarray(sig.fdot)[:2], fdot[:2], rtol=1e-15, atol=0)
    # autodiff agrees (jvp of f -> f_b along fdot)
    _, jv = jax.jvp(lambda x: bounded_gradient(Signals(x, jnp.zeros((n, 2))), f_max).f,
                    (jnp.asarray(f),), (jnp.asarray(fdot),))
    np.testing.assert_allclose(np.asarray(jv), np.asarray(sig.fdot), rtol=1e-12, atol=1e-14)


def test_bounded_gradient_off():
    f, fd = jnp.asarray([[3.0, -4.0]]), jnp.asarray([[1.0, 2.0]])
    assert bounded_gradient(Signals(f, fd), None) == Signals(f, fd)
    out = bounded_gradient(Signals(f, fd), jnp.asarray([np.inf]))
    np.testing.assert_array_equal(np.asarray(out.f), np.asarray(f))
    np.testing.assert_array_equal(np.asarray(out.fdot), np.asarray(fd))


# --- anti-windup of (24) ------------------------------------------------------------------


def _blocked_robot():
    """One Burger driving at its speed limit (both wheels at w_max) while the formation pulls
    it on at 1 m/s: every controller of (24) asks to speed up, the motors have no torque
    left, and f never goes away (the robot is, say, pushing against a wall)."""
    v = BURGER.max_speed
    meas = Measurement(z=jnp.zeros((1, 2)), zdot=jnp.asarray([[v, 0.0]]),
                       theta=jnp.zeros(1), v=jnp.asarray([v]), omega=jnp.zeros(1))
    return meas, Signals(jnp.asarray([[-1.0, 0.0]]), jnp.zeros((1, 2)))


def _integral_after(ctrl, seconds=20.0, dt=0.01):
    meas, sig = _blocked_robot()
    step = jax.jit(ctrl.step)
    st = ctrl.init(meas, sig)

    def body(st, _):
        _, ds, _ = step(0.0, st, meas, sig)
        return jax.tree.map(lambda a, b: a + dt * b, st, ds), None

    st, _ = jax.lax.scan(body, st, None, length=int(seconds / dt))
    _, ds, aux = step(0.0, st, meas, sig)
    err = st.error if hasattr(st, "error") else st
    derr = ds.error if hasattr(ds, "error") else ds
    return np.asarray(err.integral)[0], np.asarray(derr.integral)[0], aux


def _built(**table):
    return parse_controller(table).build(
        m_true=np.array([BURGER.m]), J_true=np.array([BURGER.J]), L=np.array([BURGER.L]),
        n=1, dtype=jnp.float64)


@pytest.mark.parametrize("kind", ["feedback_linearization", "adaptive_fuzzy_hinf"])
def test_anti_windup_keeps_the_integral_bounded(kind):
    base = {"kind": kind, "error_start": "zero"}
    if kind == "adaptive_fuzzy_hinf":
        base["model"] = {}  # the true model: the saturation error is seen as it is
    wound, _, _ = _integral_after(_built(**base))
    np.testing.assert_allclose(wound, [-20.0, 0.0], atol=1e-9)  # I = t f: winds up
    held, rate, aux = _integral_after(
        _built(**base, anti_windup=True, limits="turtlebot3_burger"))
    assert np.all(np.abs(held) < 5.0)
    assert np.all(np.abs(rate) < 1e-6)  # settled where f = (k_aw / k2) Delta a
    assert np.asarray(aux["du"])[0, 0] < 0  # still saturated: the demand is trimmed


def test_anti_windup_changes_nothing_without_saturation():
    meas = Measurement(z=jnp.asarray([[0.3, -0.1]]), zdot=jnp.asarray([[0.01, 0.02]]),
                       theta=jnp.asarray([0.4]), v=jnp.asarray([0.02]), omega=jnp.asarray([0.1]))
    sig = Signals(jnp.asarray([[1e-3, -2e-3]]), jnp.asarray([[1e-3, 1e-3]]))
    for kind in ("feedback_linearization", "adaptive_fuzzy_hinf"):
        plain = _built(kind=kind)
        aw = _built(kind=kind, anti_windup=True, saturation_aware=True,
                    limits="turtlebot3_burger") if kind != "feedback_linearization" else \
            _built(kind=kind, anti_windup=True, limits="turtlebot3_burger")
        u0, ds0, _ = jax.jit(plain.step)(0.0, plain.init(meas, sig), meas, sig)
        u1, ds1, aux = jax.jit(aw.step)(0.0, aw.init(meas, sig), meas, sig)
        # Delta u is 0 to the round-off of the map to wheel torques and back
        np.testing.assert_allclose(np.asarray(aux["du"]), 0.0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(u1), np.asarray(u0), rtol=1e-14)
        d0 = ds0.error if hasattr(ds0, "error") else ds0
        d1 = ds1.error if hasattr(ds1, "error") else ds1
        np.testing.assert_allclose(np.asarray(d1.integral), np.asarray(d0.integral), rtol=1e-12,
                                   atol=1e-15)
        if hasattr(ds1, "chi"):
            np.testing.assert_allclose(np.asarray(ds1.chi), 0.0, atol=1e-14)


def test_saturation_aware_auxiliary_system():
    # chi' = A chi + B Ghat Delta u, and s = B^T P (E - chi)
    ctrl = _built(kind="adaptive_fuzzy_hinf", saturation_aware=True, limits="turtlebot3_burger",
                  error_start="zero")
    meas, sig = _blocked_robot()
    st = ctrl.init(meas, sig)
    chi = jnp.asarray([[0.1, -0.2, 0.05, 0.3]])
    st = st._replace(chi=chi)
    u, ds, aux = jax.jit(ctrl.step)(0.0, st, meas, sig)
    da = np.asarray(aux["Ghat"])[0] @ np.asarray(aux["du"])[0]
    k1, k2 = 15.0, 4.0
    c = np.asarray(chi)[0]
    want = [c[1], -k2 * c[0] - k1 * c[1] + da[0], c[3], -k2 * c[2] - k1 * c[3] + da[1]]
    np.testing.assert_allclose(np.asarray(ds.chi)[0], want, rtol=1e-12)
    e, ed = np.asarray(aux["e"])[0], np.asarray(aux["edot"])[0]
    E = np.array([e[0], ed[0], e[1], ed[1]])
    BtP = np.asarray(ctrl.P)[[1, 3], :]
    np.testing.assert_allclose(np.asarray(aux["BtPE"])[0], BtP @ (E - c), rtol=1e-12)


@pytest.mark.parametrize("dt", [0.02, 0.1])
def test_auxiliary_system_of_a_sampled_loop_steps_exactly_over_the_period(dt):
    """for_period: one Euler step of dt of the rate is chi(t + dt) of chi' = A chi + B Delta a
    with Delta a held (the continuous system integrated finely), and the sampled build
    applies it; at dt = 0.1 the plain Euler step's fast factor 1 - k1 dt + ... is negative."""
    from scipy.integrate import solve_ivp

    ctrl = _built(kind="adaptive_fuzzy_hinf", saturation_aware=True, limits="turtlebot3_burger",
                  error_start="zero")
    held = ctrl.for_period(dt)
    assert ctrl.chi_rate is None and held.chi_rate.shape == (2, 3)
    meas, sig = _blocked_robot()
    chi = jnp.asarray([[0.1, -0.2, 0.05, 0.3]])
    st = held.init(meas, sig)._replace(chi=chi)
    _, ds, aux = jax.jit(held.step)(0.0, st, meas, sig)
    _, ds_plain, _ = jax.jit(ctrl.step)(0.0, st, meas, sig)
    da = np.asarray(aux["Ghat"])[0] @ np.asarray(aux["du"])[0]
    assert np.all(np.abs(da) > 1e-3)  # the robot is blocked: the input matters
    k1, k2 = 15.0, 4.0
    c = np.asarray(chi)[0]
    for axis in range(2):
        x0 = c[2 * axis:2 * axis + 2]
        exact = solve_ivp(lambda t, x, a=da[axis]: [x[1], -k2 * x[0] - k1 * x[1] + a],
                          (0.0, dt), x0, rtol=1e-12, atol=1e-14).y[:, -1]
        stepped = x0 + dt * np.asarray(ds.chi)[0, 2 * axis:2 * axis + 2]
        np.testing.assert_allclose(stepped, exact, rtol=1e-8, atol=1e-12)
    # the Euler step's factors: exp(lambda dt) > 0 held, 1 + lambda dt < 0 plain at 0.1 s
    A = np.array([[0.0, 1.0], [-k2, -k1]])
    held_factors = np.linalg.eigvals(np.eye(2) + dt * np.asarray(held.chi_rate)[:, :2])
    np.testing.assert_allclose(np.sort(held_factors), np.sort(np.exp(np.linalg.eigvals(A) * dt)),
                               rtol=1e-10)
    assert (np.linalg.eigvals(np.eye(2) + dt * A).min() < 0) == (dt == 0.1)
    # the other state rates are those of the plain controller
    np.testing.assert_array_equal(np.asarray(ds.error.integral),
                                  np.asarray(ds_plain.error.integral))
    data = {"name": "held", "robots": {"count": 1, "preset": "turtlebot3_burger",
                                       "poses": [[0.0, 0.0, 0.0]]},
            "formation": {"shape": "line", "spacing": 1.0},
            "controller": {"kind": "adaptive_fuzzy_hinf", "saturation_aware": True,
                           "limits": "turtlebot3_burger"},
            "simulation": {"loop": "sampled", "dt": dt, "duration": 1.0}}
    built = build(scenario_from_dict(data)).system.controller
    np.testing.assert_allclose(np.asarray(built.chi_rate), np.asarray(held.chi_rate),
                               rtol=1e-14)
    data["simulation"]["loop"] = "continuous"
    assert build(scenario_from_dict(data)).system.controller.chi_rate is None


def test_settings_that_need_limits_say_so():
    for table in ({"kind": "fl", "anti_windup": True},
                  {"kind": "adaptive", "saturation_aware": True},
                  {"kind": "pd_gradient", "gradient_limit": "auto"},
                  {"kind": "adaptive", "anti_windup": True, "limits": "paper"}):
        with pytest.raises(ScenarioError, match="limits"):
            parse_controller(table)
    pd = _built(kind="pd_gradient", gradient_limit="auto", limits="turtlebot3_burger", kd=30.0)
    np.testing.assert_allclose(np.asarray(pd.gradient_limit), 2 * BURGER.max_speed)
    assert _built(kind="fuzzy_smc", gradient_limit=np.inf).gradient_limit is None


# --- the shipped robot examples ------------------------------------------------------------


@pytest.mark.parametrize("name", ["turtlebot3_burger", "turtlebot3_waffle_pi"])
def test_robot_examples_settle_within_the_limits(name):
    import phalanx

    with open(os.path.join(ROBOTS, f"{name}.toml"), "rb") as fh:
        data = tomllib.load(fh)
    data["simulation"]["duration"] = 20.0  # both settle by 11 s
    res = phalanx.run(scenario_from_dict(data))  # one compilation for both (same shapes)
    m = res.metrics
    assert m["settling_time_s"] is not None and m["settling_time_s"] < 12.0
    assert m["shape_error"] < m["settling_threshold_m"]
    p = PRESETS[name]
    w = wheel_speeds(res.dataset["v"].values, res.dataset["omega"].values, p.wheel_radius,
                     p.track)
    assert float(np.max(np.abs(np.asarray(w)))) <= p.max_wheel_speed * (1 + TOL)


def test_back_calculation_only_shrinks_the_error():
    # I' = f + c_e: c_e is the part of c = -(k_aw / k2) Delta a along -e, at most k_aw |e|
    from phalanx.controllers.limits import integral_rate

    rng = np.random.default_rng(3)
    f = jnp.asarray(rng.normal(size=(400, 2)))
    da = jnp.asarray(rng.normal(size=(400, 2)) * rng.choice([0.01, 1.0, 100.0], (400, 1)))
    e = jnp.asarray(rng.normal(size=(400, 2)) * rng.choice([0.0, 0.01, 1.0], (400, 1)))
    k2, k_aw = 4.0, 5.0
    ce = np.asarray(integral_rate(f, da, k2, k_aw, e) - f)
    e_np = np.asarray(e)
    c = -(k_aw / k2) * np.asarray(da)
    n = np.linalg.norm(e_np, axis=1)
    assert np.all(np.sum(ce * e_np, 1) <= 1e-12)                      # never away from 0
    cross = ce[:, 0] * e_np[:, 1] - ce[:, 1] * e_np[:, 0]
    assert np.all(np.abs(cross) <= 1e-9 * (1 + n))                     # along e only
    assert np.all(np.linalg.norm(ce, axis=1) <= k_aw * n * (1 + 1e-12))  # capped
    np.testing.assert_allclose(ce[n == 0], 0.0)
    # within the cap it is c's component along e, where c points towards 0
    eh = e_np / np.where(n > 0, n, 1)[:, None]
    cp = np.sum(c * eh, 1)
    inside = (n > 0) & (cp < 0) & (-cp < k_aw * n)
    np.testing.assert_allclose(ce[inside], cp[inside, None] * eh[inside], rtol=1e-12,
                               atol=1e-15)
    # an Euler step of the controller state at k_aw dt <= 1 never takes e past 0
    dt = 1.0 / k_aw
    assert np.all(np.sum((e_np + dt * ce) * e_np, 1) >= -1e-12)
    assert integral_rate(f, None, k2, k_aw, e) is f
    # differentiable at e = 0 (error_start = "zero" starts there): no NaN in a tuned run
    grad = jax.grad(lambda ee: jnp.sum(integral_rate(f[:3], da[:3], k2, k_aw, ee)))(
        jnp.zeros((3, 2)))
    assert np.all(np.isfinite(np.asarray(grad)))


def test_adaptive_controller_at_10_hz_settles_as_the_kinematic_baseline():
    # examples/studies/compare_turtlebot3.toml, "10 Hz, start 2": with the whole
    # back-calculation the adaptive controller took 3.6x the baseline's time (a torque
    # transient seen through L / J became a metre of position error); now within 1.2x
    import phalanx

    with open(os.path.join(ROBOTS, "turtlebot3_burger.toml"), "rb") as fh:
        data = tomllib.load(fh)
    data["robots"]["poses"] = [[-0.72, -0.60, -0.42], [0.94, -1.22, 1.06], [0.30, 0.69, -0.49],
                               [-0.94, -1.33, 0.84], [-0.68, 0.47, 2.94], [0.19, -1.05, 1.15]]
    data["simulation"].update(dt=0.1, substeps=42, record_every=1, duration=20.0)
    times = {}
    for kind, extra in (("kinematic", {}),
                        ("adaptive_fuzzy_hinf", {"gradient_limit": "auto", "anti_windup": True,
                                                 "saturation_aware": True,
                                                 "error_start": "zero"})):
        d = copy.deepcopy(data)
        d["controller"] = {"kind": kind, "limits": "turtlebot3_burger", **extra}
        m = phalanx.run(scenario_from_dict(d)).metrics
        assert m["peak_wheel_speed_ratio"] <= 1.0 + 1e-9
        assert m["peak_wheel_torque_ratio"] <= 1.0 + 1e-9
        times[kind] = m["settling_time_s"]
    assert times["kinematic"] is not None and times["adaptive_fuzzy_hinf"] is not None
    assert times["adaptive_fuzzy_hinf"] <= 1.2 * times["kinematic"], times
