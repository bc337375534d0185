"""Baseline controllers, robot presets and the wheel mapping: physics checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phalanx.config.controllers import parse_controller
from phalanx.config.scenario import build, scenario_from_dict
from phalanx.controllers.fuzzy_smc import FuzzySMC, rule_strengths, swarm_inputs
from phalanx.controllers.kinematic import limit_velocity
from phalanx.model.actuators import (
    Actuators,
    apply_actuators,
    body_input,
    motor_torque_bounds,
    wheel_speeds,
    wheel_torques,
)
from phalanx.model.robots import PRESETS, unicycle_dynamics
from phalanx.model.sensing import true_measurement
from phalanx.sim import simulate_jit

jax.config.update("jax_enable_x64", True)

# Shared by test_compare.py (same settings, so compiled loops are reused in one session).
DURATION, DT, RECORD = 6.0, 0.01, 10


def hexagon_scenario(controller: dict, **overrides) -> dict:
    """Six paper robots from a seeded random start in [-1, 1]^2, unit hexagon."""
    d = {
        "name": "baseline_check",
        "robots": {"count": 6, "m": 0.2, "J": 1.0, "L": 0.1,
                   "random": {"x": [-1.0, 1.0], "y": [-1.0, 1.0], "seed": 3}},
        "formation": {"shape": "hexagon"},
        "controller": controller,
        "simulation": {"loop": "continuous", "dt": DT, "duration": DURATION,
                       "record_every": RECORD},
    }
    d.update(overrides)
    return d


def run(d: dict):
    b = build(scenario_from_dict(d))
    return b, simulate_jit(b.system, b.plant0, b.key, b.cfg)


@pytest.mark.parametrize("kind", ["kinematic", "pd_gradient", "fuzzy_smc"])
def test_baseline_converges_to_the_hexagon(kind):
    b, tr = run(hexagon_scenario({"kind": kind}))
    assert int(tr.status) == 0
    pot = np.asarray(tr.potential)
    assert pot[0] > 10.0
    assert pot[-1] < 1e-6 * pot[0], f"{kind}: F from {pot[0]:.3g} to {pot[-1]:.3g}"
    z = np.asarray(true_measurement(tr.plant[-1], b.system.robots.L).z)
    d = np.linalg.norm(z[:, None] - z[None], axis=-1)
    target = np.asarray(b.system.formation.target_distance)
    assert np.max(np.abs(d - target)) < 1e-3


def test_pd_gradient_is_passive_with_a_wrong_model():
    """V = 1/2 (m/m_hat) v^2 + 1/2 (J L^2/J_hat) w^2 + k_p F never increases (any m_hat, J_hat)."""
    ctrl = {"kind": "pd_gradient", "kp": 15.0, "kd": 15.0,
            "model": {"m_error": 1.0, "J_error": -0.5}}
    _, tr = run(hexagon_scenario(ctrl))
    m, J, L = 0.2, 1.0, 0.1
    m_hat, J_hat = 0.4, 0.5
    plant = np.asarray(tr.plant)
    V = (0.5 * (m / m_hat) * plant[..., 3] ** 2
         + 0.5 * (J * L**2 / J_hat) * plant[..., 4] ** 2).sum(1)
    V = V + 15.0 * np.asarray(tr.potential)
    assert np.all(np.diff(V) <= 1e-9 * V[0]), np.max(np.diff(V))
    assert V[-1] < 1e-4 * V[0]


def test_fl_with_wrong_model_uses_the_wrong_model():
    cfg = parse_controller({"kind": "fl", "model": {"m_error": 0.5, "J_error": -0.5}})
    c = cfg.build(m_true=np.full(3, 0.2), J_true=np.full(3, 1.0), L=np.full(3, 0.1), n=3,
                  dtype=jnp.float64)
    np.testing.assert_allclose(c.m_model, 0.3)
    np.testing.assert_allclose(c.J_model, 0.5)


@pytest.mark.parametrize("n", [2, 5, 12])
def test_smc_has_exactly_8n_rules_per_robot(n):
    cfg = parse_controller({"kind": "fuzzy_smc"})
    c = cfg.build(m_true=np.full(n, 0.2), J_true=np.ones(n), L=np.full(n, 0.1), n=n,
                  dtype=jnp.float64)
    rng = np.random.default_rng(n)
    plant = jnp.asarray(np.concatenate([rng.uniform(-1, 1, (n, 3)), rng.normal(0, 0.1, (n, 2))], 1))
    meas = true_measurement(plant, jnp.full((n,), 0.1))
    theta = c.init(meas, None)
    assert FuzzySMC.rules_per_robot(n) == 8 * n
    assert theta.shape == (n, 8 * n, 2)
    xi = rule_strengths(swarm_inputs(meas), c.slopes(n))
    assert xi.shape == (8 * n,)
    np.testing.assert_allclose(jnp.sum(xi), 1.0)  # centre-average defuzzification


def test_kinematic_limits_keep_curvature_and_bounds():
    v = jnp.array([1.0, -0.05, 0.3, 0.0])
    w = jnp.array([2.0, 10.0, -0.1, 0.0])
    p = PRESETS["turtlebot3_burger"]
    n = 4

    def full(x):
        return jnp.full((n,), x)

    lv, lw = limit_velocity(v, w, full(p.max_speed), full(p.max_turn_rate), full(p.wheel_radius),
                            full(p.track), full(p.max_wheel_speed))
    assert np.all(np.abs(lv) <= p.max_speed + 1e-12)
    assert np.all(np.abs(lw) <= p.max_turn_rate + 1e-12)
    ws = wheel_speeds(lv, lw, p.wheel_radius, p.track)
    assert np.all(np.abs(ws) <= p.max_wheel_speed * (1 + 1e-12))
    # one factor for both: the curvature w / v is kept
    np.testing.assert_allclose(lv[:3] * w[:3], lw[:3] * v[:3], atol=1e-14)
    assert lv[3] == 0 and lw[3] == 0


def test_kinematic_config_takes_preset_limits():
    cfg = parse_controller({"kind": "kinematic", "limits": "gritsbot"})
    c = cfg.build(m_true=np.full(2, 0.07), J_true=np.full(2, 1e-4), L=np.full(2, 0.03), n=2,
                  dtype=jnp.float64)
    np.testing.assert_allclose(c.max_wheel_speed, 12.5)
    np.testing.assert_allclose(c.wheel_radius, 0.016)


# --- wheel mapping --------------------------------------------------------------------

def _wheeled(n, preset="turtlebot3_burger", envelope=True):
    p = PRESETS[preset]

    def f(x):
        return jnp.full((n,), x, jnp.float64)

    inf = f(jnp.inf)
    return p, Actuators(inf, inf, f(0.0), f(0.0), f(p.wheel_radius), f(p.track),
                        f(p.max_wheel_torque), f(p.max_wheel_speed) if envelope else None)


def test_wheel_mapping_round_trips():
    rng = np.random.default_rng(0)
    u = jnp.asarray(rng.normal(0, 5, (20, 2)))
    p = PRESETS["turtlebot3_waffle_pi"]
    tw = wheel_torques(u, p.wheel_radius, p.track)
    np.testing.assert_allclose(body_input(tw, p.wheel_radius, p.track), u, rtol=1e-13, atol=1e-13)
    # force from both wheels, torque from their difference at +-W/2
    np.testing.assert_allclose((tw[:, 0] + tw[:, 1]) / p.wheel_radius, u[:, 0], rtol=1e-13)
    np.testing.assert_allclose((tw[:, 0] - tw[:, 1]) / p.wheel_radius * p.track / 2, u[:, 1],
                               rtol=1e-12)


def test_wheel_torques_saturate_and_small_commands_pass():
    p, a = _wheeled(50)
    rng = np.random.default_rng(1)
    u_big = jnp.asarray(rng.normal(0, 200, (50, 2)))
    out = apply_actuators(u_big, a)
    tw = wheel_torques(out, p.wheel_radius, p.track)
    assert np.all(np.abs(tw) <= p.max_wheel_torque * (1 + 1e-12))
    assert np.any(np.isclose(np.abs(tw), p.max_wheel_torque))
    u_small = jnp.asarray(rng.normal(0, 1, (50, 2))) * jnp.array([1.0, 0.05])
    np.testing.assert_allclose(apply_actuators(u_small, a), u_small, rtol=1e-12)


def test_motor_envelope_bounds_the_wheel_speed():
    """Full forward torque: the speed rises to, and not beyond, w_max R (the no-load speed)."""
    p, a = _wheeled(1)
    assert motor_torque_bounds(jnp.asarray(p.max_wheel_speed), 1.4, p.max_wheel_speed)[1] == 0.0
    m, J = jnp.array([p.m]), jnp.array([p.J])

    def step(s, _):
        u = apply_actuators(jnp.array([[100.0, 0.3]]), a, s)
        s = s + 1e-3 * jax.vmap(unicycle_dynamics)(s, u, m, J)
        return s, jnp.max(jnp.abs(wheel_speeds(s[:, 3], s[:, 4], p.wheel_radius, p.track)))

    _, speeds = jax.jit(lambda s0: jax.lax.scan(step, s0, None, length=3000))(jnp.zeros((1, 5)))
    top = float(jnp.max(speeds))
    assert top <= p.max_wheel_speed * (1 + 1e-3)
    assert top >= 0.95 * p.max_wheel_speed
    # without the plant state only the constant torque limit acts: the speed runs away
    _, a0 = _wheeled(1, envelope=False)
    u = apply_actuators(jnp.array([[100.0, 0.3]]), a0, jnp.zeros((1, 5)))
    assert float(u[0, 0]) > 50.0


def test_presets_are_cited_and_consistent():
    for name, p in PRESETS.items():
        assert p.m > 0 and p.J > 0 and p.L > 0
        assert len(p.source) > 40
        if name == "paper":
            continue
        assert "[" in p.source  # a reference to the source list in robots.py
        # the spec's top speed is one wheel speed: v_max = w_max R
        np.testing.assert_allclose(p.max_speed, p.max_wheel_speed * p.wheel_radius, rtol=0.03)
        # turning in place at the wheel speed limit: w_max = 2 v_max / W (within 5 %)
        np.testing.assert_allclose(p.max_turn_rate, 2 * p.max_speed / p.track, rtol=0.05)


def test_kinematic_speed_loop_follows_a_step_without_overshoot():
    """b = 0.5 cancels the PI zero: v follows a step of v_ref as 5 / (s + 5)."""
    from phalanx.controllers.base import Signals

    cfg = parse_controller({"kind": "kinematic", "model": {"m_error": 0.0}})
    c = cfg.build(m_true=np.array([1.0]), J_true=np.array([2e-3]), L=np.array([0.05]), n=1,
                  dtype=jnp.float64)
    sig = Signals(f=jnp.array([[-0.2, 0.0]]), fdot=jnp.zeros((1, 2)))  # v_ref = 0.2 at theta = 0
    m, J = jnp.array([1.0]), jnp.array([2e-3])

    def step(carry, _):
        s, integ = carry
        meas = true_measurement(s, jnp.array([0.05]))
        u, di, _ = c.step(0.0, integ, meas, sig)
        s = s + 1e-3 * jax.vmap(unicycle_dynamics)(s, u, m, J)
        s = s.at[:, 2].set(0.0)  # hold the heading: a pure speed step
        return (s, integ + 1e-3 * di), s[0, 3]

    _, v = jax.jit(lambda: jax.lax.scan(step, (jnp.zeros((1, 5)), jnp.zeros((1, 2))), None,
                                        length=2000))()
    v = np.asarray(v)
    assert v.max() <= 0.2 * (1 + 1e-3)
    np.testing.assert_allclose(v[999], 0.2 * (1 - np.exp(-5.0)), rtol=0.02)
