"""The tutorial (docs/tutorial.md) runs as written: its python blocks, in order, in one
namespace, in a fresh folder. Blocks marked ``python notest`` are for notebooks only."""

import os
import re
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

TUTORIAL = Path(__file__).resolve().parents[1] / "docs" / "tutorial.md"


def tutorial_blocks() -> list[str]:
    text = TUTORIAL.read_text()
    return [m.group(2) for m in re.finditer(r"```python( notest)?\n(.*?)```", text, re.DOTALL)
            if not m.group(1)]


def test_tutorial_runs(tmp_path, capsys):
    blocks = tutorial_blocks()
    assert len(blocks) >= 8
    namespace: dict = {"__name__": "tutorial"}
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for i, code in enumerate(blocks):
            exec(compile(code, f"{TUTORIAL.name} block {i + 1}", "exec"), namespace)  # noqa: S102 - the point
    finally:
        os.chdir(cwd)
    out = capsys.readouterr().out
    assert "example1 6 robots" in out and "20 frames" in out
    for name in ("trajectory.svg", "trajectory.png", "controller.png", "pentagon.gif",
                 "example1.mp4", "result.nc", "report.html"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert namespace["info"].n_frames == 20
    assert namespace["compare_with_paper"](namespace["result"])["figure"] == "Fig. 3"
    assert namespace["seen"] and abs(namespace["seen"][-1] - 3.0) < 1e-9
