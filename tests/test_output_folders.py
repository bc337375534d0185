"""Output folders under bad input and faults: names stay inside --out, an earlier run is
replaced only with --overwrite (and whole: no stale files), SIGINT leaves the folder as it
was, and the divergence advice, followed once, gives a run that does not diverge."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from importlib.resources import files

import jax
import numpy as np
import pytest
from conftest import cli

import phalanx
from phalanx.analysis.metrics import MIN_ADVISED_STEP, divergence_advice
from phalanx.cli import app as cli_app
from phalanx.io.outputs import MANIFEST, safe_name

jax.config.update("jax_enable_x64", True)

EXAMPLE1 = (files("phalanx") / "paper_examples" / "example1.toml").read_text()
NO_PLOTS = "\n[outputs]\nplots = false\nreport = false\n"


def scenario_file(tmp_path, name="short", *, plots=False, duration=0.5, stem="short"):
    text = EXAMPLE1.replace("duration = 30.0", f"duration = {duration}")
    text = text.replace('name = "example1"', f"name = {json.dumps(name)}")
    p = tmp_path / f"{stem}.toml"
    p.write_text(text + ("" if plots else NO_PLOTS))
    return p



def leftovers(parent):
    """Folders a run left aside (``.NAME.phalanx-tmp-*``, ``.NAME.phalanx-old-*``)."""
    return sorted(p.name for p in parent.iterdir() if ".phalanx-" in p.name)


def test_safe_names():
    assert safe_name("../repro_escape") == "repro_escape"
    assert safe_name("/etc/passwd") == "etc_passwd"
    assert safe_name("..") == "run" and safe_name("") == "run"
    assert safe_name("a b\\c") == "a_b_c"
    assert safe_name("ex", taken={"EX", "ex-2"}) == "ex-3"


def test_reproduce_keeps_every_name_inside_out(tmp_path, capsys):
    """Case 11: a scenario named ../repro_escape writes inside OUT."""
    ex = tmp_path / "examples"
    ex.mkdir()
    scenario_file(ex, "../repro_escape", stem="escape")
    scenario_file(ex, "repro_escape", stem="twin")  # the same folder name: made unique
    work = tmp_path / "work"
    work.mkdir()
    out = work / "rep"
    code, _, err = cli(capsys, "reproduce", "--examples", ex, "--out", out, "--quiet",
                       "--no-adaptation")
    assert code == 0, err
    assert sorted(p.name for p in work.iterdir()) == ["rep"]  # nothing beside OUT
    assert sorted(p.name for p in tmp_path.iterdir()) == ["examples", "work"]
    assert (out / "repro_escape" / "result.nc").exists()
    assert (out / "repro_escape-2" / "result.nc").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"../repro_escape", "repro_escape"}
    manifest = json.loads((out / MANIFEST).read_text())
    assert "repro_escape/result.nc" in manifest["files"]


def test_an_earlier_run_is_replaced_only_with_overwrite(tmp_path, capsys):
    """Case 12: a rerun into a folder holding a run is refused; --overwrite replaces the whole
    folder (no report.html or PNGs of the earlier run beside the new result.nc)."""
    out = tmp_path / "o"
    out.mkdir()  # an empty folder is fine
    code, _, err = cli(capsys, "run", scenario_file(tmp_path, plots=True), "--out", out,
                       "--quiet")
    assert code == 0, err
    assert (out / "report.html").exists() and (out / "trajectory.png").exists()
    before = (out / "metrics.json").read_bytes()
    code, _, err = cli(capsys, "run", scenario_file(tmp_path), "--out", out, "--quiet")
    assert code == 2 and "--overwrite" in err and err.count("\n") == 1, err
    assert (out / "metrics.json").read_bytes() == before  # untouched
    code, _, err = cli(capsys, "run", scenario_file(tmp_path), "--out", out, "--quiet",
                       "--overwrite")
    assert code == 0, err
    names = sorted(p.name for p in out.iterdir())
    assert names == ["manifest.json", "metrics.json", "result.nc"], names
    assert json.loads((out / MANIFEST).read_text())["files"] == ["metrics.json", "result.nc"]
    assert leftovers(tmp_path) == []
    # files no run wrote: refused, also with --overwrite, and left alone
    (out / "notes.txt").write_text("mine")
    code, _, err = cli(capsys, "run", scenario_file(tmp_path), "--out", out, "--overwrite")
    assert code == 2 and "notes.txt" in err and err.startswith("error: --out"), err
    assert (out / "notes.txt").read_text() == "mine" and (out / "result.nc").exists()
    user = tmp_path / "user"
    user.mkdir()
    (user / "thesis.tex").write_text("x")
    code, _, err = cli(capsys, "run", scenario_file(tmp_path), "--out", user)
    assert code == 2 and "thesis.tex" in err, err
    code, _, err = cli(capsys, "run", scenario_file(tmp_path), "--out", ".")
    assert code == 2 and "current folder" in err, err


def test_interrupted_run_leaves_no_folder(tmp_path, capsys, monkeypatch):
    """Case 13 without an earlier run: exit 130, "interrupted", no folder, nothing aside."""

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli_app, "run_to_folder", interrupted)
    out = tmp_path / "o"
    code, _, err = cli(capsys, "run", scenario_file(tmp_path), "--out", out, "--quiet")
    assert code == 130 and err.strip() == "interrupted", err
    assert not out.exists() and leftovers(tmp_path) == []


def test_sigint_before_the_move_keeps_the_earlier_run(tmp_path, capsys):
    """Case 13: SIGINT when the new run is written aside, before it is moved into place:
    exit 130, one line "interrupted", the earlier run as it was, nothing left aside."""
    out = tmp_path / "o"
    code, _, err = cli(capsys, "run", scenario_file(tmp_path), "--out", out, "--quiet")
    assert code == 0, err
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    flag = tmp_path / "written-aside"
    env = dict(os.environ, PHALANX_TEST_PAUSE_BEFORE_MOVE=str(flag), PHALANX_RENDER_WORKER="0")
    longer = scenario_file(tmp_path, duration=1.0, stem="longer")
    proc = subprocess.Popen(
        # a shell's background job ignores SIGINT and Python keeps it ignored: the child
        # takes Python's KeyboardInterrupt handler, as under a terminal
        [sys.executable, "-c", "import signal; signal.signal(signal.SIGINT, "
         "signal.default_int_handler); from phalanx.cli.app import main; main()",
         "run", str(longer), "--out", str(out), "--quiet", "--overwrite"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    try:
        t0 = time.monotonic()
        while not flag.exists() and proc.poll() is None and time.monotonic() - t0 < 60:
            time.sleep(0.05)
        assert flag.exists(), proc.communicate()[1]
        aside = leftovers(tmp_path)
        assert len(aside) == 1 and (tmp_path / aside[0] / "result.nc").exists(), aside
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)  # a loaded machine tears JAX down slowly
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and err.strip() == "interrupted", (proc.returncode, err)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert leftovers(tmp_path) == []


def dense_random(n, dt, duration=0.2, substeps=1):
    return phalanx.scenario_from_dict({
        "name": "dense",
        "robots": {"count": n, "m": 0.2, "J": 1.0, "L": 0.1, "random": {"seed": 1}},
        "formation": {"shape": "polygon", "radius": 1.0},
        "controller": {"kind": "feedback_linearization", "k1": 15.0, "k2": 4.0},
        "simulation": {"dt": dt, "duration": duration, "substeps": substeps},
        "outputs": {"plots": False, "report": False},
    })


def test_divergence_advice_followed_once_works():
    """Case 15 (40 robots, dense potential, random start): the advice is computed from the
    closed loop's stiffness, and the run that follows it does not diverge."""
    m = phalanx.run(dense_random(40, 0.01)).metrics
    assert m["diverged"], m
    advice = m["divergence"]["advice"]
    found = re.search(r"or dt = ([0-9.e-]+) s", advice)
    assert found and "substeps = " in advice, advice
    dt = float(found.group(1))
    assert dt < 0.01
    again = phalanx.run(dense_random(40, dt)).metrics
    assert not again["diverged"], again.get("divergence")
    assert np.isfinite(again["final_potential"])


