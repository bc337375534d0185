"""The CLI's persistent compilation cache and executable store: filled by a first run,
used by the next; and
the command line's own XLA:CPU options (the tests run with XLA's small-loop threshold,
tests/conftest.py) give this process's numbers."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLE2 = Path(__file__).resolve().parent.parent / "examples" / "paper" / "example2.toml"


def _short_example2(folder: Path) -> Path:
    """Example II (the adaptive controller, whose loop makes an SVD: a LAPACK call) for 3 s."""
    text = EXAMPLE2.read_text()
    assert "duration = 30.0" in text
    path = folder / "example2_3s.toml"
    path.write_text(text.replace("duration = 30.0", "duration = 3.0"))
    return path


def _run(scenario: Path, out: Path, env: dict) -> tuple[dict, str]:
    r = subprocess.run(
        [sys.executable, "-m", "phalanx.cli.app", "run", str(scenario), "-q", "--json",
         "-o", str(out)],
        capture_output=True, text=True, env=env, check=False,
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout), r.stderr


def test_second_run_uses_the_cache_and_gives_the_same_result(tmp_path):
    """A second run loads the stored executable. The program calls LAPACK (its nominal G
    fit's SVD): a loaded program once died there with SIGSEGV, as jaxlib's LAPACK is set up
    only when a program is lowered."""
    scenario = _short_example2(tmp_path)
    cache = tmp_path / "cache"
    env = dict(os.environ, PHALANX_COMPILE_CACHE="1", PHALANX_CACHE_DIR=str(cache),
               JAX_LOG_COMPILES="1")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.pop("XLA_FLAGS", None)  # the command line sets its own
    first, log1 = _run(scenario, tmp_path / "a", env)
    assert any(cache.glob("jit_simulate-*")), "the first run wrote no cache entry"
    assert len(list((cache / "executables").glob("*.exe"))) == 1, "no executable stored"
    assert "Finished tracing simulate" in log1
    second, log2 = _run(scenario, tmp_path / "b", env)
    # the simulation loop was neither traced nor compiled again: its executable was loaded
    assert "tracing simulate" not in log2 and "jit(simulate)" not in log2
    # without the executables, JAX's cache still spares the compilation
    for f in (cache / "executables").glob("*.exe"):
        f.unlink()
    third, log3 = _run(scenario, tmp_path / "c", env)
    assert "cache hit for 'jit_simulate'" in log3
    import phalanx

    here = phalanx.run(phalanx.load_scenario(scenario)).metrics
    for key in ("final_potential", "shape_error", "settling_time_s", "min_distance"):
        assert first[key] == second[key] == third[key], key
        assert first[key] == pytest.approx(here[key], rel=1e-9, abs=1e-15), key


def test_switched_off_and_users_own_cache_respected(tmp_path):
    from phalanx.cli import compile_cache
    from phalanx.cli.app import Settings

    assert Settings.from_env({"PHALANX_COMPILE_CACHE": "0"}).compile_cache is None
    assert compile_cache.enable(None) is None
    users = Settings.from_env({"PHALANX_COMPILE_CACHE": "1",
                               "JAX_COMPILATION_CACHE_DIR": str(tmp_path)})
    assert users.compile_cache is None  # the user's setting wins
    assert users.jax_variables == {"JAX_COMPILATION_CACHE_DIR"}
    own = Settings.from_env({"PHALANX_CACHE_DIR": str(tmp_path / "c")})
    assert own.compile_cache == tmp_path / "c"
    xdg = compile_cache.cache_dir({"XDG_CACHE_HOME": str(tmp_path / "x")})
    assert xdg == tmp_path / "x" / "phalanx" / "jax"
