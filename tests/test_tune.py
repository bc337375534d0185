"""phalanx.tune and ``phalanx tune``: gradients of objectives of a run with respect to named
scenario parameters against central finite differences of ``phalanx.run``, the objectives
against the metrics they stand for, bad input, and the command line's outputs.

The gradient runs are short (0.3-0.5 s of Example I and II, continuous loop) so that each
forward-mode program compiles once (module fixtures) in well under a minute.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import cli

import phalanx
from phalanx import tune

pytest.importorskip("optax")

ROOT = Path(__file__).resolve().parents[1]
FD_REL = 1e-5  # relative step of the finite differences of phalanx.run


def short(path: str, duration: float, **controller):
    d = phalanx.load_scenario(ROOT / path).model_dump()
    d["simulation"]["duration"] = duration
    d["controller"].update(controller)
    return phalanx.scenario_from_dict(d)


def central_differences(s, params, objective):
    """dJ/dp by central differences of J(phalanx.run(scenario with p +- h))."""
    values = tune.resolve_parameters(s, params)
    base = tune._lists(s.model_dump())
    out = {}
    for p, v in values.items():
        h = FD_REL * abs(v)
        up = tune.value(tune._variant(base, {**values, p: v + h}, "up"), objective)
        down = tune.value(tune._variant(base, {**values, p: v - h}, "down"), objective)
        out[p] = (up - down) / (2 * h)
    return out


@pytest.fixture(scope="module")
def example1():
    return short("examples/paper/example1.toml", 0.5)


FL_OBJECTIVE = "final_potential+0.1*effort+settling"


def test_fl_gradient_matches_finite_differences_of_run(example1):
    params = ["controller.k1", "controller.k2", "robots.m"]
    value, grad = tune.value_and_gradient(example1, params, FL_OBJECTIVE)
    # the program is phalanx.run's: the same objective at the point
    assert value == pytest.approx(tune.value(example1, FL_OBJECTIVE), rel=1e-12)
    fd = central_differences(example1, params, FL_OBJECTIVE)
    for p in params:
        assert abs(grad[p]) > 1e-6, p  # each parameter matters
        assert grad[p] == pytest.approx(fd[p], rel=1e-4), p


def test_adaptive_gradient_matches_finite_differences_of_run():
    """k1 and r enter P of (45) through SciPy's Riccati solve, rho only through it: the
    build's derivative is part of the chain."""
    s = short("examples/paper/example2.toml", 0.3)
    params = ["controller.k1", "controller.r", "controller.rho", "controller.gamma1"]
    objective = "final_potential+settling"
    grad = tune.gradient(s, params, objective)
    fd = central_differences(s, params, objective)
    for p in params:
        assert abs(grad[p]) > 1e-7, p
        assert grad[p] == pytest.approx(fd[p], rel=1e-4), p


def test_objectives_are_the_metrics_they_stand_for():
    """final_potential and effort are the metrics final_potential and control_effort; the
    settling surrogate is the settling time to within the edge's width."""
    s = phalanx.load_scenario(ROOT / "examples/paper/example1.toml")
    total, terms = tune.value(s, "final_potential+effort+settling", terms=True)
    m = phalanx.run(s).metrics
    assert terms["final_potential"] == pytest.approx(m["final_potential"], rel=1e-12)
    assert terms["effort"] == pytest.approx(m["control_effort"], rel=1e-12)
    assert terms["settling"] == pytest.approx(m["settling_time_s"], rel=0.1)
    assert total == pytest.approx(sum(terms.values()), rel=1e-12)


