"""The per-tick controller (phalanx.live) in closed loop with the simulator's plant.

- the arc prediction and its inverse against a fine integration of the kinematics (8);
- at regular ticks with the true velocities it reproduces the sampled loop to round-off
  (same controller states, same plant);
- at 10, 20 and 50 Hz with jittered ticks, latency, pose noise and pose-only measurements
  it reaches the sampled loop's metrics within a stated tolerance;
- missing and stale measurements are flagged and held; bad calls are refused in one line.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phalanx import live, sim
from phalanx.config.scenario import build, scenario_from_dict

jax.config.update("jax_enable_x64", True)

POSES = [[0.9, -1.2, 0.3], [1.35, 0.6, 2.0], [-1.5, 1.5, -0.8], [-0.75, -0.3, 1.2],
         [0.15, 1.35, -2.5], [-1.05, -1.35, 0.5]]


def scenario(dt=0.05, duration=15.0, wheels=False, kind="kinematic", safety=False):
    controller = {"kind": kind}
    if kind == "kinematic":
        controller["limits"] = "turtlebot3_burger"
    data = {
        "name": "live_test",
        "robots": {"count": 6, "preset": "turtlebot3_burger", "poses": POSES},
        "formation": {"shape": "hexagon", "radius": 1.0},
        "controller": controller,
        "actuators": {"wheels": wheels},
        "simulation": {"loop": "sampled", "dt": dt, "substeps": 5, "duration": duration},
    }
    if safety:
        data["safety"] = {"kind": "cbf"}
    return scenario_from_dict(data)


def closed_loop(built, ctl, times, *, latency=0.0, noise=0.0, velocities=True, seed=0,
                drop=None, fine=5):
    """Drive the plant with the live controller at the tick times given.

    The plant moves on in `fine` RK4 pieces between ticks (plant_advance, the sampled
    loop's plant); a tick sees the pose of `latency` seconds ago (interpolated on the fine
    grid) plus Gaussian noise of `noise` [m, rad]. drop(k, i): robot i's pose missing at
    tick k. Returns (t, plant (R, N, 5), u_cmd (R, N, 2), u (R, N, 2)) at the ticks.
    """
    system = built.system

    @jax.jit
    def adv(t, p, u, h):  # `fine` plant pieces of h each: the states after each, and u at t
        def piece(p, i):
            p, u_in = live.plant_advance(system, t + i * h, p, u, h, 1)
            return p, (p, u_in)

        _, (ps, us) = jax.lax.scan(piece, p, jnp.arange(fine))
        return ps, us[0]

    rng = np.random.default_rng(seed)
    plant = jnp.asarray(built.plant0)
    hist_t, hist_p = [0.0], [np.asarray(plant)]
    ctl.reset(np.asarray(plant)[:, :3], 0.0)
    T, P, UC, U = [], [], [], []
    for k, t in enumerate(times):
        now = np.asarray(plant)
        if latency > 0:
            past = t - latency
            j = np.searchsorted(hist_t, past)
            j = min(max(j, 1), len(hist_t) - 1)
            w = (past - hist_t[j - 1]) / (hist_t[j] - hist_t[j - 1]) if past > 0 else 0.0
            w = float(np.clip(w, 0.0, 1.0))
            a, b = hist_p[j - 1], hist_p[j]
            seen = a + w * (b - a)
            seen[:, 2] = a[:, 2] + w * np.angle(np.exp(1j * (b[:, 2] - a[:, 2])))
        else:
            seen = now
        poses = seen[:, :3] + noise * rng.standard_normal((6, 3))
        if drop is not None:
            for i in range(6):
                if drop(k, i):
                    poses[i] = np.nan
        u_cmd = ctl(t, poses, seen[:, 3:] if velocities else None)
        t_next = times[k + 1] if k + 1 < len(times) else t + (t - times[k - 1])
        h = (t_next - t) / fine
        ps, u_first = adv(t, plant, u_cmd, h)
        ps = np.asarray(ps)
        plant = ps[-1]
        hist_t.extend(t + (i + 1) * h for i in range(fine))
        hist_p.extend(ps)
        T.append(t)
        P.append(now)
        UC.append(u_cmd)
        U.append(np.asarray(u_first))
    return np.asarray(T), np.asarray(P), np.asarray(UC), np.asarray(U)


@pytest.fixture(scope="module")
def reference():
    """The sampled loop's run and metrics of the test scenario at 20 Hz."""
    from phalanx.runner import metrics_of

    built = build(scenario())
    traj = sim.simulate_jit(built.system, built.plant0, built.key, built.cfg)
    return built, traj, metrics_of(built, traj, extra=False)


