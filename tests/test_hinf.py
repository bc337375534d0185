"""The H-infinity criterion (46): w' from the error dynamics equals (34) + (41) without noise."""

import copy

import jax.numpy as jnp
import numpy as np
import pytest

from phalanx.analysis.hinf import hinf_criterion
from phalanx.config.scenario import build, load_scenario, scenario_from_dict
from phalanx.controllers.adaptive_fuzzy import approximation_error, optimal_parameters
from phalanx.model.sensing import true_measurement
from phalanx.runner import metrics_of, simulate_built


@pytest.fixture(scope="module")
def short_example2():
    s = load_scenario("examples/paper/example2.toml")
    d = copy.deepcopy(s.model_dump())
    d["simulation"]["duration"] = 3.0
    d["disturbances"] = [{"kind": "sinusoid", "force": 0.05, "torque": 0.2, "frequency": 0.5}]
    built = build(scenario_from_dict(d))
    traj, _ = simulate_built(built)
    return built, traj


def test_w_prime_matches_equations_34_41(short_example2):
    built, traj = short_example2
    h = hinf_criterion(built, traj, series=True)
    rob = built.system.robots
    ctrl = built.system.controller
    ps, gs = optimal_parameters(rob.m, rob.J, rob.L, h_basis=ctrl.h_basis, g_basis=ctrl.g_basis)
    for k in (0, 50, 150, 300):
        meas = true_measurement(jnp.asarray(traj.plant[k]), rob.L)
        w = approximation_error(ps, gs, meas, traj.u_cmd[k], traj.d[k], rob.m, rob.J, rob.L,
                                h_basis=ctrl.h_basis, g_basis=ctrl.g_basis)
        np.testing.assert_allclose(h["w_prime"][k], np.asarray(w), rtol=1e-7,
                                   atol=1e-7 * (1 + np.abs(w).max()))


def test_criterion_sides_are_consistent(short_example2):
    built, traj = short_example2
    m = metrics_of(built, traj)
    assert m["hinf_lhs"] > 0 and m["hinf_rhs"] > 0
    assert m["hinf_ratio"] == pytest.approx(m["hinf_lhs"] / m["hinf_rhs"])
    assert m["hinf_rhs"] == pytest.approx(m["hinf_rhs_initial"] + m["hinf_rhs_disturbance"])
    # the initial term of (46) contains E(0)^T P E(0) with E(0) = [z(0), f(z(0))] (robots at rest)
    assert m["hinf_rhs_initial"] > 0
    assert m["hinf_holds"] == (m["hinf_ratio"] <= 1)


def test_the_criterion_for_many_runs_gives_the_single_runs_values(short_example2):
    """Within ``for_many_runs`` (a batch's members) the criterion is one program compiled
    at XLA's default level with the bases inside; its values and series are the single
    run's (bases on the host, level 0) to round-off."""
    import jax

    from phalanx.analysis import hinf
    from phalanx.analysis.hinf import for_many_runs

    built, traj = short_example2
    one = hinf_criterion(built, traj, series=True)
    hinf._RECORD_TERMS_MANY.clear()
    with for_many_runs():
        many = hinf_criterion(built, traj, series=True)
    assert jax.default_backend() in hinf._RECORD_TERMS_MANY  # the batch form ran
    for k in ("hinf_lhs", "hinf_rhs", "hinf_ratio", "hinf_rhs_initial", "hinf_w_rms"):
        assert many[k] == pytest.approx(one[k], rel=1e-12), k
    np.testing.assert_allclose(many["w_prime"], one["w_prime"], rtol=1e-9,
                               atol=1e-9 * np.abs(one["w_prime"]).max())
    assert many["hinf_robots"] == one["hinf_robots"]
