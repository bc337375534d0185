"""The safety filter: the exact 2-D QP, the barrier conditions it imposes, and runs it keeps
safe; the scene's bad input."""

from __future__ import annotations

import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from phalanx import sim
from phalanx.config.scenario import build, scenario_from_dict
from phalanx.errors import ScenarioError
from phalanx.model.safety import cbf_filter, polygon_nearest, solve_qp2, solve_qp2_enumerated
from phalanx.model.scene import obstacle_clearances, pair_clearances, wall_clearances
from phalanx.runner import metrics_of, once, simulate_built


def _lookahead(plant, L):
    th = plant[..., 2]
    return plant[..., :2] + L[:, None] * jnp.stack([jnp.cos(th), jnp.sin(th)], -1)


# --- the QP ---------------------------------------------------------------------------------


_QP = jax.jit(solve_qp2)


def test_qp2_matches_a_general_solver_on_random_problems():
    rng = np.random.default_rng(3)
    for _ in range(40):
        k = int(rng.integers(1, 7))
        g = rng.normal(size=(k, 2))
        x_feas = rng.normal(size=2)
        b = g @ x_feas - rng.uniform(0, 1, k)  # x_feas is feasible
        x0 = rng.normal(size=2) * 3
        x, ok = _QP(jnp.asarray(x0), jnp.asarray(np.pad(g, ((0, 6 - k), (0, 0)))),
                    jnp.asarray(np.pad(b, (0, 6 - k), constant_values=-np.inf)))
        assert bool(ok)
        ref = minimize(lambda x, x0=x0: np.sum((x - x0) ** 2), x_feas,
                       jac=lambda x, x0=x0: 2 * (x - x0),
                       constraints=[{"type": "ineq", "fun": lambda x, g=g, b=b: g @ x - b,
                                     "jac": lambda x, g=g: g}], method="SLSQP",
                       options={"ftol": 1e-14, "maxiter": 500})
        assert np.all(g @ np.asarray(x) - b >= -1e-9)
        assert np.sum((np.asarray(x) - x0) ** 2) <= ref.fun + 1e-7
        np.testing.assert_allclose(np.asarray(x), ref.x, atol=1e-5)


def test_qp2_agrees_with_the_enumeration_of_every_active_set():
    # random problems, feasible and not, with parallel, repeated and inactive rows: the same
    # feasibility, the same optimum where feasible, and the same worst violation as the
    # enumeration's where it is not (both keep the least worst violation of their candidates)
    rng = np.random.default_rng(11)
    ours = jax.jit(jax.vmap(solve_qp2))
    ref = jax.jit(jax.vmap(solve_qp2_enumerated))
    for k in (1, 2, 5, 12, 20):
        g = rng.normal(size=(256, k, 2))
        if k > 2:
            g[:64, 1] = -2.0 * g[:64, 0]  # opposite parallel rows
            g[64:128, 2] = 3.0 * g[64:128, 0]  # a repeated direction
            g[128:160, -1] = 0.0  # an inactive row
        centre = rng.normal(size=(256, 2))
        # a negative margin makes a row cut the centre off (more often infeasible as k grows)
        b = np.einsum("pkd,pd->pk", g, centre) - rng.uniform(-0.1, 1.0, (256, k))
        if k > 2:  # opposite rows 0.5 apart: an empty band, then a thin one
            b[:32, 1] = -2.0 * (b[:32, 0] - 0.5)
            b[32:64, 1] = -2.0 * (b[32:64, 0] + 0.5)
        b[128:160, -1] = -np.inf
        x0 = rng.normal(size=(256, 2)) * 3
        x, ok = (np.asarray(a) for a in ours(*(jnp.asarray(a) for a in (x0, g, b))))
        xr, okr = (np.asarray(a) for a in ref(*(jnp.asarray(a) for a in (x0, g, b))))
        np.testing.assert_array_equal(ok, okr)
        assert ok.sum() > 20 and (~ok).sum() > (10 if k > 2 else -1), (k, ok.sum())  # both kinds
        np.testing.assert_allclose(x[ok], xr[ok], atol=1e-9)
        v, vr = _worst_violation(x, g, b), _worst_violation(xr, g, b)
        assert np.all(v[ok] <= 1e-9)
        assert np.all(v[~ok] > 0) and np.all(v[~ok] <= 3.0 * vr[~ok])


