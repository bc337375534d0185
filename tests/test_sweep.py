"""Sweeps: validation before running, planning, a real two-worker LocalCluster (with a worker
killed mid-task), the metrics table, the report, and SIGKILL of the sweep process + --resume."""

import copy
import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402
import xarray as xr  # noqa: E402

import phalanx  # noqa: E402
from phalanx.cli.commands.sweep import HOOK_KILL, HOOK_PAUSE, HookError, hooks_from_env  # noqa: E402
from phalanx.config.scenario import scenario_from_dict  # noqa: E402
from phalanx.studies.sweep import (  # noqa: E402
    SweepError,
    SweepHooks,
    completed_runs,
    load_sweep,
    make_tasks,
    plan_sweep,
    run_sweep,
)

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "examples" / "studies" / "tiny.toml"

BASE = {
    "name": "small",
    "robots": {"count": 4, "m": 0.2, "J": 1.0, "L": 0.1, "random": {"seed": 0}},
    "formation": {"shape": "polygon"},
    "controller": {"kind": "feedback_linearization"},
    "simulation": {"dt": 0.01, "duration": 1.0},
}


def sweep_dict(**changes):
    d = {
        "name": "t",
        "base": copy.deepcopy(BASE),
        "seeds": 2,
        "axes": [
            {"field": "sensing.snr_db", "values": ["none", 20]},
            {"field": "failed_robot", "values": ["none", 2]},
        ],
    }
    d.update(changes)
    return d


@pytest.fixture(scope="session")
def compile_cache(tmp_path_factory):
    """One JAX compilation cache for every sweep of the session: the first compiles."""
    return str(tmp_path_factory.mktemp("jax_cache"))


# --- validation: one line, before anything runs ---------------------------------------


@pytest.mark.parametrize(
    "change, expected",
    [
        ({"axes": [{"field": "sensing.snr_dbb", "values": [10]}]}, "did you mean 'snr_db'"),
        ({"axes": [{"field": "controler.k1", "values": [1.0]}]}, "did you mean 'controller'"),
        ({"axes": [{"field": "controller.k3", "values": [1.0]}]}, "controller' has no field 'k3'"),
        ({"axes": [{"field": "sensing.snr_db", "values": [-50]}]}, "axis 'sensing.snr_db' = -50"),
        ({"axes": [{"field": "failed_robot", "values": [9]}]}, "axis 'failed_robot' = 9"),
        ({"axes": [{"field": "failed_robot", "values": ["two"]}]}, "use 'none' or a robot number"),
        ({"axes": [{"field": "controller.k1", "values": [0.0]}]}, "controller.k1"),
        ({"axes": [{"field": "simulation.seed", "values": [1, 2]}]}, "set by the seeds"),
        ({"axes": [{"field": "sensing.snr_db"}]}, "needs exactly one of values"),
        ({"axess": []}, "unknown key 'axess'"),
        ({"seeds": 0}, "seeds"),
        (
            {"mode": "zip", "axes": [{"field": "controller.k1", "values": [1.0, 2.0]},
                                     {"field": "controller.k2", "values": [1.0]}]},
            "equal length",
        ),
        ({"base": "no_such_file.toml"}, "no such file"),
    ],
)
def test_bad_sweeps_fail_with_one_line(change, expected):
    with pytest.raises(SweepError) as e:
        plan_sweep(sweep_dict(**change), source="s.toml")
    msg = str(e.value)
    assert expected in msg and "\n" not in msg


