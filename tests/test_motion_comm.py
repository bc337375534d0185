"""Moving formations, leaders and imperfect communication (:mod:`phalanx.model.motion`,
:mod:`phalanx.model.communication`, :mod:`phalanx.controllers.communicating`).

The reference motions against finite differences; the moving formation's signal and its
rate; tracking converges for feedback linearization and the adaptive controller on the
``velocity`` and ``circle`` motions, and leader-follower on displacement targets; the
channel delivers what was sent D steps before, loses messages at the stated rate (and in
bursts for Gilbert-Elliott), respects its range; robot i's command depends only on its own
measurement and what it received; perfect communication is the plain run; bad input is
refused in one line.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import cli

from phalanx.config.scenario import build, load_scenario, load_scenario_dict, scenario_from_dict
from phalanx.controllers.base import Signals
from phalanx.controllers.communicating import local_signals
from phalanx.model.communication import channel
from phalanx.model.formations import distance_table, polynomial_formation, regular_polygon
from phalanx.model.motion import motion, moving_formation
from phalanx.model.sensing import true_measurement
from phalanx.runner import metrics_of, simulate_built

jax.config.update("jax_enable_x64", True)

ROOT = Path(__file__).resolve().parents[1]
TASKS = ROOT / "examples" / "tasks"


def _metrics(path_or_dict):
    s = (load_scenario(path_or_dict) if isinstance(path_or_dict, Path)
         else scenario_from_dict(path_or_dict))
    built = build(s)
    traj, _ = simulate_built(built)
    return built, traj, metrics_of(built, traj)


# --- reference motions ----------------------------------------------------------------


@pytest.mark.parametrize("mot, t", [
    (motion("velocity", origin=(0.5, -1.0), velocity=(0.3, -0.2), rotation_rate=0.4), 1.3),
    (motion("circle", origin=(1.0, 2.0), radius=1.5, period=7.0), 2.2),
    (motion("waypoints", points=[[0, 0], [2, 0], [2, 1]], speed=0.5), 2.5),  # inside a leg
])
def test_the_reference_points_derivatives_match_finite_differences(mot, t):
    q = jnp.asarray(regular_polygon(5, 0.7) + np.array([0.1, -0.05]))
    q = q - q.mean(axis=0)
    ref = moving_formation(None, mot, np.asarray(q)).reference
    h = 1e-5
    p, dp, ddp = ref(t)
    fd1 = (ref(t + h)[0] - ref(t - h)[0]) / (2 * h)
    fd2 = (ref(t + h)[1] - ref(t - h)[1]) / (2 * h)
    np.testing.assert_allclose(dp, fd1, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(ddp, fd2, rtol=1e-6, atol=1e-8)
    # (M1): the centroid of the reference points is c(t)
    np.testing.assert_allclose(jnp.mean(p, axis=0), mot.at(t)[0], atol=1e-12)


def test_a_waypoint_path_runs_at_its_speed_and_stops_at_its_end():
    mot = motion("waypoints", points=[[0, 0], [3, 0], [3, 4]], speed=0.5)
    c, dc, *_ = mot.at(7.0)  # 3.5 m along: 0.5 m up the second leg
    np.testing.assert_allclose(c, [3.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(dc, [0.0, 0.5], atol=1e-12)
    c, dc, *_ = mot.at(100.0)
    np.testing.assert_allclose(c, [3.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(dc, [0.0, 0.0], atol=0)


def test_the_moving_formations_rate_is_the_time_derivative_of_its_signal():
    """Informed robots: f~' = d f~/dt along z(t) = z0 + z' t (the reference's time included);
    followers: f~' is the shape's f' (their neighbours' accelerations are not measured), so
    d f~/dt - f~' is the follower term's own rate, -A z'' = 0 on this straight motion."""
    pts = regular_polygon(6, 1.0)
    base = polynomial_formation(distance_table(pts))
    mot = motion("velocity", velocity=(0.2, 0.1), rotation_rate=0.3)
    adj = np.ones((6, 6)) - np.eye(6)
    for leaders in (None, [0, 1]):
        mf = moving_formation(base, mot, pts, gain=1.3, leaders=leaders, adjacency=adj)
        rng = np.random.default_rng(5)
        z0 = jnp.asarray(pts + 0.2 * rng.standard_normal((6, 2)))
        zd = jnp.asarray(0.3 * rng.standard_normal((6, 2)))
        t, h = 0.7, 1e-6

        def sig(s, mf=mf, z0=z0, zd=zd, t=t):
            return mf.gradient_rate_at(t + s, z0 + s * zd, zd)[0]

        fd = (sig(h) - sig(-h)) / (2 * h)
        np.testing.assert_allclose(mf.gradient_rate_at(t, z0, zd)[1], fd, rtol=1e-6, atol=1e-6)


# --- tracking converges ---------------------------------------------------------------


@pytest.mark.parametrize("example", ["moving_velocity", "moving_circle"])
def test_tracking_converges_for_fl_and_the_adaptive_controller(example):
    """The examples (FL on the turning velocity motion, the adaptive controller with a 50 %
    wrong model on the circle) and the other controller on each, shortened."""
    d = load_scenario_dict(TASKS / f"{example}.toml")
    other = ({"kind": "adaptive_fuzzy_hinf", "error_start": "zero"}
             if d["controller"]["kind"] == "feedback_linearization"
             else {"kind": "feedback_linearization", "k1": 15.0, "k2": 4.0,
                   "error_start": "zero"})
    for ctrl in (d["controller"], other):
        dd = copy.deepcopy(d)
        dd["controller"] = ctrl
        dd["simulation"]["duration"] = 15.0 if example == "moving_velocity" else 25.0
        built, traj, m = _metrics(dd)
        assert not m["diverged"]
        assert m["shape_error"] < 1e-3, (example, ctrl["kind"], m["shape_error"])
        assert m["tracking_settling_time_s"] is not None, (example, ctrl["kind"])
        assert m["tracking_error"] < m["settling_threshold_m"]
        # the last record is on the moving reference, point by point
        F = built.system.formation
        z = true_measurement(traj.plant[-1], built.system.robots.L).z
        err = float(jnp.max(jnp.abs(z - F.reference(traj.t[-1])[0])))
        assert err < m["settling_threshold_m"], (example, ctrl["kind"], err)


def test_leaders_alone_know_the_reference_and_the_followers_follow():
    built, traj, m = _metrics(TASKS / "leaders.toml")
    F = built.system.formation
    np.testing.assert_array_equal(np.asarray(F.informed), [1, 1, 0, 0, 0, 0])
    # a follower's signal does not depend on the reference: move the reference, same signal
    z = true_measurement(traj.plant[-1], built.system.robots.L)
    far = dataclasses.replace(F, motion=dataclasses.replace(
        F.motion, origin=F.motion.origin + 5.0, velocity=F.motion.velocity + 1.0))
    f1 = F.gradient_rate_at(traj.t[-1], z.z, z.zdot)[0]
    f2 = far.gradient_rate_at(traj.t[-1], z.z, z.zdot)[0]
    np.testing.assert_array_equal(f1[2:], f2[2:])
    assert float(jnp.max(jnp.abs(f1[:2] - f2[:2]))) > 1.0
    assert not m["diverged"] and m["shape_error"] < 1e-3
    assert m["tracking_settling_time_s"] is not None
    assert float(jnp.max(jnp.abs(z.z - F.reference(traj.t[-1])[0]))) < 5e-3


def test_the_waypoint_example_follows_its_path():
    _, _, m = _metrics(TASKS / "waypoints.toml")
    assert not m["diverged"] and m["shape_error"] < m["settling_threshold_m"]
    assert m["tracking_error"] < m["settling_threshold_m"]


# --- communication --------------------------------------------------------------------


def _meas(rng, n=5):
    plant = jnp.asarray(np.concatenate([rng.uniform(-1, 1, (n, 3)),
                                        rng.uniform(-0.5, 0.5, (n, 2))], axis=1))
    return plant, true_measurement(plant, jnp.full(n, 0.1))


def test_a_message_arrives_delay_steps_after_it_was_sent():
    rng = np.random.default_rng(0)
    ch = channel(delay=3, period=1)
    plant, meas = _meas(rng)
    msg = ch.init(meas)
    sent = []
    key = jax.random.PRNGKey(0)
    for k in range(8):
        plant, meas = _meas(rng)
        sent.append(np.asarray(meas.z))
        msg = ch.sample(jnp.asarray(k), msg, meas, plant[:, :2], jax.random.fold_in(key, k))
        if k >= 3:  # every robot's belief of every other is the message of step k - 3
            for i in range(5):
                for j in range(5):
                    if i != j:
                        np.testing.assert_array_equal(msg.z[i, j], sent[k - 3][j])
    assert float(msg.sent.sum()) == 8 * 5 * 4 and float(msg.lost.sum()) == 0


def test_out_of_range_robots_are_not_heard_and_broadcasts_follow_the_rate():
    rng = np.random.default_rng(1)
    plant, meas = _meas(rng, 4)
    plant = plant.at[3, :2].set(jnp.array([10.0, 10.0]))  # robot 4 far away
    ch = channel(period=4, range_m=3.0)
    msg0 = ch.init(meas)
    msg = msg0
    for k in range(8):
        msg = ch.sample(jnp.asarray(k), msg, meas, plant[:, :2], jax.random.PRNGKey(k))
    # broadcasts at steps 0 and 4: 3 robots hear each other (2 links each), robot 4 no one
    np.testing.assert_array_equal(np.asarray(msg.sent), [4, 4, 4, 0])
    np.testing.assert_array_equal(msg.z[0, 3], msg0.z[0, 3])  # still the start


@pytest.mark.parametrize("model", ["bernoulli", "gilbert_elliott"])
def test_the_channel_loses_messages_at_the_stated_rate(model):
    n, steps, p = 6, 3000, 0.3
    ch = channel(model=model, dropout=p, burst_length=5.0)
    rng = np.random.default_rng(2)
    plant, meas = _meas(rng, n)
    plant = plant.at[:, :2].set(0.1 * plant[:, :2])

    def body(msg, k):
        msg = ch.sample(k, msg, meas, plant[:, :2], jax.random.fold_in(jax.random.PRNGKey(3), k))
        return msg, msg.flight_mask[:, 0, :]

    msg, delivered = jax.lax.scan(body, ch.init(meas), jnp.arange(steps))
    links = steps * n * (n - 1)
    assert float(msg.sent.sum()) == links
    rate = float(msg.lost.sum()) / links
    sigma = np.sqrt(p * (1 - p) / links) * (1 if model == "bernoulli" else 6)
    assert abs(rate - p) < 5 * sigma, rate
    # burst lengths: runs of lost messages on each link
    lost = 1 - np.asarray(delivered)  # (steps, N, N)
    off = ~np.eye(n, dtype=bool)
    runs = []
    for i, j in zip(*np.nonzero(off), strict=True):
        x = np.concatenate([[0], lost[:, i, j], [0]])
        d = np.diff(x)
        runs.extend(np.nonzero(d == -1)[0] - np.nonzero(d == 1)[0])
    mean_run = float(np.mean(runs))
    if model == "bernoulli":
        assert abs(mean_run - 1 / (1 - p)) < 0.1
    else:
        assert abs(mean_run - 5.0) < 0.5


def test_a_robots_command_depends_only_on_what_it_measured_and_received():
    """Robot 1's command is unchanged when every other robot's measurement and every other
    robot's beliefs change, and changes when its own beliefs change."""
    s = load_scenario(TASKS / "communication.toml")
    built = build(s)
    ctrl = built.system.controller
    import phalanx.sim as sim

    # 30 steps to a state with messages in flight (compiled without the CPU's fast forms:
    # the state, not the program, is what the test needs)
    cfg = built.cfg._replace(fast_trig=False, cpu_rewrites=False)
    carry = sim.init(built.system, built.plant0, built.key, cfg)
    carry, _ = jax.jit(sim.run, static_argnums=(2, 3))(built.system, carry, cfg, 30)
    meas = true_measurement(carry.plant, built.system.robots.L)
    sig = Signals(jnp.zeros_like(meas.z), jnp.zeros_like(meas.z))
    command = jax.jit(lambda t, st, ms, sg: ctrl.step(t, st, ms, sg)[0])
    u = command(carry.t, carry.cstate, meas, sig)
    rng = np.random.default_rng(4)
    others = jnp.arange(6) != 0
    meas2 = meas._replace(
        z=jnp.where(others[:, None], meas.z + jnp.asarray(rng.normal(size=(6, 2))), meas.z),
        zdot=jnp.where(others[:, None], meas.zdot + 1.0, meas.zdot),
        theta=jnp.where(others, meas.theta + 0.5, meas.theta))
    m = carry.cstate.messages
    m2 = m._replace(z=m.z.at[1:].add(0.7), zdot=m.zdot.at[1:].add(-0.3))
    st2 = carry.cstate._replace(messages=m2)
    u2 = command(carry.t, st2, meas2, sig)
    np.testing.assert_array_equal(u2[0], u[0])
    assert float(jnp.max(jnp.abs(u2[1:] - u[1:]))) > 1e-3
    m3 = m._replace(z=m.z.at[0, 3].add(0.1))
    u3 = command(carry.t, carry.cstate._replace(messages=m3), meas, sig)
    assert float(jnp.max(jnp.abs(u3[0] - u[0]))) > 1e-6
    # the signals of the loop (everyone's true state) are not read
    u4 = command(carry.t, carry.cstate, meas, Signals(sig.f + 9.0, sig.fdot + 9.0))
    np.testing.assert_array_equal(u4, u)
    # local_signals of a robot with the truth as its beliefs is the global signal
    full = carry.cstate.messages._replace(z=jnp.broadcast_to(meas.z, (6, 6, 2)),
                                          zdot=jnp.broadcast_to(meas.zdot, (6, 6, 2)))
    own = local_signals(built.system.formation, carry.t, full, meas)
    f, fd = built.system.formation.gradient_rate(meas.z, meas.zdot)
    np.testing.assert_allclose(own.f, f, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(own.fdot, fd, rtol=1e-12, atol=1e-12)


def test_perfect_communication_is_the_plain_run():
    """In the sampled loop (in the continuous loop the messages of a step are held over its
    RK4 stages, while the plain run reads everyone's state at every stage)."""
    d = load_scenario_dict(TASKS / "communication.toml")
    d["simulation"].update(duration=0.5, loop="sampled", substeps=2)
    d["controller"] = {"kind": "kinematic"}
    plain = copy.deepcopy(d)
    del plain["communication"]
    d["communication"] = {}
    _, ta, ma = _metrics(d)
    _, tb, mb = _metrics(plain)
    np.testing.assert_allclose(ta.plant, tb.plant, rtol=1e-10, atol=1e-10)
    assert ma["messages_sent"] == 50 * 30 and ma["messages_lost"] == 0
    assert "messages_sent" not in mb


def test_the_communication_example_forms_its_hexagon():
    _, _, m = _metrics(TASKS / "communication.toml")
    assert not m["diverged"] and m["settling_time_s"] is not None
    assert m["shape_error"] < m["settling_threshold_m"]
    assert 0.15 < m["messages_lost"] / m["messages_sent"] < 0.25


# --- bad input ------------------------------------------------------------------------


LEADERS = (TASKS / "leaders.toml").read_text()
MOTION = 'kind = "velocity"\nvelocity = [0.25, 0.0]'


@pytest.mark.parametrize("old, new, words", [
    ("leaders = [1, 2]", "leaders = [7]", "formation.leaders[0] = 7 but there are 6 robots"),
    ("leaders = [1, 2]", "leaders = [1, 1]", "names a robot twice"),
    ("leaders = [1, 2]", "leaders = []", "formation.leaders = []"),
    (MOTION, 'kind = "waypoints"\npoints = [[0.0, 0.0]]', "needs at least two"),
    (MOTION, MOTION + "\nradius = 2.0", "formation.motion.radius belongs to kind = 'circle'"),
    ("", "[communication]\ndropout = 1.0", "communication.dropout = 1: a probability"),
    ("", "[communication]\ndelay_s = -0.1", "communication.delay_s = -0.1"),
    ("", "[communication]\ndelay_s = 0.015", "not a whole number of steps"),
    ("", "[communication]\nrate_hz = 300.0", "communication.rate_hz = 300"),
    ("", '[communication]\nmodel = "gilbert_elliott"\ndropout = 0.9\nburst_length = 2.0',
     "communication.burst_length = 2 is too short"),
])
def test_bad_input_is_refused_in_one_line(capsys, tmp_path, old, new, words):
    text = LEADERS + "\n" + new + "\n" if not old else LEADERS.replace(old, new)
    assert text != LEADERS
    f = tmp_path / "bad.toml"
    f.write_text(text)
    code, stdout, err = cli(capsys, "validate", f)
    lines = err.strip().splitlines()
    assert code == 2, (code, stdout, err)
    assert len(lines) == 1 and "Traceback" not in stdout + err, err
    assert words in lines[0], lines[0]


def test_the_communication_study_plans_its_144_runs(capsys, tmp_path):
    """examples/studies/communication.toml (not run by the suite: 144 runs of 12 robots) is a
    valid sweep of what its comment says: 3 controllers x 4 delays x 3 losses x 2 ranges x 2
    seeds, every variant a valid scenario."""
    study = ROOT / "examples" / "studies" / "communication.toml"
    code, out, err = cli(capsys, "sweep", study, "--out", tmp_path / "s", "--dry-run")
    assert code == 0, err
    assert "144 runs = 3 controller x 4 communication.delay_s x 3 communication.dropout x 2 " \
           "communication.range_m x 2 seeds" in out + err
    base = load_scenario(ROOT / "examples" / "studies" / "communication_base.toml")
    assert base.robots.count == 12 and base.communication.rate_hz == 50.0