def _worst_violation(x, g, b):
    """Largest distance [same units as x] by which x violates a row g·x >= b (-inf rows unused)."""
    nrm = np.where(np.isfinite(b), np.linalg.norm(g, axis=-1), 1.0)
    return np.max(np.where(np.isfinite(b), (b - np.einsum("pkd,pd->pk", g, x)) / nrm, -np.inf),
                  axis=1)


def test_qp2_vertex_optimum_is_the_corner():
    # x >= 1 and y >= 2 from the origin: the corner (1, 2), reached from two lines at once
    x, ok = solve_qp2(jnp.array([0.0, 0.0]), jnp.array([[1.0, 0.0], [0.0, 1.0]]),
                      jnp.array([1.0, 2.0]))
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(x), [1.0, 2.0], atol=1e-12)


def test_qp2_reports_infeasible_and_ignores_inactive_rows():
    g = jnp.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]])
    b = jnp.array([1.0, 1.0, -jnp.inf])  # x >= 1 and x <= -1: no solution
    _, ok = solve_qp2(jnp.array([0.0, 0.0]), g, b)
    assert not bool(ok)
    x, ok = solve_qp2(jnp.array([2.0, 5.0]), g[:1], b[:1])  # already feasible: unchanged
    assert bool(ok) and np.array_equal(np.asarray(x), [2.0, 5.0])


# --- the barrier conditions ------------------------------------------------------------------


def _filter(n, **kw):
    args = dict(radius=np.full(n, 0.05), L=np.full(n, 0.1), m=np.full(n, 0.2), J=np.full(n, 1.0),
                gamma=2.0, margin=0.02, range_m=5.0)
    args.update(kw)
    return cbf_filter(**args)


def _cond(hfun):
    """z, z', z'', gamma -> h'' + 2 gamma h' + gamma^2 h of h(z(t)) along
    z(t) = z + t z' + t^2 z'' / 2 at t = 0, by autodiff (compiled)."""
    def c(z, zd, a, gam):
        def along(t):
            return hfun(z + t * zd + 0.5 * t**2 * a)

        h1 = jax.grad(along)
        return jax.grad(h1)(0.0) + 2 * gam * h1(0.0) + gam**2 * along(0.0)

    return jax.jit(c)


_PAIR = _cond(lambda zz: jnp.sum((zz[0, :2] - zz[1, :2]) ** 2) - zz[0, 2] ** 2)
_DISC = _cond(lambda zz: jnp.sum((zz[:2] - jnp.array([-0.8, 0.0])) ** 2) - (0.2 + zz[2]) ** 2)
_WALL = _cond(lambda zz: zz[0] + 2.0 - zz[2])
_SQUARE = jnp.array([[0.6, 0.6], [1.0, 0.6], [1.0, 1.0], [0.6, 1.0]])
_POLY = _cond(lambda zz: (lambda s: s * jnp.abs(s))(polygon_nearest(zz[:2], _SQUARE)[0])
              - zz[2] ** 2)