def test_arc_prediction_matches_the_kinematics_and_its_inverse():
    rng = np.random.default_rng(1)
    pose = rng.uniform(-1, 1, (5, 3))
    vel = np.stack([rng.uniform(-0.3, 0.3, 5), rng.uniform(-3, 3, 5)], axis=1)
    vel[0, 1] = 0.0  # a straight line
    T = np.full(5, 0.4)
    pred = np.asarray(live.predict_pose(jnp.asarray(pose), jnp.asarray(vel), jnp.asarray(T)))
    # fine integration of x' = v cos theta, y' = v sin theta, theta' = omega (midpoint
    # heading: second order, error ~ v (omega h)^2 T / 24 < 1e-9)
    n = 4000
    p = pose.copy()
    for _ in range(n):
        h = 0.4 / n
        th_mid = p[:, 2] + 0.5 * h * vel[:, 1]
        p = p + h * np.stack([vel[:, 0] * np.cos(th_mid), vel[:, 0] * np.sin(th_mid), vel[:, 1]], 1)
    p[:, 2] = np.angle(np.exp(1j * p[:, 2]))
    np.testing.assert_allclose(pred, p, atol=1e-9)
    back = np.asarray(live.arc_velocity(jnp.asarray(pose), jnp.asarray(pred), jnp.asarray(T)))
    np.testing.assert_allclose(back, vel, atol=1e-12)


