"""The command line: run writes its files; reproduce writes a summary; divergence exits 3."""

import json
import subprocess
import sys
from pathlib import Path

EX1 = Path("examples/paper/example1.toml").read_text()


def phalanx(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "phalanx.cli.app", *args], capture_output=True,
                          text=True, cwd=cwd)


def test_run_writes_result_metrics_and_figures(tmp_path):
    out = tmp_path / "ex1"
    r = phalanx("run", "examples/paper/example1.toml", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["final_potential"] < 1e-4 and not m["diverged"]
    for f in ("result.nc", "metrics.json", "trajectory.png", "potential.png"):
        assert (out / f).stat().st_size > 0, f
    assert json.loads((out / "metrics.json").read_text())["shape_error"] == m["shape_error"]
    import phalanx as ph

    res = ph.load_result(out / "result.nc")
    assert res.dataset.sizes["robot"] == 6 and res.dataset.sizes["time"] == 3001
    assert res.scenario["name"] == "example1"
    assert res.dataset.attrs["phalanx_version"] == ph.__version__


def test_reproduce_writes_summary(tmp_path):
    ex = tmp_path / "examples"
    ex.mkdir()
    (ex / "short.toml").write_text(EX1.replace("duration = 30.0", "duration = 2.0")
                                   .replace('name = "example1"', 'name = "short"'))
    out = tmp_path / "rep"
    r = phalanx("reproduce", "--examples", str(ex), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"short"}
    assert summary["short"]["final_potential"] < 1.0
    assert (out / "summary.md").read_text().startswith("| example")
    assert (out / "short" / "result.nc").exists()


def test_divergence_writes_files_and_exits_3(tmp_path):
    text = EX1.replace("dt = 0.01", "dt = 0.05").replace("duration = 30.0", "duration = 5.0")
    for a, b in (("[0.6, -0.8", "[2.0, -2.0"), ("[0.9, 0.4", "[1.8, 1.9"),
                 ("[-1.0, 1.0", "[-2.0, 2.0"), ("[0.1, 0.9", "[0.1, 1.9"),
                 ("[-0.7, -0.9", "[-1.9, -1.9")):
        text = text.replace(a, b)
    p = tmp_path / "div.toml"
    p.write_text(text)
    out = tmp_path / "div"
    r = phalanx("run", str(p), "--out", str(out), "--quiet")
    assert r.returncode == 3
    assert "diverged at t =" in r.stderr and "robot" in r.stderr and "Traceback" not in r.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["diverged"] and m["divergence"]["time_s"] > 0
    assert (out / "result.nc").exists()


def test_unwritable_output_folder(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = phalanx("run", "examples/paper/example1.toml", "--out", str(blocker / "sub"))
    assert r.returncode == 2 and "Traceback" not in r.stderr and "--out" in r.stderr