def test_filtered_input_satisfies_the_exponential_cbf_condition():
    """h'' + 2 gamma h' + gamma^2 h >= 0 for every pair (both halves), disc, polygon (edge and
    vertex regions, and inside) and wall, with h'' from autodiff of h along the plant's
    z'' = Gamma u + b."""
    rng = np.random.default_rng(0)
    n = 5
    filt = _filter(n, circles=[[-0.8, 0.0, 0.2]], polygons=[np.asarray(_SQUARE)],
                   arena=[-2, 2, -2, 2])
    gam = filt.gamma
    run = jax.jit(filt.filter_input)
    checked = 0
    for _ in range(8):
        plant = np.concatenate([rng.uniform(-1.2, 1.2, (n, 2)), rng.uniform(-3, 3, (n, 1)),
                                rng.normal(0, 0.8, (n, 2))], 1)
        pl = jnp.asarray(plant)
        L, m, J = filt.L, filt.m, filt.J
        z = _lookahead(pl, L)
        th, v, om = pl[:, 2], pl[:, 3], pl[:, 4]
        zd = jnp.stack([v * jnp.cos(th) - L * om * jnp.sin(th),
                        v * jnp.sin(th) + L * om * jnp.cos(th)], -1)
        u, ok = run(z, zd, th, v, om, jnp.asarray(rng.normal(0, 5, (n, 2))))
        a = (jnp.stack([jnp.cos(th) * u[:, 0] / m - L * jnp.sin(th) * u[:, 1] / J,
                        jnp.sin(th) * u[:, 0] / m + L * jnp.cos(th) * u[:, 1] / J], -1)
             + om[:, None] * jnp.stack([-zd[:, 1], zd[:, 0]], -1))
        d = filt.radius + filt.L + filt.margin
        zz = jnp.concatenate([z, d[:, None]], 1)  # the point and its reach
        zdd = jnp.concatenate([zd, jnp.zeros((n, 1))], 1)
        aa = jnp.concatenate([a, jnp.zeros((n, 1))], 1)
        for i in range(n):
            if not bool(ok[i]):
                continue
            checked += 1
            for j in range(i + 1, n):
                if bool(ok[j]):
                    pair = jnp.stack([zz[i], zz[j]]).at[0, 2].set(d[i] + d[j] - filt.margin)
                    c = float(_PAIR(pair, jnp.stack([zdd[i], zdd[j]]), jnp.stack([aa[i], aa[j]]),
                                    gam))
                    assert c >= -1e-8, (i, j, c)
            for fn in (_DISC, _WALL, _POLY):
                c = float(fn(zz[i], zdd[i], aa[i], gam))
                assert c >= -1e-8 * (1 + float(jnp.sum(a[i] ** 2))), (fn, i, c)
    assert checked >= 8 * n - 4  # almost every robot's QP is feasible here


def test_filter_leaves_a_safe_input_unchanged():
    n = 3
    filt = _filter(n, range_m=1.0)
    z = jnp.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])
    zd = jnp.zeros((n, 2))
    th = jnp.array([0.1, 2.0, -1.0])
    u_nom = jnp.array([[0.3, -0.01], [0.1, 0.02], [-0.2, 0.0]])
    u, ok = jax.jit(filt.filter_input)(z, zd, th, jnp.zeros(n), jnp.zeros(n), u_nom)
    assert bool(jnp.all(ok))
    np.testing.assert_allclose(np.asarray(u), np.asarray(u_nom), rtol=1e-12, atol=1e-14)


def test_filter_keeps_the_actuator_limits():
    from phalanx.model.actuators import Actuators

    n = 2
    act = Actuators(*(jnp.full((n,), x) for x in (0.5, 0.05, 0.0, 0.0, 0.0, 0.0, np.inf)), None)
    filt = _filter(n, actuators=act)
    z = jnp.array([[0.0, 0.0], [4.0, 0.0]])
    zero = jnp.zeros(n)
    u, ok = jax.jit(filt.filter_input)(z, jnp.zeros((n, 2)), zero, zero, zero,
                                       jnp.array([[3.0, 1.0], [-0.2, 0.01]]))
    assert bool(jnp.all(ok))
    assert np.all(np.abs(np.asarray(u)[:, 0]) <= 0.5 + 1e-12)
    assert np.all(np.abs(np.asarray(u)[:, 1]) <= 0.05 + 1e-12)
    np.testing.assert_allclose(np.asarray(u)[1], [-0.2, 0.01], atol=1e-12)


# --- runs ---------------------------------------------------------------------------------