def test_clearance_penalty_of_two_bodies():
    """Two bodies of radius 0.1 m at centre distance d: the penalty rate is
    max(0, 1 - (d - 0.2) / delta)^2 and its integral over a constant record is rate x T."""
    import jax.numpy as jnp

    t = jnp.linspace(0.0, 2.0, 5)
    consts = {"radius": jnp.array([0.1, 0.1]), "circles": jnp.zeros((0, 3)),
              "polygons": jnp.zeros((0, 3, 2))}
    static = {"pair_i_all": np.array([0]), "pair_j_all": np.array([1])}
    for d in (0.21, 0.24, 0.5):
        xy = jnp.broadcast_to(jnp.array([[0.0, 0.0], [d, 0.0]]), (5, 2, 2))
        plant = jnp.concatenate([xy, jnp.zeros((5, 2, 3))], axis=-1)
        got = tune.objective_terms(["min_clearance"], t, plant, None, None, jnp.zeros(2),
                                   consts, static)["min_clearance"]
        rate = max(0.0, 1.0 - (d - 0.2) / tune.CLEARANCE_MARGIN) ** 2
        assert float(got) == pytest.approx(2.0 * rate, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize(("params", "objective", "message"), [
    ("controller.k3", "final_potential", "did you mean .*controller.k1"),
    ("controler.k1", "final_potential", "did you mean .*controller.k1"),
    ("controller.error_start", "final_potential", "is not a float"),
    ("robots.count", "final_potential", "is not a float"),
    ("simulation.dt", "final_potential", "no gradient"),
    ("controller.k1,controller.k1", "final_potential", "named twice"),
    ("controller.k1", "final_potentail", "did you mean final_potential"),
    ("controller.k1", "final_potential+-1*effort", "weight"),
    ("controller.k1", "", "give one of"),
])
def test_bad_input_is_one_value_error(example1, params, objective, message):
    with pytest.raises(ValueError, match=message) as e:
        tune.gradient(example1, params, objective)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("g", [1.1e14, math.nan, -math.inf])
def test_exploding_or_non_finite_gradient_is_refused(g):
    """dJ/dk1 of the TurtleBot3 example at a 10 ms step was -1.1e14 (docs/differentiability.md):
    a derivative that large relative to J and k1 is refused in one line."""
    with pytest.raises(ValueError, match="sensitivity to small changes") as e:
        tune._check_gradient({"controller.k1": g}, {"controller.k1": 15.0}, "tb3", 9.3)
    assert "\n" not in str(e.value)
    tune._check_gradient({"controller.k1": 0.035}, {"controller.k1": 15.0}, "tb3", 9.3)


@pytest.mark.parametrize("lr", [0.0, -0.1, math.nan])
def test_learning_rate_must_be_positive(example1, lr):
    with pytest.raises(ValueError, match="learning rate"):
        tune.tune(example1, "controller.k1", steps=1, learning_rate=lr)


@pytest.mark.parametrize(("args", "message"), [
    (["--params", "controller.kk1"], "did you mean controller.k1"),
    (["--params", "controller.error_start"], "is not a float"),
    (["--params", "controller.k1", "--objective", "settle"], "did you mean settling"),
    (["--params", "controller.k1", "--lr", "0"], "--learning-rate 0"),
    (["--params", "controller.k1", "--lr", "-1"], "--learning-rate -1"),
    (["--params", "controller.k1", "--bounds", "controller.k1=5"], "PATH=LOW:HIGH"),
    (["--params", "controller.k1", "--bounds", "controller.k1=9:2"], "LOW < HIGH"),
])
def test_cli_bad_input_exits_2_in_one_line(capsys, tmp_path, args, message):
    code, out, err = cli(capsys, "tune", ROOT / "examples/paper/example1.toml", *args,
                         "--out", tmp_path / "o")
    assert code == 2, err
    assert message in err
    assert err.strip().count("\n") == 0 and "Traceback" not in err
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_cli_tune_writes_its_outputs(capsys, tmp_path, example1):
    scenario = tmp_path / "fl.toml"
    d = phalanx.load_scenario(ROOT / "examples/paper/example1.toml")
    from phalanx.io.report import scenario_toml

    scenario.write_text(scenario_toml(tune._lists(example1.model_dump())))
    assert d.simulation.duration == 30.0  # the shipped file is untouched
    out = tmp_path / "out"
    code, stdout, err = cli(capsys, "tune", scenario, "--params", "controller.k1,controller.k2",
                            "--objective", FL_OBJECTIVE, "--steps", "3", "--lr", "0.1",
                            "--out", out, "--json")
    assert code == 0, err
    data = json.loads(stdout)
    for name in ("objective.png", "tune.json", "tune.md", "tuned.toml"):
        assert (out / name).is_file(), name
    its = data["iterations"]
    assert [h["step"] for h in its] == [0, 1, 2, 3]
    assert data["objective_best"] <= data["objective_start"]
    # Adam's first step moves each parameter by the learning rate (relative), against its
    # gradient
    for p, start in data["initial"].items():
        g = its[0]["gradient"][p]
        assert its[1]["values"][p] == pytest.approx(start * (1 - 0.1 * np.sign(g)), rel=1e-6)
    tuned = tomllib.loads((out / "tuned.toml").read_text())
    assert tuned["controller"]["k1"] == pytest.approx(data["best"]["controller.k1"])
    assert phalanx.load_scenario(out / "tuned.toml").controller_config().k2 == pytest.approx(
        data["best"]["controller.k2"])
    assert "| final_potential |" in (out / "tune.md").read_text()
    # an earlier tune is replaced only with --overwrite; the scenario beside it is never
    code, _, err = cli(capsys, "tune", scenario, "--params", "controller.k1", "--steps", "0",
                       "--out", out)
    assert code == 2 and "--overwrite" in err
    code, _, err = cli(capsys, "tune", scenario, "--params", "controller.k1", "--steps", "0",
                       "--out", tmp_path)
    assert code == 2 and "no phalanx run wrote" in err
    assert scenario.is_file()


TB3 = ROOT / "examples/tuning/turtlebot3_fl.toml"
TB3_ARGS = {"params": "controller.k1,controller.k2", "objective": "settling+0.1*effort"}


@pytest.mark.skipif(not os.environ.get("PHALANX_SLOW_TESTS"),
                    reason="the README's TurtleBot3 example: several minutes; "
                           "PHALANX_SLOW_TESTS=1")
def test_readme_turtlebot3_example_lowers_its_objective():
    """The README's table: 9.285 -> 8.918, settling 9.03 -> 8.70 s, effort 2.855 -> 2.497."""
    r = tune.tune(TB3, TB3_ARGS["params"], TB3_ARGS["objective"], steps=15,
                  learning_rate=0.1)
    assert r.objective_start == pytest.approx(9.285, abs=5e-4)
    assert r.objective_best == pytest.approx(8.918, abs=5e-4)
    assert not r.after["diverged"]
    assert r.after["settling_time_s"] < r.before["settling_time_s"]
    assert r.after["control_effort"] < 0.9 * r.before["control_effort"]
    assert r.after["peak_wheel_torque_ratio"] <= 1.0


def test_readme_turtlebot3_example_first_steps_descend():
    """The README's example, two steps: the objective falls from the first step."""
    r = tune.tune(TB3, TB3_ARGS["params"], TB3_ARGS["objective"], steps=2, learning_rate=0.1,
                  metrics=False)
    objectives = [h["objective"] for h in r.history]
    assert objectives[1] < objectives[0] and objectives[2] < objectives[1]
