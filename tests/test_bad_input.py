"""Bad input: every scenario that cannot run is refused by ``validate`` and by ``run`` alike,
before anything is created, in one line on stderr (``error: FILE: KEY ...: FIX``), with exit
code 2 and no traceback; a fuzzing test checks that no mutation of a valid file gets
anything else.
"""

import copy
import json
import math
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from phalanx.cli.app import Settings, main
from phalanx.config.scenario import check_resources, estimate, scenario_from_dict
from phalanx.errors import ScenarioError

ROOT = Path(__file__).resolve().parents[1]
EX1 = (ROOT / "examples/paper/example1.toml").read_text()
EX1_DATA = tomllib.loads(EX1)
HEXAGON = 'shape = "hexagon"          # unit hexagon, Table 1'
NO_HELPERS = Settings(render_worker=False, fast_exit=False, xla_flags=False)


def cli(capsys, *args) -> tuple[int, str, str]:
    try:
        main([str(a) for a in args], settings=NO_HELPERS)
        code = 0
    except SystemExit as e:
        code = e.code or 0
    out, err = capsys.readouterr()
    return code, out, err


def refused(capsys, *args, says=()) -> str:
    """The one line of a refusal; checks the exit code, the form and what it names."""
    code, out, err = cli(capsys, *args)
    lines = err.strip().splitlines()
    assert code == 2, (args, code, out, err)
    assert len(lines) == 1 and lines[0].startswith("error: "), (args, err)
    assert "Traceback" not in out + err, err
    for s in (says,) if isinstance(says, str) else says:
        assert s in lines[0], (s, lines[0])
    return lines[0]