def _crossing(safety: dict, controller="feedback_linearization", extra=None):
    """Six robots whose unfiltered paths pass within centimetres (Example I's start), an
    obstacle beside the hexagon and an arena."""
    d = {
        "name": "crossing",
        "robots": {"count": 6, "m": 0.2, "J": 1.0, "L": 0.1, "radius": 0.08, "poses": [
            [0.6, -0.8, 0.3], [0.9, 0.4, 2.0], [-1.0, 1.0, -0.8], [-0.5, -0.2, 1.2],
            [0.1, 0.9, -2.5], [-0.7, -0.9, 0.5]]},
        "formation": {"shape": "hexagon", "radius": 0.8},
        "controller": {"kind": controller},
        "obstacles": [{"kind": "circle", "center": [2.0, 0.0], "radius": 0.3},
                      {"kind": "polygon", "vertices": [[-2.0, -2.5], [-1.4, -2.5], [-1.4, -1.9]]}],
        "arena": {"x": [-3.0, 3.0], "y": [-3.0, 3.0]},
        "safety": safety,
        "simulation": {"dt": 0.01, "duration": 10.0},
    }
    d.update(extra or {})
    return scenario_from_dict(d)


@pytest.fixture(scope="module")
def crossing_runs():
    out = {}
    for kind in ("none", "cbf"):
        b = build(_crossing({"kind": kind}))
        traj, _ = simulate_built(b)
        out[kind] = (b, traj)
    return out


def test_unfiltered_crossing_comes_close_and_the_filter_keeps_every_barrier(crossing_runs):
    b0, t0 = crossing_runs["none"]
    b1, t1 = crossing_runs["cbf"]
    rho = b1.scene.radius
    raw = pair_clearances(np.asarray(t0.plant)[..., :2], rho).min()
    assert raw < 0  # without the filter two bodies touch
    pl = jnp.asarray(t1.plant)
    safety, L = b1.system.controller.safety, b1.system.robots.L
    h = jax.jit(jax.vmap(lambda p: safety.barriers(_lookahead(p, L))))(pl)
    assert float(jnp.min(h)) >= -1e-6  # h(x(t)) >= 0: every pair, obstacle and wall
    p = np.asarray(t1.plant)[..., :2]
    clear = min(pair_clearances(p, rho).min(), obstacle_clearances(p, b1.scene).min(),
                wall_clearances(p, b1.scene).min())
    assert clear >= float(b1.system.controller.safety.margin) - 1e-6
    m = metrics_of(b1, t1)
    assert m["shape_error"] < 0.02 and m["settling_time_s"] is not None
    assert float(np.sum(t1.cstate.infeasible)) == 0.0


def test_kinematic_form_filters_the_velocity_command():
    s = _crossing({"kind": "cbf", "form": "kinematic", "gamma": 2.0}, controller="kinematic",
                  extra={"simulation": {"dt": 0.02, "duration": 8.0, "loop": "sampled",
                                        "substeps": 2}})
    b = build(s)
    traj, _ = simulate_built(b)
    p = np.asarray(traj.plant)[..., :2]
    assert pair_clearances(p, b.scene.radius).min() > 0
    assert np.max(np.asarray(traj.aux["safety_correction"])) > 0  # it acted


@pytest.mark.parametrize("patch, words", [
    ({"robots": {"count": 2, "poses": [[0, 0, 0], [0.05, 0, 0]]}}, "overlap at the start"),
    ({"robots": {"count": 2, "radius": -0.1, "poses": [[0, 0, 0], [1, 0, 0]]}}, "radius"),
    ({"obstacles": [{"kind": "circle", "center": [0.0, 0.0], "radius": 0.5}]}, "covers robot 1"),
    ({"obstacles": [{"kind": "circle", "center": [1.0, 0.0], "radius": 0.1}]},
     "covers the formation's target point"),
    ({"obstacles": [{"kind": "polygon", "vertices": [[0, 5], [2, 5], [1, 6], [1, 5.5]]}]},
     "convex"),
    ({"arena": {"x": [0.5, 3.0], "y": [-3.0, 3.0]}}, "not inside the arena"),
    ({"safety": {"kind": "cbf", "form": "kinematic"}}, "needs controller.kind = 'kinematic'"),
])
def test_bad_scenes_are_refused_in_one_line(patch, words):
    d = {"robots": {"count": 2, "poses": [[0, 0, 0], [1.5, 0, 0]]},
         "formation": {"shape": "points", "points": [[-1.0, 0.0], [1.0, 0.0]]}}
    d.update(patch)
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict(d)
    msg = str(e.value)
    assert words in msg and "\n" not in msg