def test_regular_ticks_with_true_velocities_reproduce_the_sampled_loop(reference):
    # the same arithmetic in another order (one compiled loop against a compiled tick and a
    # compiled plant step) differs by round-off, which this closed loop amplifies by about
    # e^(2 t) near its end (saturated velocity commands): compared over its first 10 s
    built, traj, _ = reference
    ctl = live.Controller(built, output="force")
    steps = int(round(10.0 / built.cfg.dt))
    times = np.arange(steps) * built.cfg.dt
    t, plant, u_cmd, _ = closed_loop(built, ctl, times, fine=built.cfg.substeps)
    ref = np.asarray(traj.plant)[:steps]
    np.testing.assert_allclose(plant, ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(u_cmd, np.asarray(traj.u_cmd)[:steps], rtol=0, atol=1e-8)
    # the controller state (the velocity loop's integrals) matches the sampled loop's
    cst = build(scenario(duration=10.0))
    end = sim.simulate_jit(cst.system, cst.plant0, cst.key, cst.cfg).cstate
    integ = np.asarray(ctl.state.cstate) + built.cfg.dt * np.asarray(ctl.state.dcstate)
    np.testing.assert_allclose(integ, np.asarray(end), atol=1e-9)


def test_the_safety_filters_state_follows_the_sampled_loop():
    # the CBF filter (and its infeasible-step counter) inside the live tick, 2 s at 20 Hz
    built = build(scenario(duration=2.0, safety=True))
    traj = sim.simulate_jit(built.system, built.plant0, built.key, built.cfg)
    ctl = live.Controller(built, output="force")
    steps = built.cfg.n_steps
    _, plant, u_cmd, _ = closed_loop(built, ctl, np.arange(steps) * built.cfg.dt,
                                     fine=built.cfg.substeps)
    np.testing.assert_allclose(plant, np.asarray(traj.plant)[:steps], rtol=0, atol=1e-9)
    np.testing.assert_allclose(u_cmd, np.asarray(traj.u_cmd)[:steps], rtol=0, atol=1e-8)
    end = traj.cstate
    st = ctl.state
    infeasible = np.asarray(st.cstate.infeasible) + built.cfg.dt * np.asarray(
        st.dcstate.infeasible)
    np.testing.assert_allclose(infeasible, np.asarray(end.infeasible), atol=1e-9)
    assert np.max(np.asarray(traj.aux["safety_correction"])) > 0  # the filter acted


# the tolerance of the live loop's metrics against the sampled loop's (stated in
# docs/hardware.md): settling time within 10 %, smallest robot distance within 10 %, final
# shape error below the settling threshold (2 % of the largest target distance); without
# pose noise the peak force within 25 %. (Pose noise differentiated into velocities drives
# the velocity loop's force: with 5 mm of noise the peak force and the effort are about
# twice the sampled loop's, so they are not compared then.)
SETTLE_REL, DISTANCE_REL, PEAK_REL = 0.10, 0.10, 0.25


def live_metrics(built, rate_hz, noise):
    period = 1.0 / rate_hz
    rng = np.random.default_rng(rate_hz)
    duration = built.scenario.simulation.duration
    # ticks jittered by +-20 % of the period, 30 ms latency, poses only
    gaps = period * (1.0 + rng.uniform(-0.2, 0.2, int(duration / period) + 10))
    times = np.concatenate([[0.0], np.cumsum(gaps)])
    times = times[times <= duration]
    ctl = live.Controller(built, output="force", latency=0.03, velocity_filter_s=0.1)
    t, plant, u_cmd, u = closed_loop(built, ctl, times, latency=0.03, noise=noise,
                                     velocities=False, seed=rate_hz)
    return live.result_of_records(built, t, plant, u_cmd, u).metrics


@pytest.mark.parametrize("rate_hz", [10, 20, 50])
def test_jitter_latency_noise_pose_only_reaches_the_sampled_loops_metrics(reference, rate_hz):
    built, _, ref = reference
    m = live_metrics(built, rate_hz, noise=0.005)  # 5 mm, 0.005 rad
    assert ref["settling_time_s"] is not None and m["settling_time_s"] is not None
    assert abs(m["settling_time_s"] - ref["settling_time_s"]) <= SETTLE_REL * ref[
        "settling_time_s"]
    assert m["shape_error"] < m["settling_threshold_m"]
    assert abs(m["min_distance"] - ref["min_distance"]) <= DISTANCE_REL * ref["min_distance"]
    assert not m["diverged"]


def test_without_noise_the_peak_force_is_the_sampled_loops(reference):
    built, _, ref = reference
    m = live_metrics(built, 20, noise=0.0)
    assert abs(m["peak_force"] - ref["peak_force"]) <= PEAK_REL * ref["peak_force"]
    assert abs(m["settling_time_s"] - ref["settling_time_s"]) <= SETTLE_REL * ref[
        "settling_time_s"]


def test_missing_and_stale_robots_are_flagged_held_and_stopped(reference):
    built, _, _ = reference
    ctl = live.Controller(built, output="twist", stale_after_s=0.12, hold_s=0.5)
    p0 = np.asarray(built.plant0)[:, :3]
    ctl.reset(p0, 100.0)
    ctl(100.0, p0)
    first = ctl(100.05, p0)
    gone = p0.copy()
    gone[2] = np.nan
    out = ctl(100.1, gone)
    assert ctl.missing.tolist() == [False, False, True, False, False, False]
    assert not ctl.stale.any()  # 0.05 s old: dead-reckoned, not yet stale
    for k in range(3, 6):
        out = ctl(100.0 + 0.05 * k, gone)
    assert ctl.stale[2] and ctl.stale.sum() == 1
    held = out[2].copy()
    out = ctl(100.4, gone)
    np.testing.assert_array_equal(out[2], held)  # held while stale
    out = ctl(100.9, gone)
    np.testing.assert_array_equal(out[2], [0.0, 0.0])  # stopped after hold_s
    assert np.all(np.isfinite(out)) and np.all(np.isfinite(first))
    back = ctl(101.0, p0)
    assert not ctl.stale.any() and np.all(np.isfinite(back))


def test_twist_and_wheel_outputs_agree(reference):
    built, _, _ = reference
    p0 = np.asarray(built.plant0)[:, :3]
    tw, wh = (live.Controller(built, output=o) for o in ("twist", "wheels"))
    for c in (tw, wh):
        c.reset(p0, 0.0)
    a, b = tw(0.05, p0), wh(0.05, p0)
    R, W = 0.033, 0.160
    np.testing.assert_allclose(b[:, 0], (a[:, 0] + 0.5 * W * a[:, 1]) / R, rtol=1e-12)
    np.testing.assert_allclose(b[:, 1], (a[:, 0] - 0.5 * W * a[:, 1]) / R, rtol=1e-12)
    # the kinematic baseline's twist is its velocity reference, within the robot's limits
    assert np.all(np.abs(a[:, 0]) <= 0.22 + 1e-12)


def test_the_tick_compiles_once(reference):
    built, _, _ = reference
    ctl = live.Controller(built, output="force")
    p0 = np.asarray(built.plant0)
    ctl.reset(p0[:, :3], 0.0)
    fn = ctl._compiled()
    before = fn._cache_size()
    for k, t in enumerate([0.01, 0.07, 0.071, 0.2]):
        vel = None if k % 2 else p0[:, 3:]
        ctl(t, p0[:, :3] + 0.001 * k, vel, stamps=None if k < 2 else np.full(6, t - 0.01))
    assert fn._cache_size() == before == 1


def test_bad_calls_are_refused_in_one_line(reference):
    built, _, _ = reference
    ctl = live.Controller(built)
    with pytest.raises(RuntimeError, match="reset"):
        ctl(0.0, np.zeros((6, 3)))
    p0 = np.asarray(built.plant0)[:, :3]
    ctl.reset(p0, 0.0)
    with pytest.raises(ValueError, match=r"shape \(5, 3\).*\(6, 3\)"):
        ctl(0.1, p0[:5])
    ctl(0.2, p0)
    with pytest.raises(ValueError, match="before the last tick"):
        ctl(0.1, p0)
    with pytest.raises(ValueError, match="output='thrust'"):
        live.Controller(built, output="thrust")
    bad = p0.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="robot 2"):
        ctl.reset(bad, 0.0)
