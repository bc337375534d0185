"""Identification of m and J (model (9)) on simulated runs with known parameters: exact on
clean records, unbiased with calibrated confidence intervals under velocity noise, the wheel
speed limit found where saturation shows, the preset file usable by scenarios; bad input
refused in one line."""

import json
import math

import numpy as np
import pytest
from conftest import cli

import phalanx
from phalanx.config.scenario import scenario_from_dict
from phalanx.studies.identify import IdentifyError, identify, identify_result

M_TRUE, J_TRUE = 1.3, 3.1e-3  # not the Burger preset's (1.0, 2.37e-3)

POSES = [[0.9, -1.2, 0.3], [1.35, 0.6, 2.0], [-1.5, 1.5, -0.8], [-0.75, -0.3, 1.2],
         [0.15, 1.35, -2.5], [-1.05, -1.35, 0.5]]


def scenario(limits="turtlebot3_burger", loop="sampled", dt=0.05, duration=15.0,
             max_wheel_speed=None):
    controller = {"kind": "kinematic", "limits": limits}
    if max_wheel_speed is not None:
        controller["max_wheel_speed"] = max_wheel_speed
    return scenario_from_dict({
        "name": "identify_test",
        "robots": {"count": 6, "preset": "turtlebot3_burger", "m": M_TRUE, "J": J_TRUE,
                   "poses": POSES},
        "formation": {"shape": "hexagon", "radius": 1.0},
        "controller": controller,
        "actuators": {"wheels": True},
        "simulation": {"loop": loop, "dt": dt, "substeps": 5 if loop == "sampled" else 1,
                       "duration": duration},
    })


@pytest.fixture(scope="module")
def within_limits():
    """Commands kept within the Burger's wheel speed limit (no saturation): the controller
    asks for at most 6 rad/s per wheel, below the motors' 6.67 where their envelope acts."""
    return phalanx.run(scenario(max_wheel_speed=6.0))


@pytest.fixture(scope="module")
def saturating():
    """Commands up to a Waffle Pi's limits on Burgers: the wheels saturate at 6.67 rad/s."""
    return phalanx.run(scenario(limits="turtlebot3_waffle_pi"))


def data(res):
    ds = res.dataset
    return (np.asarray(ds["time"]), np.asarray(ds["v"]), np.asarray(ds["omega"]),
            np.asarray(ds["u"]))


def test_clean_records_give_m_and_j_exactly(within_limits):
    ident = identify_result(within_limits)
    assert ident.preset == "turtlebot3_burger"
    assert ident.m.value == pytest.approx(M_TRUE, rel=1e-9)
    assert ident.J.value == pytest.approx(J_TRUE, rel=1e-9)
    for f in ident.m_robot + ident.J_robot:
        assert f.samples > 100 and f.residual < 1e-9
    # the controller keeps the wheels at the motors' limit, where the envelope leaves them
    # a little short of it: that shows as saturation at the preset's limit
    assert ident.max_wheel_speed in (None, pytest.approx(0.22 / 0.033, rel=1e-6))


def test_a_wheel_held_by_the_controllers_own_limit_is_not_saturation():
    # commands within 5 rad/s per wheel, the motors good for 6.67: the wheels sit at 5 rad/s
    # for long stretches, following (9) exactly there
    res = phalanx.run(scenario(max_wheel_speed=5.0))
    ident = identify_result(res)
    wheel = res.metrics["peak_wheel_speed_ratio"] * 0.22 / 0.033
    assert wheel == pytest.approx(5.0, rel=0.01)
    assert ident.max_wheel_speed is None
    assert ident.m.value == pytest.approx(M_TRUE, rel=1e-9)
    assert ident.J.value == pytest.approx(J_TRUE, rel=1e-9)
    # nor with noisy velocities (2 mm/s, 0.01 rad/s)
    t, v, w, u = data(res)
    for seed in range(10):
        rng = np.random.default_rng(seed)
        noisy = identify(t, v + 0.002 * rng.standard_normal(v.shape),
                         w + 0.01 * rng.standard_normal(w.shape), u, preset="turtlebot3_burger")
        assert noisy.max_wheel_speed is None, seed