def test_obstacle_terms_gradient_and_rate_match_finite_differences():
    s = _crossing({"kind": "none"}, extra={"obstacles": [
        {"kind": "circle", "center": [2.0, 0.0], "radius": 0.3, "weight": 5.0,
         "influence_m": 1.5},
        {"kind": "polygon", "vertices": [[-2.0, -2.5], [-1.4, -2.5], [-1.4, -1.9]],
         "weight": 3.0, "influence_m": 2.0}]})
    form = build(s).system.formation
    rng = np.random.default_rng(1)
    z = jnp.asarray(rng.uniform(-1.5, 1.5, (6, 2)))
    zd = jnp.asarray(rng.normal(size=(6, 2)))
    assert float(form.obstacle_potential(z)) > 0  # some robot is inside an influence zone
    f, fdot = jax.jit(form.gradient_rate)(z, zd)
    eps = 1e-6
    pot, grad = jax.jit(form.potential), jax.jit(form.gradient)
    fd = np.zeros((6, 2))
    for i in range(6):
        for k in range(2):
            e = jnp.zeros((6, 2)).at[i, k].set(eps)
            fd[i, k] = (pot(z + e) - pot(z - e)) / (2 * eps)
    np.testing.assert_allclose(np.asarray(f), fd, rtol=1e-6, atol=1e-6)
    rate = (grad(z + eps * zd) - grad(z - eps * zd)) / (2 * eps)
    np.testing.assert_allclose(np.asarray(fdot), np.asarray(rate), rtol=1e-5, atol=1e-5)


def test_a_run_with_weighted_obstacles_writes_its_results(tmp_path, capsys):
    from conftest import cli

    text = (Path(__file__).resolve().parents[1] / "examples" / "safety"
            / "crossing_cbf.toml").read_text()
    text = text.replace("radius = 0.3\n", "radius = 0.3\nweight = 2.0\ninfluence_m = 0.6\n")
    text = text.replace("duration = 12.0", "duration = 1.0") + "\n[outputs]\nplots = false\n"
    text += "report = false\n"
    f = tmp_path / "w.toml"
    f.write_text(text)
    code, out, err = cli(capsys, "run", f, "-o", tmp_path / "out", "--quiet")
    assert code == 0, err
    assert (tmp_path / "out" / "result.nc").exists()


def test_nearest_neighbours_match_top_k():
    from phalanx.model.safety import nearest

    rng = np.random.default_rng(5)
    for n in (40, 101):  # row passes; blocks of 4 columns (M > 8 k), the last one padded
        d = rng.uniform(size=(n, n))
        d[:, 7] = d[:, 3]  # ties: the lower column first, as top_k
        d[::3, 11] = 0.0
        d[1::3, 40:48] = 0.5  # ties inside a block and across two blocks
        d[2, 96:] = 0.0  # the smallest entries in the padded block
        np.fill_diagonal(d, np.inf)  # a robot is not its own neighbour
        d[5, :] = np.inf  # a row with fewer finite entries than k
        d[5, [2, 9]] = 0.25
        for dtype in (jnp.float64, jnp.float32):
            dd = jnp.asarray(d, dtype)
            vals, idx = jax.jit(lambda x: nearest(x, 6))(dd)
            ref_vals, ref_idx = jax.lax.top_k(-dd, 6)
            np.testing.assert_array_equal(np.asarray(idx), np.asarray(ref_idx))
            np.testing.assert_array_equal(np.asarray(vals), np.asarray(ref_vals))


# --- the filter's correction reaches the controller's saturation handling -------------------


def _paper_ex2(safety):
    d = tomllib.loads((Path(__file__).parents[1] / "examples/paper/example2.toml").read_text())
    d["safety"] = safety
    return d