def scenario(tmp_path, text: str, name: str = "bad.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def refused_by_validate_and_run(capsys, tmp_path, text, says) -> str:
    """Refused alike by validate and run, and run creates nothing in --out."""
    f = scenario(tmp_path, text)
    line = refused(capsys, "validate", f, says=(f.name, *says))
    out = tmp_path / "out"
    assert refused(capsys, "run", f, "--out", out, says=(f.name, *says)) == line
    assert not out.exists(), "run created --out before refusing"
    return line


# --- 1. the seed ----------------------------------------------------------------------


def test_seed_beyond_64_bits_is_refused_before_the_run(capsys, tmp_path):
    line = refused_by_validate_and_run(
        capsys, tmp_path, EX1 + "seed = 18446744073709551616\n",
        ("simulation.seed = 18446744073709551616", "2**64 - 1", "use a smaller seed"),
    )
    assert "OverflowError" not in line
    refused_by_validate_and_run(capsys, tmp_path, EX1 + "seed = -1\n", ("simulation.seed = -1",))
    text = EX1.replace("poses = [", "poses_unused = [").replace(
        "[formation]", "[robots.random]\nseed = 18446744073709551616\n\n[formation]")
    text = re.sub(r"poses_unused = \[.*?\n\]\n", "", text, flags=re.S)
    refused_by_validate_and_run(capsys, tmp_path, text, ("robots.random.seed",))


def test_the_largest_seed_gives_a_key_of_its_two_halves():
    import jax
    import numpy as np

    from phalanx.arrays import prng_key

    d = copy.deepcopy(EX1_DATA)
    d["simulation"]["seed"] = 2**64 - 1
    assert scenario_from_dict(d).simulation.seed == 2**64 - 1
    assert np.asarray(prng_key(2**64 - 1)).tolist() == [2**32 - 1, 2**32 - 1]
    assert np.asarray(prng_key(2**40 + 3)).tolist() == [2**8, 3]
    assert np.array_equal(prng_key(12345), jax.random.PRNGKey(12345))
    with pytest.raises(ValueError, match="2\\*\\*64"):
        prng_key(2**64)


# --- 2. memory and time, estimated before anything runs --------------------------------


def _random_start(text: str, count: int) -> str:
    text = text.replace("count = 6", f"count = {count}").replace(HEXAGON, 'shape = "polygon"')
    side = 0.2 * count**0.5  # room for the bodies (radius 0.05 m) to start apart
    return re.sub(r"poses = \[.*?\n\]\n",
                  f"[robots.random]\nseed = 1\nx = [{-side}, {side}]\ny = [{-side}, {side}]\n",
                  text, flags=re.S)


def test_a_swarm_too_large_for_memory_is_refused_with_the_fix(capsys, tmp_path):
    line = refused_by_validate_and_run(
        capsys, tmp_path, _random_start(EX1, 20000),
        ("robots.count = 20000", "of memory", "lower robots.count (at most about"),
    )
    assert "TB" in line


def test_too_many_records_name_record_every(capsys, tmp_path):
    text = _random_start(EX1, 300)
    d = tomllib.loads(text)
    s = scenario_from_dict(d)
    need = estimate(s)
    assert need["records"] == 3001
    # a memory limit a little below the estimate: recording every other step fits
    with pytest.raises(ScenarioError, match=r"set simulation.record_every = 2 \(or more\)"):
        check_resources(s, limit_bytes=int(need["memory_bytes"] * 0.9))
    with pytest.raises(ScenarioError, match="needs at least .*: lower robots.count"):
        check_resources(s, limit_s=need["seconds"] * 0.9)
    assert check_resources(s, limit_bytes=int(need["memory_bytes"]) + 1)["records"] == 3001
    # the estimate is arithmetic on the sizes: N^2 pairs per record dominate
    big = estimate(s, count=600)
    assert 3.5 < big["records_bytes"] / need["records_bytes"] < 4.5


# --- 3. validate checks what run checks --------------------------------------------------


def test_a_distances_table_of_the_wrong_size(capsys, tmp_path):
    text = EX1.replace(HEXAGON, 'shape = "distances"\ndistances = [[0, 1], [1, 0]]')
    refused_by_validate_and_run(
        capsys, tmp_path, text,
        ("formation.distances is 2 x 2 for robots.count = 6", "give a 6 x 6 table"),
    )
    text = EX1.replace(HEXAGON, 'shape = "distances"\ndistances = [[0, 1], [1]]')
    refused_by_validate_and_run(capsys, tmp_path, text, ("formation.distances[1] has 1 entries",))


def test_global_targets_of_the_wrong_length(capsys, tmp_path):
    text = EX1.replace("[formation]\n", "[formation]\nglobal_weight = 1.0\n"
                       "global_targets = [1.0, 2.0]\n")
    refused_by_validate_and_run(
        capsys, tmp_path, text,
        ("formation.global_targets has 2 entries for robots.count = 6", "give one value or 6"),
    )


def test_build_checks_are_validation_checks(capsys, tmp_path):
    knn_table = EX1.replace(HEXAGON, 'shape = "distances"\ngraph = "knn"\ndistances = '
                            + str([[0 if i == j else 1 for j in range(6)] for i in range(6)]))
    refused_by_validate_and_run(capsys, tmp_path, knn_table, ("formation.graph = 'knn'",))
    hexagon7 = EX1.replace("count = 6", "count = 7").replace(
        "[-0.7, -0.9, 0.5],\n]", "[-0.7, -0.9, 0.5],\n    [0.0, 0.0, 0.0],\n]")
    refused_by_validate_and_run(capsys, tmp_path, hexagon7, ("needs robots.count = 6, got 7",))


# --- 4. no silent coercion -----------------------------------------------------------------

COERCIONS = {
    "gain as a string": (EX1.replace("k1 = 15.0", 'k1 = "15"'),
                         ('controller.k1 = "15"', "not a string: remove the quotes")),
    "step as a string": (EX1.replace("dt = 0.01", 'dt = "0.01"'),
                         ('simulation.dt = "0.01"', "remove the quotes")),
    "mass as a boolean": (EX1.replace("m = 0.2", "m = true"),
                          ("robots.m = true", "not true/false")),
    "flag as a string": (EX1 + '\n[outputs]\nplots = "yes"\n',
                         ('outputs.plots = "yes"', "must be true or false")),
    "count as a boolean": (EX1.replace("count = 6", "count = true"),
                           ("robots.count = true", "must be a whole number")),
    "count as a float": (EX1.replace("count = 6", "count = 6.0"),
                         ("robots.count = 6.0", "without a decimal point")),
    "too many neighbours": (
        EX1.replace(HEXAGON, 'shape = "polygon"\ngraph = "knn"\nneighbors = 100'),
        ("formation.neighbors = 100", "use neighbors <= 5"),
    ),
    "coincident targets": (
        EX1.replace(HEXAGON, 'shape = "points"\npoints = ' + str([[0, 0]] * 6)),
        ("formation.points[0] and formation.points[1] are the same point",
         "give distinct points"),
    ),
}


@pytest.mark.parametrize("case", sorted(COERCIONS))
def test_no_silent_coercion(capsys, tmp_path, case):
    text, says = COERCIONS[case]
    refused_by_validate_and_run(capsys, tmp_path, text, says)


def test_integers_are_floats():
    d = copy.deepcopy(EX1_DATA)
    d["controller"]["k1"] = 15
    d["robots"]["m"] = 1
    s = scenario_from_dict(d)
    assert s.controller_config().k1 == 15.0 and isinstance(s.robots.m, float)


# --- 5. clear messages -------------------------------------------------------------------


def test_a_ragged_Q_names_the_row(capsys, tmp_path):
    text = EX1.replace('kind = "feedback_linearization"',
                       'kind = "adaptive_fuzzy_hinf"\nQ = [[1.0, 0.0], [0.0]]')
    line = refused_by_validate_and_run(
        capsys, tmp_path, text, ("controller.Q = [[1.0, 0.0], [0.0]]", "give a 4 x 4 table"))
    assert "sequence" not in line


def test_cross_field_errors_have_no_dict_dump(capsys, tmp_path):
    line = refused_by_validate_and_run(
        capsys, tmp_path, EX1.replace("count = 6", "count = 7"),
        ("robots.poses has 6 poses for robots.count = 7", "give one pose per robot"),
    )
    assert "{" not in line
    line = refused_by_validate_and_run(
        capsys, tmp_path, EX1 + "\n[[failures]]\nrobot = 9\n", ("failures[0].robot = 9",))
    assert "{" not in line


def test_a_whole_file_error_is_its_message():
    from pydantic import BaseModel, ValidationError, model_validator

    from phalanx.errors import pydantic_one_line

    class Whole(BaseModel):
        base: dict = {}

        @model_validator(mode="after")
        def _no(self):
            raise ValueError("give a [base] table")

    with pytest.raises(ValidationError) as e:
        Whole.model_validate({"base": {"a": 1}})
    assert pydantic_one_line(e.value, "s.toml") == "s.toml: give a [base] table"


def test_key_paths_are_written_as_in_the_file(capsys, tmp_path):
    line = refused_by_validate_and_run(
        capsys, tmp_path, EX1.replace("J = 1.0", "J = [1.0, 1.0, -1.0, 1.0, 1.0, 1.0]"),
        ("robots.J[2] = -1.0", "greater than 0"),
    )
    assert "constrained" not in line
    line = refused_by_validate_and_run(
        capsys, tmp_path, EX1.replace("m = 0.2", "m = [0.2, 0.2, 0.2, nan, 0.2, 0.2]"),
        ("robots.m[3] = nan", "finite number"),
    )
    assert "constrained" not in line
    refused_by_validate_and_run(
        capsys, tmp_path, EX1.replace("[0.6, -0.8, 0.3]", '[0.6, "x", 0.3]'),
        ('robots.poses[0][1] = "x"',),
    )


def test_links(capsys, tmp_path):
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.symlink_to(b)
    b.symlink_to(a)
    refused(capsys, "validate", a, says=("a.toml", "a loop of symbolic links"))
    c = tmp_path / "c.toml"
    c.symlink_to(tmp_path / "gone.toml")
    refused(capsys, "validate", c, says=("c.toml", "gone.toml, which does not exist"))
    refused(capsys, "run", a, "--out", tmp_path / "o", says="a loop of symbolic links")
    assert not (tmp_path / "o").exists()


# --- 14. no warning with --json: validation starts no JAX backend --------------------------

FUZZY_G = """
[controller.fuzzy_g]
sets = [
  {name = "a", variable = "theta", kind = "gaussian", params = [0.0, 1.0]},
  {name = "b", variable = "theta", kind = "gaussian", params = [3.0, 1.0]},
]
groups = [{variables = ["theta"], sets = [["a", "b"]]}]
"""


def test_a_custom_fuzzy_basis_is_validated_without_jax(tmp_path):
    f = scenario(tmp_path, (ROOT / "examples/paper/example2.toml").read_text() + FUZZY_G)
    code = (
        "import warnings, sys\n"
        "warnings.simplefilter('error')\n"
        "from phalanx.config.scenario import load_scenario\n"
        "from phalanx.sim._fast.xla import backend_started, configure_xla_cpu\n"
        f"s = load_scenario({str(f)!r})\n"
        "assert s.controller_config().fuzzy_g.n_rules == 2\n"
        "assert not backend_started(), 'validation started the backend'\n"
        "configure_xla_cpu()  # no 'several times slower' warning (an error here)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       check=False)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    r = subprocess.run([sys.executable, "-m", "phalanx.cli.app", "validate", str(f)],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    bad = scenario(tmp_path, f.read_text().replace("params = [3.0, 1.0]", "params = [3.0]"))
    r = subprocess.run([sys.executable, "-m", "phalanx.cli.app", "validate", str(bad)],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 2 and r.stderr.startswith("error: ")
    assert "controller.fuzzy_g.sets[1].params has 1 entries" in r.stderr


# --- fuzzing: mutations of a valid file -------------------------------------------------

VALUES = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.lists(st.floats(min_value=-10, max_value=10), max_size=7),
    st.lists(st.lists(st.integers(-3, 3), max_size=4), max_size=7),
    st.dictionaries(st.sampled_from(["a", "kind", "m"]), st.integers(0, 3), max_size=2),
    st.sampled_from([0, 1, 6, 1e-9, -1, 7, "hexagon", "knn", "points", "distances",
                     "adaptive_fuzzy_hinf", "sampled"]),
)


def _paths(d, prefix=()):
    for k, v in d.items():
        yield (*prefix, k)
        if isinstance(v, dict):
            yield from _paths(v, (*prefix, k))


TABLES = [(), ("robots",), ("formation",), ("controller",), ("simulation",), ("outputs",),
          ("sensing",), ("actuators",), ("controller", "model")]
KEYS = ["count", "m", "J", "L", "poses", "shape", "points", "distances", "graph", "neighbors",
        "global_targets", "kind", "k1", "Q", "dt", "duration", "record_every", "seed",
        "substeps", "loop", "plots", "snr_db", "wheels", "m_error", "robots", "failures",
        "bogus"]


def _table(d, path):
    for k in path:
        if not isinstance(d.get(k), dict):
            d[k] = {}
        d = d[k]
    return d


@st.composite
def mutated(draw):
    d = copy.deepcopy(EX1_DATA)
    d["simulation"]["duration"] = 1.0
    for _ in range(draw(st.integers(1, 3))):
        what = draw(st.sampled_from(["set", "set", "drop", "add", "kind"]))
        paths = list(_paths(d))
        if what == "set" and paths:
            path = draw(st.sampled_from(paths))
            _table(d, path[:-1])[path[-1]] = draw(VALUES)
        elif what == "drop" and paths:
            path = draw(st.sampled_from(paths))
            _table(d, path[:-1]).pop(path[-1], None)
        elif what == "add":
            _table(d, draw(st.sampled_from(TABLES)))[draw(st.sampled_from(KEYS))] = draw(VALUES)
        else:
            _table(d, ("controller",))["kind"] = draw(st.sampled_from(
                ["adaptive_fuzzy_hinf", "kinematic", "pd_gradient", "fuzzy_smc", "fl"]))
    return d


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") \
            if math.isinf(value) else repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f'"{k}" = {_toml(v)}' for k, v in value.items()) + "}"
    return str(value)


def dump(d: dict) -> str:
    """TOML text of a scenario dict (top-level keys, then tables, one level of nesting)."""
    flat = [f'"{k}" = {_toml(v)}' for k, v in d.items() if not isinstance(v, dict)]
    tables = []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append(f'["{k}"]')
            tables += [f'"{kk}" = {_toml(vv)}' for kk, vv in v.items()]
    return "\n".join(flat + tables) + "\n"


@settings(derandomize=True, max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@seed(14)
@given(mutated())
def test_fuzzed_scenarios_validate_or_are_refused_in_one_line(capsys, tmp_path, data):
    f = tmp_path / "fuzz.toml"
    f.write_text(dump(data))
    code, out, err = cli(capsys, "validate", f)
    assert "Traceback" not in out + err, err
    if code == 0:
        assert err == "" and out.startswith(f"{f}: ok ("), (out, err)
    else:
        lines = err.strip().splitlines()
        assert code == 2, (code, err)
        assert len(lines) == 1 and lines[0].startswith(f"error: {f}: "), err
