"""The plant's RK4 step on the motors' speed-torque envelope: the stiff mode's rate against
the plant's own Jacobian, and a held saturating command integrated at the scenario's
sub-step against a fine integration."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phalanx.config.scenario import build, scenario_from_dict
from phalanx.model.actuators import (
    apply_actuators,
    envelope_rate,
    hold_wheel_speeds,
    preset_actuators,
    wheel_speeds,
)
from phalanx.model.robots import PRESETS, unicycle_dynamics


def _wheel_rate(preset, w, u):
    """w' (2,) of a robot of ``preset`` at wheel speeds w (2,) under command u (2,)."""
    p = PRESETS[preset]
    act = preset_actuators(p, 1)
    R, W = p.wheel_radius, p.track
    v, om = R * (w[0] + w[1]) / 2, R * (w[0] - w[1]) / W
    s = jnp.stack([0.0, 0.0, 0.0, v, om])[None]
    ds = unicycle_dynamics(s[0], apply_actuators(u[None], act, s)[0], p.m, p.J)
    return wheel_speeds(ds[3], ds[4], R, W)


@pytest.mark.parametrize("preset", ["turtlebot3_burger", "turtlebot3_waffle_pi", "gritsbot",
                                    "epuck"])
def test_envelope_rate_is_the_fastest_eigenvalue_of_the_wheels_on_the_slope(preset):
    p = PRESETS[preset]
    w = jnp.array([0.4, 0.6]) * p.max_wheel_speed  # both wheels forward, on the slope ...
    u = jnp.array([1e3, 0.0])  # ... under a command far beyond the envelope
    jac = np.asarray(jax.jacfwd(lambda x: _wheel_rate(preset, x, u))(w))
    lam = -np.linalg.eigvals(jac).real
    expect = float(envelope_rate(p.m, p.J, p.wheel_radius, p.track, p.max_wheel_torque,
                                 p.max_wheel_speed))
    assert np.all(lam > 0)
    np.testing.assert_allclose(lam.max(), expect, rtol=1e-9)


def _hold(preset, plant, u, dt, substeps):
    """The plant after one period dt under the held command, RK4 with the motors at every
    stage and the wheel speeds held after every sub-step (as the sampled loop)."""
    p = PRESETS[preset]
    n = plant.shape[0]
    act = preset_actuators(p, n)
    m, J = jnp.full(n, p.m), jnp.full(n, p.J)
    h = dt / substeps

    def f(s):
        return jax.vmap(unicycle_dynamics)(s, apply_actuators(u, act, s), m, J)

    def sub(s, _):
        k1 = f(s)
        k2 = f(s + 0.5 * h * k1)
        k3 = f(s + 0.5 * h * k2)
        k4 = f(s + h * k3)
        return hold_wheel_speeds(s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), act), None

    return np.asarray(jax.jit(lambda s: jax.lax.scan(sub, s, None, length=substeps)[0])(plant))


def test_a_saturating_hold_at_the_scenarios_substep_matches_a_fine_integration():
    """Six Burgers under commands far beyond their motors (a 20 Hz period): at the sub-step
    the scenario uses the end wheel speeds match 400 sub-steps to 1e-3 of w_max; at the
    10 ms the examples used before they do not (a turning robot told to reverse ends
    spinning)."""
    d = {"robots": {"count": 6, "preset": "turtlebot3_burger",
                    "poses": [[float(i), 0.0, 0.0] for i in range(6)]},
         "actuators": {"wheels": True},
         "simulation": {"loop": "sampled", "dt": 0.05, "substeps": 5, "duration": 1.0}}
    b = build(scenario_from_dict(d))
    sub = b.cfg.substeps
    assert sub == 21  # 2.4 ms: 2.5 / 1041 1/s
    p = PRESETS["turtlebot3_burger"]
    plant = jnp.zeros((6, 5)).at[:, 0].set(jnp.arange(6.0))
    plant = plant.at[1, 3].set(0.1).at[2, 4].set(1.0).at[3, 3].set(0.2)
    u = jnp.array([[300.0, 0.0], [300.0, 0.0], [-300.0, 0.0], [5.0, 0.0], [300.0, 5.0],
                   [0.5, 0.0]])

    def wheels(s):
        return np.stack([(s[:, 3] + s[:, 4] * p.track / 2) / p.wheel_radius,
                         (s[:, 3] - s[:, 4] * p.track / 2) / p.wheel_radius], -1)

    fine = wheels(_hold("turtlebot3_burger", plant, u, 0.05, 400))
    ours = wheels(_hold("turtlebot3_burger", plant, u, 0.05, sub))
    coarse = wheels(_hold("turtlebot3_burger", plant, u, 0.05, 5))
    wm = p.max_wheel_speed
    assert np.max(np.abs(ours - fine)) < 1e-3 * wm
    assert np.max(np.abs(coarse - fine)) > 0.5 * wm
    np.testing.assert_allclose(fine[2], [-wm, -wm], atol=1e-6)  # reversing, not spinning


def test_substeps_are_kept_where_the_envelope_is_slow_or_absent():
    base = {"robots": {"count": 2, "preset": "gritsbot", "poses": [[0, 0, 0], [1, 0, 0]]},
            "formation": {"shape": "line", "radius": 0.5},
            "simulation": {"loop": "sampled", "dt": 1 / 30, "substeps": 4, "duration": 1.0}}
    assert build(scenario_from_dict({**base, "actuators": {"wheels": True}})).cfg.substeps == 4
    burger = {**base, "robots": {**base["robots"], "preset": "turtlebot3_burger"}}
    assert build(scenario_from_dict(burger)).cfg.substeps == 4  # no wheels: no envelope