@pytest.mark.parametrize("noise_v, noise_w", [(0.002, 0.01), (0.005, 0.03)])
def test_saturation_shows_through_velocity_noise(saturating, noise_v, noise_w):
    """Wheels at the motors' no-load speed, velocities noisy: a single interval's shortfall
    (median 0.03 rad/s here) is hidden in the noise (0.07-0.2 rad/s per wheel), the largest
    speed seen lies a few noise levels above the limit; the band's mean shortfall still shows
    the limit in every draw, and leaving its intervals out keeps m and J unbiased (with them
    kept J came out 2 % high)."""
    t, v, w, u = data(saturating)
    draws, errors = 40, []
    for seed in range(draws):
        rng = np.random.default_rng(seed)
        ident = identify(t, v + noise_v * rng.standard_normal(v.shape),
                         w + noise_w * rng.standard_normal(w.shape), u,
                         preset="turtlebot3_burger")
        assert ident.max_wheel_speed == pytest.approx(0.22 / 0.033, rel=0.005), seed
        errors.append((ident.m.value / M_TRUE - 1, ident.J.value / J_TRUE - 1))
    errors = np.asarray(errors)
    mean, se = errors.mean(0), errors.std(0, ddof=1) / math.sqrt(draws)
    assert np.all(np.abs(mean) < 3 * se), (mean, se)


def test_noisy_velocities_unbiased_and_the_intervals_cover_the_truth(within_limits):
    t, v, w, u = data(within_limits)
    covered_m = covered_J = 0
    draws = 40
    errors = []
    for seed in range(draws):
        rng = np.random.default_rng(seed)
        vn = v + 0.002 * rng.standard_normal(v.shape)  # 2 mm/s
        wn = w + 0.01 * rng.standard_normal(w.shape)  # 0.01 rad/s
        ident = identify(t, vn, wn, u, preset="turtlebot3_burger", level=0.95)
        covered_m += ident.m.low <= M_TRUE <= ident.m.high
        covered_J += ident.J.low <= J_TRUE <= ident.J.high
        errors.append((ident.m.value / M_TRUE - 1, ident.J.value / J_TRUE - 1))
    errors = np.asarray(errors)
    # unbiased: the mean error over the draws is within 3 standard errors of zero
    mean, se = errors.mean(0), errors.std(0, ddof=1) / math.sqrt(draws)
    assert np.all(np.abs(mean) < 3 * se + 1e-4), (mean, se)
    assert np.all(np.abs(errors) < 0.03)
    # 95 % intervals: a binomial(40, 0.95) falls below 34 with probability < 1 %
    assert covered_m >= 34 and covered_J >= 34, (covered_m, covered_J)
    # the interval's width is proportional to the noise: twice the noise, twice as wide
    rng = np.random.default_rng(7)
    e_v, e_w = rng.standard_normal(v.shape), rng.standard_normal(w.shape)
    a = identify(t, v + 0.002 * e_v, w + 0.01 * e_w, u, preset="turtlebot3_burger")
    b = identify(t, v + 0.004 * e_v, w + 0.02 * e_w, u, preset="turtlebot3_burger")
    for fa, fb in ((a.m, b.m), (a.J, b.J)):
        assert (fb.high - fb.low) / (fa.high - fa.low) == pytest.approx(2.0, rel=0.1)


def test_saturation_shows_the_wheel_speed_limit_and_is_left_out_of_the_fit(saturating):
    assert saturating.metrics["peak_wheel_speed_ratio"] == pytest.approx(1.0, abs=1e-9)
    ident = identify_result(saturating)
    assert ident.max_wheel_speed == pytest.approx(0.22 / 0.033, rel=1e-6)
    assert ident.wheel_samples_at_limit > 0.02
    assert ident.m.value == pytest.approx(M_TRUE, rel=1e-6)
    assert ident.J.value == pytest.approx(J_TRUE, rel=1e-6)


