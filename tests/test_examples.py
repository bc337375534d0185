"""Every scenario file shipped in examples/ validates, and builds with the robot count it
declares (the same checks as ``phalanx validate``, without running)."""

from pathlib import Path

import pytest

from phalanx.config.scenario import build, load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = sorted(p for d in ("paper", "formations", "robots")
                   for p in (ROOT / "examples" / d).glob("*.toml"))


def test_there_are_examples():
    assert len(SCENARIOS) >= 10


@pytest.mark.parametrize("path", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_example_validates_and_builds(path):
    s = load_scenario(path)
    b = build(s)
    assert b.plant0.shape == (s.robots.count, 5)
    assert b.cfg.n_steps * b.cfg.dt == pytest.approx(s.simulation.duration, rel=1e-9)