def test_adaptive_controller_sees_the_filter_correction_as_its_saturation():
    """Under the filter the adaptive controller's auxiliary system is on and its Delta u is
    exactly the filter's correction (no actuator limits here): u_safe - u_nom."""
    from phalanx.controllers.base import Signals
    from phalanx.model.sensing import true_measurement

    b = build(scenario_from_dict(_paper_ex2({"kind": "cbf"})))
    ctrl = b.system.controller
    assert ctrl.inner.saturation_aware
    plant = np.asarray(b.plant0).copy()
    plant[1, :2] = plant[0, :2] + [0.33, 0.0]  # robot 2 just beside robot 1 ...
    plant[:2, 2] = [0.0, np.pi]
    plant[:2, 3] = 0.5  # ... and the two driving at each other
    plant = jnp.asarray(plant)
    meas = true_measurement(plant, b.system.robots.L)
    f, fdot = b.system.formation.gradient_rate(meas.z, meas.zdot)
    sig = Signals(f, fdot)
    state = ctrl.init(meas, sig)
    u, ds, aux = jax.jit(ctrl.step)(0.0, state, meas, sig)
    u_nom, _, _ = jax.jit(ctrl.inner.step)(0.0, state.inner, meas, sig)
    assert float(jnp.max(jnp.abs(u - u_nom))) > 1e-3  # the filter acts
    np.testing.assert_allclose(np.asarray(aux["du"]), np.asarray(u - u_nom), atol=1e-12)
    assert float(jnp.max(jnp.abs(ds.inner.chi))) > 0  # and drives the auxiliary system


def test_example2_with_the_filter_stays_bounded_with_four_substeps():
    """Example II with the dynamic filter, the adaptive controller fed the filter's
    correction: the run stays bounded (no divergence, every state finite, the potential
    within 20x its start) with four RK4 sub-steps per 10 ms.
    (At the paper's 10 ms step the law asks for torques the step does not resolve, and
    whether the run stays bounded depends on round-off: on one CPU it settled in 16.6 s, on
    a Zen 5 with AVX-512 it diverged at 20.9 s at XLA's default level and settled at level
    0. With four sub-steps it stayed bounded at levels 0, 1 and the default there, its
    potential up to 9-12x its start, never settling in 30 s; README, Known limits.)"""
    d = _paper_ex2({"kind": "cbf"})
    d["simulation"]["substeps"] = 4
    b = build(scenario_from_dict(d))
    traj = sim.simulate_jit(b.system, b.plant0, b.key, once(b.cfg))
    m = metrics_of(b, traj)
    assert not m["diverged"]
    assert np.all(np.isfinite(np.asarray(traj.plant)))
    pot = np.asarray(traj.potential)
    assert float(np.max(pot)) < 20.0 * float(pot[0])


# --- deadlock: the sideways part of the nominal ----------------------------------------------


def test_swerve_leaves_a_nominal_that_breaks_no_pair_row_and_turns_a_blocked_one_right():
    f = _filter(2, swerve=1.0)
    z = jnp.array([[-0.3, 0.0], [0.3, 0.0]])
    g, b = f._barrier_rows(z, jnp.zeros_like(z), False)
    # apart and at rest: no pair row is broken, the nominal is returned as it is
    x = jnp.array([[-0.1, 0.2], [0.05, -0.3]])
    assert np.array_equal(np.asarray(f.swerved(x, g, b)), np.asarray(x))
    assert np.array_equal(np.asarray(_filter(2).swerved(x, g, b)), np.asarray(x))
    # head-on, faster than the barrier allows: each gets k times its excess to its right
    x = jnp.array([[5.0, 0.0], [-5.0, 0.0]])
    sw = np.asarray(f.swerved(x, g, b))
    np.testing.assert_array_equal(sw[:, 0], [5.0, -5.0])  # along the line: unchanged
    gn = np.asarray(g)[:, :2]
    excess = [np.max(np.maximum(np.asarray(b)[i, :2] - gn[i] @ np.asarray(x)[i], 0)
                     / np.maximum(np.linalg.norm(gn[i], axis=1), 1e-300)) for i in range(2)]
    # robot 0 looks along +x: its right is -y; robot 1 looks along -x: its right is +y
    np.testing.assert_allclose(sw[:, 1], [-excess[0], excess[1]], rtol=1e-12)
    assert excess[0] > 1.0
    sw2 = np.asarray(_filter(2, swerve=2.0).swerved(x, g, b))
    np.testing.assert_allclose(sw2[:, 1], 2.0 * sw[:, 1], rtol=1e-12)


