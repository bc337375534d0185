"""``jax.grad`` through ``phalanx.sim.run`` against central finite differences.

d F(z(T)) / d plant0 and d F(z(T)) / d m (the robots' masses, a floating leaf of the
System) for 1 s of Example I (100 RK4 steps of the continuous loop), compared with central
differences of the same discrete map. The loop is compiled in its plainest form (RK4 stages
looped, no CPU rewrites: 10 s of compilation against 35 s for the default form); that the
default form's CPU rewrites (polynomial sin/cos, fused small dots) have the plain form's
derivatives is checked on one step. Run in a process of its own with XLA's default options:
the gradient of a loop compiles several times longer with the small-loop option that
``phalanx.sim.configure_xla_cpu`` sets for fast forward runs (docs/differentiability.md).
"""

import json
import os
import subprocess
import sys

import pytest

SCRIPT = r"""
import json, sys
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
import phalanx
from phalanx import sim
from phalanx.config.scenario import build

d = phalanx.load_scenario("examples/paper/example1.toml").model_dump()
d["simulation"]["duration"] = 1.0
b = build(phalanx.scenario_from_dict(d))
feats = sim.system_features(b.system) if sys.argv[1] == "found" else sim.ALL_FEATURES
cfg = b.cfg._replace(record_every=100, features=feats, stages="looped", fast_trig=False,
                     cpu_rewrites=False)

def final_potential(s, p):
    carry, traj = sim.run(s, sim.init(s, p, b.key, cfg), cfg, 100)
    return traj.potential[-1]

f = jax.jit(final_potential)
g_plant, g_sys = jax.jit(jax.grad(final_potential, argnums=(1, 0)))(b.system, b.plant0)
eps = 1e-6
p0 = np.asarray(b.plant0)
out = {"finite": bool(np.all(np.isfinite(np.asarray(g_plant)))), "plant": [], "m": []}
for i, j in [(0, 0), (2, 1), (4, 2), (1, 3), (5, 4)]:
    e = np.zeros_like(p0)
    e[i, j] = eps
    up, down = f(b.system, jnp.asarray(p0 + e)), f(b.system, jnp.asarray(p0 - e))
    fd = (float(up) - float(down)) / (2 * eps)
    out["plant"].append([float(g_plant[i, j]), fd])
m = np.asarray(b.system.robots.m)
for i in (0, 3):
    e = np.zeros_like(m)
    e[i] = eps
    def with_m(mm):
        return b.system._replace(robots=b.system.robots._replace(m=jnp.asarray(mm)))
    fd = (float(f(with_m(m + e), b.plant0)) - float(f(with_m(m - e), b.plant0))) / (2 * eps)
    out["m"].append([float(g_sys.robots.m[i]), fd])

def potential_after_one_step(p, c):  # the default form (fast sin/cos, rewrites) and the plain
    carry = sim.step(b.system, sim.init(b.system, p, b.key, c), c)
    return sim.field.true_potential(b.system, carry.plant)

fast = b.cfg._replace(features=feats)
g_fast = jax.jit(jax.grad(lambda p: potential_after_one_step(p, fast)))(b.plant0)
g_plain = jax.jit(jax.grad(lambda p: potential_after_one_step(p, cfg)))(b.plant0)
out["fast_vs_plain"] = float(np.max(np.abs(np.asarray(g_fast) - np.asarray(g_plain))))
out["scale"] = float(np.max(np.abs(np.asarray(g_plain))))
print(json.dumps(out))
"""

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("features", [
    "found",
    pytest.param("all", marks=pytest.mark.skipif(
        not os.environ.get("PHALANX_SLOW_TESTS"),
        reason="the general loop's gradient: another minute of compilation; "
               "PHALANX_SLOW_TESTS=1")),
])
def test_gradient_of_final_potential_matches_finite_differences(features):
    """With ``features="all"`` the System's event, noise and actuator parts are in the loop
    (as when the System is traced): their derivatives must stay finite too."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    r = subprocess.run([sys.executable, "-c", SCRIPT, features], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=900, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["finite"]
    for grad, fd in out["plant"]:
        assert grad == pytest.approx(fd, rel=1e-5, abs=1e-9)
    for grad, fd in out["m"]:
        assert grad == pytest.approx(fd, rel=1e-5, abs=1e-9)
    assert abs(out["m"][0][0]) > 1e-8  # the mass matters to F(T) at all
    assert out["scale"] > 1e-3 and out["fast_vs_plain"] <= 1e-12 * out["scale"], out
