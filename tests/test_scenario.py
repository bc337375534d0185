"""Scenario files: malformed input gets one clear line naming the key, the value and the fix."""

import subprocess
import sys
from pathlib import Path

import pytest

from phalanx.config.scenario import load_scenario
from phalanx.errors import ScenarioError

EX1 = Path("examples/paper/example1.toml").read_text()


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


CASES = {
    "unknown key": (EX1.replace("[robots]\n", "[robots]\ncolour = 'red'\n"),
                    "unknown key 'robots.colour'"),
    "negative mass": (EX1.replace("m = 0.2", "m = -0.2"), "robots.m"),
    "L zero": (EX1.replace("L = 0.1", "L = 0.0"), "robots.L"),
    "zero step": (EX1.replace("dt = 0.01", "dt = 0.0"), "simulation.dt"),
    "negative step": (EX1.replace("dt = 0.01", "dt = -0.01"), "simulation.dt"),
    "hexagon with 5 robots": (
        EX1.replace("count = 6", "count = 5").replace("    [-0.7, -0.9, 0.5],\n", ""),
        "hexagon' needs robots.count = 6",
    ),
    "nan in a pose": (EX1.replace("[0.6, -0.8, 0.3]", "[nan, -0.8, 0.3]"), "robots.poses"),
    "bad toml": (EX1.replace("count = 6", "count = = 6"), "not valid TOML"),
    "empty file": ("", "empty"),
    "non-symmetric distances": (
        EX1.replace('shape = "hexagon"          # unit hexagon, Table 1',
                    'shape = "distances"\ndistances = [[0,1,1,1,1,1],[1,0,1,1,1,1],[1,1,0,1,1,1],'
                    '[1,1,1,0,1,1],[1,1,1,1,0,1],[2,1,1,1,1,0]]'),
        "not symmetric",
    ),
    "wrong pose count": (EX1.replace("count = 6", "count = 7"), "poses for robots.count = 7"),
    "unknown controller": (EX1.replace('kind = "feedback_linearization"', 'kind = "magic"'),
                           "controller.kind"),
    "negative gain": (EX1.replace("k1 = 15.0", "k1 = -15.0"), "controller.k1"),
    "failure of missing robot": (EX1 + "\n[[failures]]\nrobot = 9\n", "robot = 9"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_malformed_scenarios_get_one_line(tmp_path, case):
    text, expected = CASES[case]
    with pytest.raises(ScenarioError) as err:
        load_scenario(write(tmp_path, text))
    msg = str(err.value)
    assert "\n" not in msg
    assert expected in msg, msg


def test_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match="no such file"):
        load_scenario(tmp_path / "nope.toml")


def test_example_file_is_valid():
    s = load_scenario("examples/paper/example1.toml")
    assert s.robots.count == 6
    assert s.robots.poses[2][:2] == (-1.0, 1.0)


@pytest.mark.parametrize("case", ["negative mass", "bad toml", "empty file"])
def test_cli_validate_exit_code_and_no_traceback(tmp_path, case):
    p = write(tmp_path, CASES[case][0])
    r = subprocess.run([sys.executable, "-m", "phalanx.cli.app", "validate", str(p)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_cli_missing_file_exit_code(tmp_path):
    r = subprocess.run([sys.executable, "-m", "phalanx.cli.app", "run", str(tmp_path / "x.toml"),
                        "--out", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "no such file" in r.stderr