def _head_on(swerve, steps=1500, dt=0.01):
    """Two look-ahead points sent straight at each other's start (single integrators under the
    kinematic form, z' = sat(k (goal - z)) filtered): final distance to the goals, least h."""
    f = _filter(2, swerve=swerve, gamma=2.0)
    goal = jnp.array([[1.0, 0.0], [-1.0, 0.0]])

    def body(z, _):
        want = 2.0 * (goal - z)
        sp = jnp.linalg.norm(want, axis=1, keepdims=True)
        want = want * jnp.minimum(1.0, 0.5 / jnp.maximum(sp, 1e-12))
        zd, _ = f.filter_velocity(z, want)
        z = z + dt * zd
        return z, jnp.min(f.barriers(z))

    z, h = jax.lax.scan(body, -goal, None, length=steps)
    return float(jnp.max(jnp.linalg.norm(z - goal, axis=1))), float(jnp.min(h))


def test_swerve_resolves_a_head_on_deadlock_and_keeps_the_barrier():
    stuck, h0 = _head_on(0.0)
    assert stuck > 0.8  # the symmetric pair stops in front of each other for good
    left, h1 = _head_on(1.0)
    assert left < 0.02  # both pass (each to its right) and reach their goals
    assert h0 >= -1e-9 and h1 >= -0.01 * 0.05  # the barrier holds up to the Euler step


def test_swerve_is_a_safety_key():
    from phalanx.config.safety import Safety

    assert Safety(kind="cbf", swerve=1.0).swerve == 1.0
    assert Safety(kind="cbf").swerve == 0.0
    for bad in (-1.0, float("nan"), 11.0):
        with pytest.raises(ValueError, match="swerve"):
            Safety(kind="cbf", swerve=bad)


def _qp_by_vertices(x0, g, b):
    """The 2-D QP by enumerating every candidate of an active set (NumPy, the reference):
    x0, the projection on each line, each pair of lines' intersection; the feasible one of
    least cost (None when none is feasible)."""
    on = np.isfinite(b) & (np.linalg.norm(g, axis=1) > 0)
    g, b = g[on], b[on]
    cands = [x0] + [x0 + (bk - gk @ x0) / (gk @ gk) * gk for gk, bk in zip(g, b, strict=True)]
    for i in range(len(g)):
        for j in range(i + 1, len(g)):
            m = np.array([g[i], g[j]])
            if abs(np.linalg.det(m)) > 1e-9:
                cands.append(np.linalg.solve(m, [b[i], b[j]]))
    ok = [c for c in cands if np.all(g @ c - b >= -1e-9 * (1 + np.abs(b)))]
    return min(ok, key=lambda c: np.sum((c - x0) ** 2)) if ok else None


def test_qp2_equals_the_vertex_enumeration_feasible_or_not():
    rng = np.random.default_rng(11)
    k_max = 12
    n_infeasible = 0
    for trial in range(600):
        k = int(rng.integers(1, k_max + 1))
        g = rng.normal(size=(k, 2)) * rng.choice([0.01, 1.0, 100.0], (k, 1))
        if trial % 3 == 0:  # feasible by construction
            b = g @ rng.normal(size=2) - rng.uniform(0, 1, k)
        else:  # often infeasible
            b = rng.normal(size=k) * np.linalg.norm(g, axis=1)
        if trial % 5 == 0:  # a parallel pair and an inactive row
            g[0] = -g[-1]
            b[0] = -b[-1] - 0.5
        if trial % 7 == 0:
            g[-1] = 0.0
            b[-1] = -np.inf
        x0 = rng.normal(size=2) * 2
        pad = k_max - k
        x, ok = _QP(jnp.asarray(x0), jnp.asarray(np.pad(g, ((0, pad), (0, 0)))),
                    jnp.asarray(np.pad(b, (0, pad), constant_values=-np.inf)))
        ref = _qp_by_vertices(x0, g, b)
        assert bool(ok) == (ref is not None), trial
        if ref is None:
            n_infeasible += 1
            continue
        np.testing.assert_allclose(np.asarray(x), ref, rtol=1e-9, atol=1e-9, err_msg=str(trial))
    assert 50 < n_infeasible < 550  # both kinds were drawn