def test_cli_reports_a_bad_axis_in_one_line(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(TINY.read_text().replace('field = "sensing.snr_db"', 'field = "sensing.snr"'))
    r = subprocess.run([sys.executable, "-m", "phalanx.cli.app", "sweep", str(f),
                        "--out", str(tmp_path / "o")],
                       check=False, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "sensing.snr" in lines[0] and "snr_db" in lines[0]
    assert not (tmp_path / "o").exists()  # nothing ran, nothing written


# --- planning ----------------------------------------------------------------------------


def test_plan_size_ids_and_groups():
    p = plan_sweep(sweep_dict(), source="s")
    assert p.size == 2 * 2 * 2
    ids = [r.run_id for r in p.runs]
    assert len(set(ids)) == p.size
    assert ids == [r.run_id for r in plan_sweep(sweep_dict(), source="s").runs]  # deterministic
    r = next(r for r in p.runs
             if r.coords == {"sensing.snr_db": "20", "failed_robot": "2"} and r.seed == 1)
    assert r.scenario["sensing"]["snr_db"] == 20
    assert r.scenario["failures"] == [{"robot": 2, "time": 0.0}]
    assert r.scenario["simulation"]["seed"] == 1 and r.scenario["robots"]["random"]["seed"] == 1
    none = next(r for r in p.runs if r.coords["sensing.snr_db"] == "none")
    assert "snr_db" not in none.scenario.get("sensing", {})
    assert len(p.groups) == 1
    # the robot count changes the shape: two groups, each cut into even tasks
    p2 = plan_sweep(sweep_dict(axes=[{"field": "robots.count", "values": [3, 4]}], seeds=5),
                    source="s")
    assert len(p2.groups) == 2
    tasks = make_tasks(p2, batch_size=4)
    assert [len(t["runs"]) for t in tasks] == [3, 2, 3, 2] and {t["pad_to"] for t in tasks} == {3}
    done = {p2.runs[0].run_id, p2.runs[1].run_id}
    assert sum(len(t["runs"]) for t in make_tasks(p2, 4, done)) == p2.size - 2


def test_auto_batch_size_fills_lanes():
    """Tasks hold a multiple of the lanes width (8) between 8 and 32 runs, about eight per
    worker, within the memory bound."""
    from phalanx.sim.batch import LANE_WIDTH
    from phalanx.studies.sweep.plan import BATCH_MEMORY_BYTES, auto_batch_size

    assert LANE_WIDTH == 8
    assert auto_batch_size(420, 2) == 32  # 27 runs per task rounded up to 32
    assert auto_batch_size(42, 2) == 8
    assert auto_batch_size(10, 1) == 8
    assert auto_batch_size(200, 2) == 16  # 13 -> 16
    assert auto_batch_size(10**6, 4) == 32
    assert auto_batch_size(420, 2, BATCH_MEMORY_BYTES // 5) == 5  # memory bound first
    assert auto_batch_size(420, 2, BATCH_MEMORY_BYTES // 19) == 16  # in whole lane widths


def test_axis_forms_and_multi_field_axis():
    p = plan_sweep(sweep_dict(seeds=[7], axes=[
        {"field": "controller.k1", "linspace": [10.0, 20.0, 3]},
        {"field": ["controller.model.m_error", "controller.model.J_error"],
         "values": [0.5, [0.5, -0.5]], "name": "model_error"},
    ]), source="s")
    assert p.axis_values["controller.k1"] == [10.0, 15.0, 20.0]
    assert p.size == 6 and {r.seed for r in p.runs} == {7}
    last = p.runs[-1].scenario["controller"]["model"]
    assert last == {"m_error": 0.5, "J_error": -0.5}
    p3 = plan_sweep(sweep_dict(seeds=1, axes=[{"field": "robots.m", "range": [0.1, 0.4, 0.1]}]),
                    source="s")
    assert p3.axis_values["robots.m"] == [0.1, 0.2, 0.3]


def test_base_file_is_relative_to_the_sweep_file_and_overrides_apply(tmp_path):
    from phalanx.studies.sweep import load_sweep_file

    (tmp_path / "scenarios").mkdir()
    (tmp_path / "sweeps").mkdir()
    ex1 = (ROOT / "examples/paper/example1.toml").read_text()
    (tmp_path / "scenarios" / "ex1.toml").write_text(ex1)
    f = tmp_path / "sweeps" / "s.toml"
    f.write_text('base = "../scenarios/ex1.toml"\nseeds = 1\n'
                 '[overrides.simulation]\nduration = 1.0\n')
    p = load_sweep_file(f)
    assert p.size == 1
    assert p.runs[0].scenario["simulation"]["duration"] == 1.0
    assert p.runs[0].scenario["robots"]["count"] == 6
    f.write_text('base = "../scenarios/ex1.toml"\n[overrides.simulation]\ndt = -1.0\n')
    with pytest.raises(SweepError, match="base with overrides: simulation.dt"):
        load_sweep_file(f)


def test_progress_rate_is_the_workers_throughput():
    import io

    from phalanx.studies.sweep import Progress

    out = io.StringIO()
    p = Progress(100, 20, quiet=False, stream=out, workers=2)
    p.t0 -= 20.0  # 20 s since this start, compilation included
    p.update(10, busy_s=5.0)  # a task of 10 runs that computed for 5 s (after compiling)
    p.update(10, issues=1, busy_s=5.0)
    assert p.rate() == pytest.approx(4.0)  # two workers at 2 runs/s each
    lines = out.getvalue().splitlines()
    assert lines[-1].startswith("sweep: 40/100 runs (40 %), 4.00 runs/s")
    # the ETA at the rate since the start (20 new runs in 20 s): 60 runs left
    assert "1.00 runs/s since the start" in lines[-1] and "ETA 1 min 00 s" in lines[-1]
    assert "1 diverged or failed" in lines[-1]
    quiet = io.StringIO()
    Progress(10, 0, quiet=True, stream=quiet).update(5)
    assert quiet.getvalue() == ""


# --- test hooks: read by the command line, passed to the library as arguments -------------


def test_hooks_come_from_the_command_lines_environment():
    assert hooks_from_env({}) == SweepHooks()
    assert hooks_from_env({HOOK_PAUSE: "", HOOK_KILL: ""}) == SweepHooks()
    hooks = hooks_from_env({HOOK_PAUSE: "3", HOOK_KILL: "/tmp/marker"})
    assert hooks == SweepHooks(pause_after_parts=3, kill_worker_once="/tmp/marker")
    assert hooks.for_tasks() == {"kill_worker_once": "/tmp/marker"}  # plain data for workers
    with pytest.raises(HookError) as e:
        hooks_from_env({HOOK_PAUSE: "two"})
    assert HOOK_PAUSE in str(e.value) and "\n" not in str(e.value)


def test_sweep_library_reads_no_environment():
    src = ROOT / "src" / "phalanx"
    files = [*(src / "studies" / "sweep").glob("*.py"), src / "config" / "sweep.py",
             src / "config" / "compare.py", src / "studies" / "compare.py"]
    for f in files:
        text = f.read_text()
        assert "os.environ" not in text and "getenv" not in text, f


# --- a real local cluster: results, trajectories, report, a worker killed mid-task -------


@pytest.fixture(scope="module")
def swept(tmp_path_factory, compile_cache):
    out = tmp_path_factory.mktemp("sweep") / "out"
    marker = tmp_path_factory.mktemp("hook") / "killed"
    d = sweep_dict(batch_size=2, outputs={"trajectories": True, "trajectory_points": 11})
    d["axes"][0]["values"] = [20, 40]  # a numeric axis (plotted against)
    plan = plan_sweep(d, source="inline")
    from distributed import LocalCluster

    # a cluster of our own, reached through its address as --scheduler does (the CLI's
    # default LocalCluster is exercised by the SIGKILL test)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        outcome = run_sweep(plan, out, scheduler=cluster.scheduler_address, quiet=True,
                            cache_dir=compile_cache,
                            hooks=SweepHooks(kill_worker_once=str(marker)))
    return plan, out, outcome, marker, d


def test_sweep_writes_every_run_once_despite_a_killed_worker(swept):
    plan, out, outcome, marker, _ = swept
    assert marker.exists()  # a worker did kill itself mid-task; its task was retried
    assert not outcome.failed_tasks
    df = load_sweep(out)
    assert len(df) == plan.size and df["run_id"].is_unique
    assert set(df["run_id"]) == {r.run_id for r in plan.runs}
    assert (df["status"] == "ok").all()
    for col in ("sensing.snr_db", "failed_robot", "seed", "shape_error", "final_potential",
                "settling_time_s", "status", "wall_time_s", "batch_id", "compile_s", "worker"):
        assert col in df.columns
    assert df["wall_time_s"].gt(0).all()
    assert len(pd.read_parquet(out / "metrics")) == plan.size  # plain pandas reads the table too
    man = json.loads((out / "sweep.json").read_text())
    assert man["n_runs"] == plan.size and man["complete"]


def test_sweep_rows_match_single_runs(swept):
    plan, out, _, _, _ = swept
    df = load_sweep(out).set_index("run_id")
    for spec in plan.runs[-2:]:  # SNR 40 dB, robot 2 failed, seeds 0 and 1
        single = phalanx.run(scenario_from_dict(spec.scenario)).metrics
        row = df.loc[spec.run_id]
        assert row["final_potential"] == pytest.approx(single["final_potential"], rel=1e-9)
        assert row["shape_error"] == pytest.approx(single["shape_error"], rel=1e-9)


def test_sweep_loads_as_xarray_and_trajectories(swept):
    plan, out, _, _, _ = swept
    ds = load_sweep(out, kind="xarray")
    assert dict(ds.sizes) == {"sensing.snr_db": 2, "failed_robot": 2, "seed": 2}
    assert np.isfinite(ds["shape_error"].values).all()
    files = sorted((out / "trajectories").glob("batch-*.nc"))
    assert len(files) == 4
    runs = []
    for f in files:
        with xr.open_dataset(f, engine="h5netcdf") as t:
            assert t["x"].shape[1:] == (11, 4)
            runs += list(t["run"].values)
    assert sorted(runs) == sorted(r.run_id for r in plan.runs)


def test_sweep_report(swept, tmp_path):
    _, out, outcome, _, _ = swept
    names = {p.name for p in outcome.report}
    assert {"summary.csv", "summary.md", "success_by_failed_robot.png",
            "shape_error_vs_sensing.snr_db.png",
            "success_sensing.snr_db_x_failed_robot.png"} <= names
    table = pd.read_csv(out / "report" / "summary.csv")
    assert len(table) == 4 and table["runs"].sum() == 8
    r = subprocess.run([sys.executable, "-m", "phalanx.cli.app", "sweep-report", str(out),
                        "--quiet"], check=False, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-m", "phalanx.cli.app", "sweep-report", str(tmp_path)],
                       check=False, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not a sweep output folder" in r.stderr


def test_rerun_needs_resume_and_resume_of_a_finished_sweep_does_nothing(swept):
    plan, out, _, _, d = swept
    with pytest.raises(SweepError, match="--resume"):
        run_sweep(plan, out, quiet=True)
    again = run_sweep(plan, out, resume=True, quiet=True, report=False)
    assert again.n_new == 0 and again.n_before == plan.size
    changed = copy.deepcopy(d)
    changed["base"]["simulation"]["duration"] = 2.0
    with pytest.raises(SweepError, match="8 of its 8 runs .8 of them done. have other settings "
                       "in inline .first: .*simulation.duration = 1.0 there, 2.0 now"):
        run_sweep(plan_sweep(changed, source="inline"), out, resume=True, quiet=True)
    assert len(load_sweep(out)) == plan.size


# --- SIGKILL of the sweep process half-way, then --resume ----------------------------------


def test_sigkill_half_way_then_resume(tmp_path, compile_cache):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "phalanx.cli.app", "sweep", str(TINY), "--out", str(out),
           "--compile-cache", compile_cache]
    env = dict(os.environ, **{HOOK_PAUSE: "2"})
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 400
        seen = []
        for line in proc.stderr:
            seen.append(line)
            if "phalanx-test-hook: paused" in line:
                break
            assert time.monotonic() < deadline, "".join(seen)
        else:
            pytest.fail("the sweep ended before the pause hook: " + "".join(seen))
        os.kill(proc.pid, signal.SIGKILL)  # the sweep process, half-way
        proc.wait(timeout=30)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # whatever it left behind (its cluster)
        except ProcessLookupError:
            pass
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    done = completed_runs(out)
    assert 4 <= len(done) < 12
    # what a kill during a write would leave: a hidden temporary file
    (out / "metrics" / ".part-deadbeef.parquet.1.tmp").write_bytes(b"PAR1 half a file")

    r = subprocess.run(cmd + ["--resume", "--quiet"], check=False, capture_output=True, text=True,
                       timeout=400)
    assert r.returncode == 0, r.stderr
    assert "sweep:" not in r.stderr and not r.stdout  # --quiet
    df = load_sweep(out)
    plan = plan_sweep(tomllib.loads(TINY.read_text()), source=str(TINY), root=TINY.parent)
    assert len(df) == plan.size == 12
    assert df["run_id"].is_unique and set(df["run_id"]) == {r.run_id for r in plan.runs}
    assert not list(out.rglob("*.tmp"))
    for f in out.rglob("*"):  # every file readable
        if f.suffix == ".parquet":
            pd.read_parquet(f)
        elif f.suffix == ".json":
            json.loads(f.read_text())
        elif f.suffix == ".png":
            assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        elif f.suffix in (".csv", ".md", ".toml"):
            assert f.read_text()