def test_continuous_loop_records_by_the_trapezoid():
    res = phalanx.run(scenario(loop="continuous", dt=0.01, duration=6.0))
    ident = identify_result(res)  # continuous loop: the input varies across an interval
    assert ident.m.value == pytest.approx(M_TRUE, rel=0.01)
    assert ident.J.value == pytest.approx(J_TRUE, rel=0.02)
    assert ident.m.low <= M_TRUE * 1.01 and ident.m.high >= M_TRUE * 0.99


def test_cli_writes_a_preset_scenarios_use_from_a_result_and_from_a_bag(within_limits, capsys,
                                                                       tmp_path):
    pytest.importorskip("rosbags")
    within_limits.save(tmp_path / "result.nc")
    code, _, err = cli(capsys, "identify", tmp_path / "result.nc", "--out",
                       tmp_path / "preset.toml")
    assert code == 0, err
    assert "m = 1.3 kg" in err
    s = phalanx.load_scenario(tmp_path / "preset.toml")
    m, J, _ = s.robots.parameters()
    np.testing.assert_allclose(m, M_TRUE, rtol=1e-5)
    np.testing.assert_allclose(J, J_TRUE, rtol=1e-5)
    assert s.robots.preset == "turtlebot3_burger" and s.actuators.wheels
    assert "95 % interval" in (tmp_path / "preset.toml").read_text()
    # the same from the run's bag (Odometry and the WrenchStamped inputs)
    code, _, err = cli(capsys, "export-bag", tmp_path / "result.nc", tmp_path / "bag", "-q")
    assert code == 0, err
    code, _, err = cli(capsys, "identify", tmp_path / "bag", "--out", tmp_path / "p2.toml")
    assert code == 0, err
    m2, J2, _ = phalanx.load_scenario(tmp_path / "p2.toml").robots.parameters()
    np.testing.assert_allclose(m2, M_TRUE, rtol=1e-5)
    np.testing.assert_allclose(J2, J_TRUE, rtol=1e-5)
    # refused: an existing file without --overwrite; a bag without inputs
    code, _, err = cli(capsys, "identify", tmp_path / "result.nc", "--out",
                       tmp_path / "preset.toml")
    assert code == 2 and "--overwrite" in err and len(err.strip().splitlines()) == 1
    import shutil

    nowrench = tmp_path / "nowrench"
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([tmp_path / "bag"], default_typestore=ts) as r, Writer(
            nowrench, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for c, stamp, raw in r.messages():
            if c.msgtype.endswith("WrenchStamped"):
                continue
            if c.topic not in conns:
                conns[c.topic] = w.add_connection(c.topic, c.msgtype, typestore=ts)
            w.write(conns[c.topic], stamp, raw)
    shutil.rmtree(tmp_path / "bag")
    code, _, err = cli(capsys, "identify", nowrench, "--out", tmp_path / "p3.toml")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "robot_1 has no input topic (geometry_msgs/msg/WrenchStamped" in err
    assert not (tmp_path / "p3.toml").exists()
    assert not list(tmp_path.glob(".p3.toml*"))


def test_inputs_that_do_not_move_the_robot_are_refused(within_limits):
    t, v, w, u = data(within_limits)
    with pytest.raises(IdentifyError, match="zero throughout"):
        identify(t, v, w, np.zeros_like(u), preset="turtlebot3_burger")
    rng = np.random.default_rng(0)
    with pytest.raises(IdentifyError, match="cannot be fitted|do not follow the inputs"):
        identify(t, v, w, rng.standard_normal(u.shape), preset="turtlebot3_burger")
    with pytest.raises(IdentifyError, match="--level"):
        identify(t, v, w, u, level=1.5)
    metrics = json.loads(within_limits.dataset.attrs["metrics"])
    assert not metrics["diverged"]
