"""Every scenario shipped in examples/ does what its description says, run as shipped.

Each file's claim is written here beside it: the formation settles (shape error below the
settling threshold at the end, a settling time), robots with wheels stay within their
wheel-speed limit, and the safety examples have no contact and a feasible filter. The
examples of examples/tasks/ are run by the tests of their own features
(tests/test_families.py, tests/test_tasks.py); this file checks that each has such a test.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from phalanx.config.scenario import build, load_scenario
from phalanx.runner import metrics_of, simulate_built

ROOT = Path(__file__).resolve().parents[1]

SETTLES = {"settles": True}
WHEELS = {"settles": True, "wheel_speed_within_limit": True}
SAFE = {"settles": True, "no_contact": True}
CLAIMS = {
    "paper/example1.toml": SETTLES,
    "paper/example2.toml": SETTLES,
    # Example III: 20 dB noise and a stationary robot: the hexagon holds to a few cm
    "paper/example3.toml": {"shape_error_below": 0.05},
    "formations/line.toml": SETTLES,
    "formations/octagon.toml": SETTLES,
    "formations/pentagon.toml": SETTLES,
    "robots/epuck.toml": WHEELS,
    "robots/gritsbot.toml": WHEELS,
    "robots/turtlebot3_burger.toml": WHEELS,
    "robots/turtlebot3_waffle_pi.toml": WHEELS,
    "safety/crossing_cbf.toml": SAFE,
    "safety/gritsbot_arena.toml": {**SAFE, "wheel_speed_within_limit": True},
    "safety/knot.toml": {**SAFE, "wheel_speed_within_limit": True},
    "safety/turtlebot3_cbf.toml": {**SAFE, "wheel_speed_within_limit": True},
}


def test_every_scenario_example_has_a_claim():
    files = {str(p.relative_to(ROOT / "examples")) for d in ("paper", "formations", "robots",
                                                            "safety")
             for p in (ROOT / "examples" / d).glob("*.toml")}
    assert files == set(CLAIMS)


def test_every_task_example_is_run_by_a_test():
    tests = "".join(p.read_text() for p in (ROOT / "tests").glob("test_*.py"))
    for p in sorted((ROOT / "examples" / "tasks").glob("*.toml")):
        assert p.name in tests or f'"{p.stem}"' in tests, f"examples/tasks/{p.name}: no test"


@pytest.mark.parametrize("name", sorted(CLAIMS))
def test_example_does_what_it_says(name):
    b = build(load_scenario(ROOT / "examples" / name))
    traj, _ = simulate_built(b)
    m = metrics_of(b, traj, extra=False)
    claim = CLAIMS[name]
    assert not m["diverged"], m.get("divergence")
    if claim.get("settles"):
        assert m["settling_time_s"] is not None, m["shape_error"]
        assert m["shape_error"] < m["settling_threshold_m"]
    if "shape_error_below" in claim:
        assert m["shape_error"] < claim["shape_error_below"]
    if claim.get("wheel_speed_within_limit"):
        assert m["peak_wheel_speed_ratio"] is not None
        assert m["peak_wheel_speed_ratio"] <= 1.0 + 1e-6
    if claim.get("no_contact"):
        assert m["collisions"] == 0 and m["min_clearance"] > 0
        assert m["safety_infeasible_steps"] == 0