def test_divergence_advice_says_when_it_cannot_help():
    too_stiff = divergence_advice("state out of bound", "continuous", 0.01, 1, rate=1e6)
    assert "too stiff" in too_stiff and 'graph = "knn"' in too_stiff and "gains" in too_stiff
    assert f"{MIN_ADVISED_STEP:g}" in too_stiff
    within = divergence_advice("state out of bound", "continuous", 0.01, 1, rate=10.0)
    assert "not the step's" in within
    sampled = divergence_advice("state out of bound", "sampled", 0.01, 1, rate=500.0)
    assert "dt = 0.002 s" in sampled
    # the advised step is within RK4's limit with a margin of 2
    adv = divergence_advice("state out of bound", "continuous", 0.01, 1, rate=1200.0)
    h = float(re.search(r"a step of ([0-9.e-]+) s\)", adv).group(1))
    assert h * 1200.0 <= 0.5 * 2.785 + 1e-12


def test_potential_stiffness_is_the_hessians_radius():
    from phalanx.analysis.metrics import potential_stiffness
    from phalanx.config.scenario import build

    n = 8
    f = build(dense_random(n, 0.01)).system.formation
    z = np.random.default_rng(3).uniform(-1, 1, (n, 2))
    eps, cols = 1e-6, []
    for k in range(2 * n):  # the Hessian by central differences of the gradient
        dz = np.zeros(2 * n)
        dz[k] = eps
        up = np.asarray(f.gradient(z + dz.reshape(n, 2))).ravel()
        down = np.asarray(f.gradient(z - dz.reshape(n, 2))).ravel()
        cols.append((up - down) / (2 * eps))
    h = np.array(cols)
    exact = np.max(np.abs(np.linalg.eigvalsh(0.5 * (h + h.T))))
    assert potential_stiffness(f, z) == pytest.approx(exact, rel=5e-3)


