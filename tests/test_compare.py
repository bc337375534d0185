"""phalanx compare: a row per controller, variants, study files, output files, CLI errors."""

import jax

jax.config.update("jax_enable_x64", True)

import csv  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from phalanx.studies.compare import (  # noqa: E402
    Case,
    CompareError,
    Variant,
    build_run,
    compare_scenario,
    compare_study,
    is_study_file,
    make_cases,
    resolve_controllers,
    run_comparison,
    write_comparison,
)

# the settings of tests/test_baselines.py, so its compiled loops are reused in one session
SCENARIO = """
name = "cmp_check"
[robots]
count = 6
m = 0.2
J = 1.0
L = 0.1
[robots.random]
x = [-1.0, 1.0]
y = [-1.0, 1.0]
seed = 3
[formation]
shape = "hexagon"
[controller]
kind = "feedback_linearization"
[simulation]
loop = "continuous"
dt = 0.01
duration = 6.0
record_every = 10
"""


@pytest.fixture
def scenario_file(tmp_path):
    p = tmp_path / "cmp_check.toml"
    p.write_text(SCENARIO)
    return p


def test_compare_gives_a_row_per_controller_and_writes_files(scenario_file, tmp_path):
    names = ["kinematic", "pd_gradient", "fuzzy_smc"]  # compiled in test_baselines.py too
    comp = compare_scenario(scenario_file, names)
    assert [r["controller"] for r in comp.rows] == names
    for r in comp.rows:
        assert not r["diverged"]
        assert r["shape_error"] < 1e-2, r
        assert r["settling_time_s"] is not None and r["settling_time_s"] < 6.0
        for k in ("peak_force", "peak_torque", "control_effort", "min_distance"):
            assert np.isfinite(r[k]) and r[k] > 0
    out = tmp_path / "out"
    write_comparison(comp, out)
    for f in ("comparison.md", "comparison.json", "comparison.csv", "shape_error.png",
              "potential.png", "effort.png"):
        assert (out / f).stat().st_size > 0, f
    with open(out / "comparison.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["controller"] for r in rows] == names
    data = json.loads((out / "comparison.json").read_text())
    assert len(data["rows"]) == 3
    md = (out / "comparison.md").read_text()
    assert all(f"| {n} |" in md for n in names)


def test_plant_scaling_keeps_the_nominal_model_except_for_the_oracle(scenario_file):
    from phalanx.config.scenario import load_scenario_dict

    data = load_scenario_dict(scenario_file)
    case = Case("heavy", "cmp_check", Variant(name="m +50%", plant_m_scale=1.5), data)
    specs = {s.name: s for s in resolve_controllers(["fl_nominal", "fl_oracle", "pd_gradient"])}
    for name, m_model in (("fl_nominal", 0.2), ("fl_oracle", 0.3), ("pd_gradient", 0.2)):
        built, _ = build_run(case, specs[name], {})
        np.testing.assert_allclose(built.system.robots.m, 0.3)  # the plant is heavier
        np.testing.assert_allclose(built.system.controller.m_model, m_model)
    built, _ = build_run(case, specs["fl_nominal"], {"m_error": 0.5})
    np.testing.assert_allclose(built.system.controller.m_model, 0.3)


def test_the_oracle_of_a_scaled_plant_keeps_the_filter_and_the_sampled_period(scenario_file):
    """The oracle's controller, built again for the scaled plant, is wrapped as the build
    wraps every controller: the [safety] filter after it, the sampled period applied."""
    from phalanx.config.scenario import load_scenario_dict
    from phalanx.controllers.safe import SafeController

    data = load_scenario_dict(scenario_file)
    data["safety"] = {"kind": "cbf"}
    case = Case("heavy", "cmp_check", Variant(name="m +50%", plant_m_scale=1.5), data)
    spec = resolve_controllers(["fl_oracle"])[0]
    built, _ = build_run(case, spec, {})
    assert isinstance(built.system.controller, SafeController)
    np.testing.assert_allclose(built.system.controller.inner.m_model, 0.3)
    adaptive = type(spec)("adaptive_oracle", {"kind": "adaptive_fuzzy_hinf"}, oracle=True)
    sampled = dict(data, simulation=dict(data["simulation"], loop="sampled", dt=0.05))
    built, _ = build_run(Case("heavy", "cmp_check", case.variant, sampled), adaptive, {})
    inner = built.system.controller.inner
    np.testing.assert_allclose(inner.m_guess, 0.3)
    assert inner.saturation_aware and inner.chi_rate is not None


def test_variants_run_as_one_batch(scenario_file):
    from phalanx.config.scenario import load_scenario_dict

    cases = make_cases([("cmp_check", load_scenario_dict(scenario_file))],
                       [Variant(name="m +50%", plant_m_scale=1.5)])
    comp = run_comparison(cases, resolve_controllers(["pd_gradient"]))
    assert [r["case"] for r in comp.rows] == ["cmp_check", "cmp_check / m +50%"]
    # the passive PD baseline converges with the wrong mass too
    assert all(r["shape_error"] < 1e-2 and not r["diverged"] for r in comp.rows)
    assert comp.rows[0]["control_effort"] != comp.rows[1]["control_effort"]


def test_study_file(scenario_file, tmp_path):
    study = tmp_path / "study.toml"
    study.write_text(f"""
[study]
name = "tiny_study"
scenarios = ["{scenario_file.name}"]
controllers = ["pd_gradient"]
[nominal]
m_error = 0.5
[[variants]]
name = "m +50%"
plant_m_scale = 1.5
""")
    assert is_study_file(study) and not is_study_file(scenario_file)
    comp = compare_study(study)
    assert comp.name == "tiny_study"
    assert len(comp.rows) == 2 and comp.controllers == ["pd_gradient"]


def test_unknown_controller_is_a_one_line_error(scenario_file, tmp_path, capsys, monkeypatch):
    with pytest.raises(CompareError, match="unknown controller 'nope'"):
        resolve_controllers(["pd_gradient", "nope"])
    from phalanx.cli.app import main

    monkeypatch.setattr(sys, "argv", ["phalanx", "compare", str(scenario_file),
                                      "--controllers", "kinematic,nope", "--out",
                                      str(tmp_path / "x")])
    with pytest.raises(SystemExit) as e:
        main()
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "nope" in err[0]


def test_complexity_rules_flat_for_the_proposed_and_8n_for_smc(tmp_path):
    from phalanx.studies.complexity import (
        PROPOSED,
        SMC,
        available_kinds,
        complexity_study,
        write_complexity,
    )

    res = complexity_study((2, 5), repeats=1, min_time=0.0)
    rows = res["rows"]
    assert [r[f"{SMC}_rules"] for r in rows] == [16, 40]  # 8N per robot
    assert [r[f"{SMC}_scalars"] for r in rows] == [32, 80]
    if PROPOSED in available_kinds():
        assert len({r[f"{PROPOSED}_rules"] for r in rows}) == 1  # independent of N
        assert rows[0][f"{PROPOSED}_rules"] == 24  # Table 3: 21 for H_hat + 3 for G_hat
    assert all(r[f"{k}_step_s"] > 0 for r in rows for k in res["kinds"])
    files = write_complexity(res, tmp_path)
    assert all(f.stat().st_size > 0 for f in files)
    assert "| 5 |" in (tmp_path / "complexity.md").read_text()


def test_the_study_schema_lives_in_config():
    import phalanx.config.compare as schema
    import phalanx.studies.compare as study

    for name in ("CompareError", "Variant", "Nominal", "Study", "load_study", "is_study_file",
                 "VARIANT_SETS"):
        assert getattr(study, name) is getattr(schema, name)