def test_off_diagonal_keeps_the_other_columns_in_order():
    """The all-others pair layout: row i of x (N, N, ...) without column i, in order."""
    from phalanx.model.safety import _off_diagonal

    rng = np.random.default_rng(3)
    for n in range(1, 6):
        x = rng.normal(size=(n, n, 2))
        want = x[~np.eye(n, dtype=bool)].reshape(n, n - 1, 2)
        np.testing.assert_array_equal(np.asarray(_off_diagonal(jnp.asarray(x))), want)


def _random_swarm(clearance, seed=3):
    return {"name": "clear", "robots": {"count": 20, "preset": "gritsbot", "random": {
                "seed": seed, "x": [-1.0, 1.0], "y": [-1.0, 1.0], "clearance": clearance}},
            "formation": {"shape": "polygon", "radius": 0.5},
            "controller": {"kind": "kinematic"},
            "obstacles": [{"kind": "circle", "center": [0.0, 0.0], "radius": 0.2}],
            "arena": {"x": [-1.3, 1.3], "y": [-1.3, 1.3]},
            "safety": {"kind": "cbf", "margin": 0.02}}


def test_random_clearance_starts_every_pair_inside_the_filters_safe_set():
    # 4 L + margin between bodies keeps the look-ahead discs (radius rho + L) margin apart
    # whatever the headings: the barrier h >= 0 at t = 0 for every pair, obstacle and wall
    L, rho, margin = 0.03, 0.055, 0.02
    for seed in range(5):
        plain = scenario_from_dict(_random_swarm(0.0, seed))
        safe = scenario_from_dict(_random_swarm(4 * L + margin, seed))
        for s, gap in ((plain, 0.0), (safe, 4 * L + margin)):
            p = s.initial_poses()
            rad = s.robots.radii()
            assert pair_clearances(p[:, :2], rad).min() >= gap - 1e-12
            assert obstacle_clearances(p[:, :2], s.scene()).min() >= gap - 1e-12
            assert wall_clearances(p[:, :2], s.scene()).min() >= gap - 1e-12
        p = safe.initial_poses()
        z = p[:, :2] + L * np.stack([np.cos(p[:, 2]), np.sin(p[:, 2])], 1)
        d = np.linalg.norm(z[:, None] - z[None], axis=-1) + np.diag(np.full(20, np.inf))
        assert d.min() >= 2 * (rho + L) + margin - 1e-12
        assert np.linalg.norm(z, axis=1).min() >= 0.2 + rho + L + margin - 1e-12
        # without the clearance some pair of this crowded draw starts outside the safe set
        p0 = plain.initial_poses()
        z0 = p0[:, :2] + L * np.stack([np.cos(p0[:, 2]), np.sin(p0[:, 2])], 1)
        d0 = np.linalg.norm(z0[:, None] - z0[None], axis=-1) + np.diag(np.full(20, np.inf))
        if seed == 0:
            assert d0.min() < 2 * (rho + L) + margin
    # the default draws what it always drew
    a = scenario_from_dict(_random_swarm(0.0)).initial_poses()
    d = _random_swarm(0.0)
    del d["robots"]["random"]["clearance"]
    np.testing.assert_array_equal(a, scenario_from_dict(d).initial_poses())


def test_a_clearance_that_cannot_be_drawn_is_refused_in_one_line():
    d = _random_swarm(0.5)
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict(d)
    msg = str(e.value)
    assert "robots.random.clearance = 0.5" in msg and "widen" in msg and "\n" not in msg
