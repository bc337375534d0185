"""The tree passes ruff with the project's rule set ([tool.ruff] in pyproject.toml).

Ruff is in the ``test`` extra: where it is missing this test fails (it does not skip).
"""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("src", "tests", "bench", "examples")


def test_ruff_check_passes():
    cmd = [sys.executable, "-m", "ruff", "check", "--no-cache",
           "--config", str(ROOT / "pyproject.toml"), *FOLDERS]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    assert r.returncode == 0, (
        f"{' '.join(cmd[2:])} exited with {r.returncode}:\n{r.stdout}{r.stderr}")
