"""The closed loop: Example I's convergence, the error dynamics (27), both error starts,
other formations, the sampled loop, failures and divergence."""

import copy

import numpy as np
import pytest
from scipy.linalg import expm

import phalanx
from phalanx.config.scenario import scenario_from_dict

EX1 = {
    "name": "ex1",
    "robots": {
        "count": 6, "m": 0.2, "J": 1.0, "L": 0.1,
        "poses": [[0.6, -0.8, 0.3], [0.9, 0.4, 2.0], [-1.0, 1.0, -0.8], [-0.5, -0.2, 1.2],
                  [0.1, 0.9, -2.5], [-0.7, -0.9, 0.5]],
    },
    "formation": {"shape": "hexagon"},
    "controller": {"kind": "feedback_linearization", "k1": 15.0, "k2": 4.0},
    "simulation": {"dt": 0.01, "duration": 30.0},
}


def scen(**changes):
    d = copy.deepcopy(EX1)
    for path, value in changes.items():
        node = d
        keys = path.split("__")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return scenario_from_dict(d)


@pytest.fixture(scope="module")
def example1():
    return phalanx.run(phalanx.load_scenario("examples/paper/example1.toml"))


def test_example1_meets_the_paper(example1):
    m = example1.metrics
    assert not m["diverged"]
    assert m["final_potential"] < 1e-4
    assert m["settling_time_s"] is not None and m["settling_time_s"] < 20
    assert m["shape_error"] < 0.01
    pot = example1.dataset["potential"].values
    assert pot[0] > 10 and pot[-1] < 1e-6 * pot[0]


def test_error_obeys_linear_dynamics_27():
    """With known dynamics e'' + k1 e' + k2 e = 0 exactly: compare e(t) with expm of (27).

    The start is stiff (the quartic potential), so this uses a 1 ms step to keep RK4's own
    error out of the comparison."""
    r = phalanx.run(scen(simulation__dt=0.001, simulation__duration=2.0))
    ds = r.dataset
    e = ds["ctrl_e"].values
    ed = ds["ctrl_edot"].values
    t = ds["time"].values
    A = np.array([[0.0, 1.0], [-4.0, -15.0]])
    for k in (100, 500, 1000, 2000):
        Phi = expm(A * t[k])
        for i in range(6):
            for a in range(2):
                pred = Phi @ np.array([e[0, i, a], ed[0, i, a]])
                np.testing.assert_allclose([e[k, i, a], ed[k, i, a]], pred,
                                           atol=1e-6 * (1 + abs(pred).max()))


def test_paper_error_start_drives_centroid_to_origin(example1):
    z = example1.dataset["z"].values
    assert np.linalg.norm(z[0].mean(0)) > 0.05
    assert np.linalg.norm(z[-1].mean(0)) < 1e-3


def test_zero_error_start_keeps_centroid():
    r = phalanx.run(scen(controller__error_start="zero", simulation__duration=15.0))
    z = r.dataset["z"].values
    assert r.metrics["centroid_drift"] < 1e-4  # exactly 0 in continuous time; RK4 error only
    assert r.metrics["shape_error"] < 0.01
    np.testing.assert_allclose(z[-1].mean(0), z[0].mean(0), atol=1e-4)


@pytest.mark.parametrize(
    "n,formation,dt",
    [(5, {"shape": "polygon"}, 0.01), (8, {"shape": "polygon", "radius": 1.2}, 0.005),
     (4, {"shape": "line", "spacing": 0.8}, 0.01)],
)
def test_other_formations_converge_from_random_starts(n, formation, dt):
    """Random starts in [-1, 1]^2. Eight robots start with F near 260: stiffer, so a 5 ms step
    (at 10 ms RK4 diverges, and the stiffness check says so before the run)."""
    s = scen(robots={"count": n, "m": 0.2, "J": 1.0, "L": 0.1, "random": {"seed": n}},
             formation=formation, simulation__duration=20.0, simulation__dt=dt)
    r = phalanx.run(s)
    assert not r.metrics["diverged"]
    assert r.metrics["shape_error"] < 0.01, r.metrics
    assert r.metrics["settling_time_s"] < 20


def test_sampled_loop_with_fast_control_matches_continuous():
    cont = phalanx.run(scen(simulation__duration=3.0))
    samp = phalanx.run(scen(simulation__duration=3.0, simulation__loop="sampled",
                            simulation__dt=0.001, simulation__substeps=2))
    zc = cont.dataset["z"].values[-1]
    zs = samp.dataset["z"].values[-1]
    np.testing.assert_allclose(zs, zc, atol=5e-3)


def test_failed_robot_stays_put_and_others_form_around_it():
    r = phalanx.run(scen(failures=[{"robot": 3, "time": 0.0}]))
    x = r.dataset["x"].values
    y = r.dataset["y"].values
    assert np.ptp(x[:, 2]) == 0 and np.ptp(y[:, 2]) == 0
    assert np.all(r.dataset["v"].values[:, 2] == 0)
    assert r.metrics["shape_error"] < 0.01


def test_divergence_is_caught_and_reported():
    s = scen(simulation__dt=0.05, simulation__duration=10.0,
             robots__poses=[[2.0, -2.0, 0.3], [1.8, 1.9, 2.0], [-2.0, 2.0, -0.8],
                            [-1.5, -0.2, 1.2], [0.1, 1.9, -2.5], [-1.9, -1.9, 0.5]])
    r = phalanx.run(s)
    m = r.metrics
    assert m["diverged"]
    d = m["divergence"]
    assert 0 < d["time_s"] <= 10.0 and 1 <= d["robot"] <= 6
    assert "dt" in d["advice"]
    # what was computed before the divergence is kept, finite
    t = r.dataset["time"].values
    assert len(t) >= 1 and t[-1] < d["time_s"] + 1e-9
    assert np.all(np.isfinite(r.dataset["x"].values))


def test_actuator_saturation_limits_inputs():
    r = phalanx.run(scen(actuators={"force_limit": 5.0, "torque_limit": 50.0},
                         simulation__duration=5.0))
    assert r.metrics["peak_force"] <= 5.0 + 1e-12
    assert r.metrics["peak_torque"] <= 50.0 + 1e-12