def test_listed_files_are_phalanxs_and_a_users_manifest_is_left_alone(tmp_path):
    from phalanx.io.outputs import MANIFEST, list_files, unlisted_files

    (tmp_path / "a.png").write_text("mine")
    assert unlisted_files(tmp_path, ["a.png", "b.png"]) == ["a.png"]  # b.png: absent
    list_files(tmp_path, ["b.png", "sub/c.png"], "plot")
    assert unlisted_files(tmp_path, ["a.png", "b.png", "sub/c.png"]) == ["a.png"]
    list_files(tmp_path, ["a.png"], "plot")  # now written by phalanx
    assert unlisted_files(tmp_path, ["a.png"]) == []
    own = tmp_path / "own"
    own.mkdir()
    (own / MANIFEST).write_text('{"files": ["x.png"]}')  # a user's file of that name
    (own / "x.png").write_text("mine")
    assert unlisted_files(own, ["x.png"]) == ["x.png"]  # it vouches for nothing
    list_files(own, ["y.png"], "plot")
    assert (own / MANIFEST).read_text() == '{"files": ["x.png"]}'


def test_a_comparison_written_before_manifests_is_replaced_without_asking(tmp_path):
    from phalanx.io.outputs import MANIFEST, foreign_files, list_files, unlisted_files

    for name in ("comparison.md", "comparison.json", "comparison.csv", "shape_error.png"):
        (tmp_path / name).write_text("an earlier comparison")
    assert unlisted_files(tmp_path, ["comparison.md", "shape_error.png"]) == []
    list_files(tmp_path, ["comparison.md"], "compare")  # its manifest keeps the earlier files
    assert foreign_files(tmp_path) == []
    assert "shape_error.png" in (tmp_path / MANIFEST).read_text()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "comparison.md").write_text("mine")  # one file is not the mark
    assert unlisted_files(tmp_path / "other", ["comparison.md"]) == ["comparison.md"]
