"""Sweeps under bad input and faults: every problem one ``error:`` line with exit code 2,
no traceback, no hang, and nothing already computed lost.

Issue 14, cases 6-10: a logspace that overflows, a sweep too large to expand, a
``--scheduler`` that is no dask scheduler, two sweeps into one folder, and ``--resume``
of an edited sweep file; then a fuzz test of generated sweep files (``--dry-run``).
Nothing here runs a simulation: half-done output folders are written through the store's
own functions, and the servers are throwaway ones on 127.0.0.1 in threads.
"""

import contextlib
import http.server
import io
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from phalanx.config.sweep import MAX_RUNS, Axis
from phalanx.studies.sweep import SweepError, load_sweep, load_sweep_file, make_tasks
from phalanx.studies.sweep.engine import probe_scheduler
from phalanx.studies.sweep.store import (
    LOCK_NAME,
    lock_holder_alive,
    lock_output,
    part_files,
    prepare_output,
    write_manifest,
    write_part,
    write_plan,
)

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "examples" / "studies" / "tiny.toml"
# tiny.toml, shorter: 2 SNR x 2 failed robot x 2 seeds = 8 runs of 0.2 s
MINI = (TINY.read_text().replace("duration = 1.0", "duration = 0.2")
        .replace("seeds = 3", "seeds = 2")
        .replace('values = ["none", 2]', 'values = ["none", 2]\nfailure_time = 0.05'))


def cli(*args, cwd=None, timeout=60):
    """``phalanx ARGS`` in a fresh interpreter; returns the completed process and seconds."""
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "phalanx.cli.app", *map(str, args)],
                       check=False, capture_output=True, text=True, cwd=cwd, timeout=timeout)
    return r, time.monotonic() - t0


def assert_refused(r, *needles):
    """Exit 2, one ``error:`` line on stderr naming every needle, no traceback."""
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert "Traceback" not in r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def write(tmp_path, text, name="s.toml"):
    f = tmp_path / name
    f.write_text(text)
    return f


# --- case 6: numeric overflow -----------------------------------------------------------


def test_case6_logspace_overflow_is_one_line(tmp_path):
    f = write(tmp_path, MINI.replace('values = ["none", 20]', "logspace = [300, 400, 3]"))
    r, _ = cli("sweep", f, "--dry-run")
    assert_refused(r, "axis 'sensing.snr_db'", "logspace = [300, 400, 3]", "10^400", "308")
    # huge but finite ends: no overflow in the arithmetic, the values are checked as usual
    ax = Axis(field="controller.k1", linspace=[-1.7e308, 1.7e308, 3])
    assert ax.expanded() == [-1.7e308, 0.0, 1.7e308]
    for bad in ("linspace = [0, nan, 3]", "range = [0, inf, 1]", "range = [0, 1e-12, 1]"):
        f = write(tmp_path, MINI.replace('values = ["none", 20]', bad))
        with pytest.raises(SweepError) as e:
            load_sweep_file(f)
        assert "\n" not in str(e.value) and "axes[0]" in str(e.value)


# --- case 7: the size is bounded before expansion ---------------------------------------


def test_case7_size_is_checked_before_expansion(tmp_path, monkeypatch):
    axes = "".join(f'\n[[axes]]\nfield = "{f}"\nlinspace = [1.0, 2.0, 100]\n'
                   for f in ("controller.k1", "controller.k2", "robots.m", "robots.J"))
    big = write(tmp_path, MINI.split("[[axes]]")[0].replace("seeds = 2", "seeds = 1") + axes)
    r, secs = cli("sweep", big, "--dry-run")
    line = assert_refused(r, "100 x 100 x 100 x 100 values x 1 seeds = 100000000 runs",
                          f"{MAX_RUNS}", "split it")
    assert secs < 20, line
    seeds = write(tmp_path, MINI.replace("seeds = 2", "seeds = 10000000"), "seeds.toml")
    r, secs = cli("sweep", seeds, "--dry-run")
    assert_refused(r, "= 40000000 runs", "split it")
    assert secs < 20
    # in the library too, and before any axis is expanded
    monkeypatch.setattr(Axis, "expanded", lambda self: pytest.fail("expanded"))
    with pytest.raises(SweepError, match="100000000 runs"):
        load_sweep_file(big)


# --- case 8: a --scheduler that is no dask scheduler --------------------------------------


@contextlib.contextmanager
def raw_server(reply: bytes | None):
    """A TCP server on 127.0.0.1 that sends ``reply`` and closes (None: says nothing)."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    srv.settimeout(0.1)
    stop, conns = threading.Event(), []

    def loop():
        while not stop.is_set():
            try:
                c, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conns.append(c)
            if reply is not None:
                with contextlib.suppress(OSError):
                    c.sendall(reply)
                c.close()

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    try:
        yield srv.getsockname()[1]
    finally:
        stop.set()
        t.join(5)
        srv.close()
        for c in conns:
            c.close()


@contextlib.contextmanager
def http_server(directory):
    """``python -m http.server`` on 127.0.0.1, in a thread."""

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def __init__(self, *a, **k):
            super().__init__(*a, directory=str(directory), **k)

        def log_message(self, *a):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Quiet)
    srv.daemon_threads = True
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True)
    t.start()
    try:
        yield srv.server_address[1]
    finally:
        srv.shutdown()
        srv.server_close()
        t.join(5)


HTTP_400 = b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"


def test_case8_http_400_server_is_refused_at_once(tmp_path):
    f = write(tmp_path, MINI)
    with raw_server(HTTP_400) as port:
        r, secs = cli("sweep", f, "--scheduler", f"tcp://127.0.0.1:{port}", "--out",
                      tmp_path / "o")
    assert_refused(r, "not a dask scheduler", "HTTP/1.1 400 Bad Request")
    assert secs < 20
    assert not (tmp_path / "o").exists()  # refused before anything is written


def test_case8_silent_and_http_server_are_refused_in_bounded_time(tmp_path):
    f = write(tmp_path, MINI)
    with raw_server(None) as port:  # accepts, says nothing
        t0 = time.monotonic()
        with pytest.raises(SweepError, match="no dask greeting within 0.5 s"):
            probe_scheduler(f"127.0.0.1:{port}", timeout=0.5)
        assert time.monotonic() - t0 < 3
        r, secs = cli("sweep", f, "--scheduler", f"127.0.0.1:{port}", "--out", tmp_path / "o")
    assert_refused(r, "not a dask scheduler", "within 5 s")
    assert secs < 30
    with http_server(tmp_path) as port:  # it waits for a request line: silent too
        t0 = time.monotonic()
        with pytest.raises(SweepError, match=f"127.0.0.1:{port}: not a dask scheduler"):
            probe_scheduler(f"tcp://127.0.0.1:{port}", timeout=1)
        assert time.monotonic() - t0 < 5
    with raw_server(None) as port:
        pass  # closed: nothing listens there now
    with pytest.raises(SweepError, match="cannot connect"):
        probe_scheduler(f"tcp://127.0.0.1:{port}", timeout=1)
    with pytest.raises(SweepError, match="not a port number"):
        probe_scheduler("tcp://127.0.0.1:http")


def test_case8_a_real_scheduler_passes_the_probe():
    from distributed import LocalCluster

    with LocalCluster(n_workers=0, processes=False, dashboard_address=None,
                      scheduler_kwargs={"host": "127.0.0.1", "protocol": "tcp"}) as c:
        probe_scheduler(c.scheduler_address, timeout=5)


# --- case 9: one writer at a time -------------------------------------------------------


def dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_case9_a_second_sweep_into_a_locked_folder_is_refused(tmp_path):
    f = write(tmp_path, MINI)
    out = tmp_path / "o"
    out.mkdir()
    with lock_output(out) as lock:
        info = json.loads((out / LOCK_NAME).read_text())
        assert info["pid"] == os.getpid() and info["host"] == socket.gethostname()
        assert info["started"] == lock.info["started"] and info["started_utc"]
        r, _ = cli("sweep", f, "--out", out, "--workers", "1")
        assert_refused(r, "another sweep is writing into it", f"pid {os.getpid()}",
                       "wait for it to end, or give another --out")
        with pytest.raises(SweepError, match="another sweep"):
            lock_output(out)  # this very process: held
    assert not (out / LOCK_NAME).exists()  # released
    assert not part_files(out) and not (out / "plan.parquet").exists()
    # a lock from another host cannot be checked: refused, with how to clear it
    (out / LOCK_NAME).write_text(json.dumps({"pid": 1, "host": "elsewhere.invalid",
                                             "started": time.time()}))
    with pytest.raises(SweepError) as e:
        lock_output(out)
    assert "pid 1 on elsewhere.invalid" in str(e.value) and f"remove {out / LOCK_NAME}" in str(
        e.value)


def test_case9_a_stale_lock_is_taken_over(tmp_path):
    pid = dead_pid()
    stale = {"pid": pid, "host": socket.gethostname(), "started": time.time() - 60,
             "started_utc": "then"}
    assert lock_holder_alive(stale) is False
    assert lock_holder_alive({**stale, "pid": os.getpid(), "started": time.time()}) is True
    # a live pid that started after the lock was taken: the pid was reused
    assert lock_holder_alive({**stale, "pid": os.getpid(), "started": 1.0}) is False
    assert lock_holder_alive({**stale, "host": "elsewhere.invalid"}) is None
    (tmp_path / LOCK_NAME).write_text(json.dumps(stale))
    with lock_output(tmp_path) as lock:
        assert lock.took_over == stale
        assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()
    (tmp_path / LOCK_NAME).write_text("{half a lo")  # unreadable, and old
    old = time.time() - 60
    os.utime(tmp_path / LOCK_NAME, (old, old))
    with lock_output(tmp_path) as lock:
        assert lock.took_over == {}


RACER = """
import sys, time
from phalanx.studies.sweep.store import lock_output
from phalanx.config.sweep import SweepError
while time.time() < float(sys.argv[2]):
    pass
try:
    lock = lock_output(sys.argv[1])
except SweepError as e:
    print("refused", e)
else:
    print("got", lock.took_over is not None)
    time.sleep(1.5)
    lock.release()
"""


@pytest.mark.parametrize("stale", [False, True])
def test_case9_of_processes_racing_for_a_lock_one_wins(tmp_path, stale):
    if stale:
        (tmp_path / LOCK_NAME).write_text(json.dumps(
            {"pid": dead_pid(), "host": socket.gethostname(), "started": time.time() - 60}))
    go = time.time() + 2.0
    procs = [subprocess.Popen([sys.executable, "-c", RACER, str(tmp_path), str(go)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(4)]
    outs = [p.communicate(timeout=60) for p in procs]
    said = [o.strip() for o, _ in outs]
    assert all(p.returncode == 0 for p in procs), outs
    assert sum(s.startswith("got") for s in said) == 1, said
    assert sum("another sweep is writing into it" in s for s in said) == 3, said


def test_case9_two_sweeps_started_at_once(tmp_path):
    """Two real ``phalanx sweep`` into one folder: one holds it (waiting for workers on a
    scheduler that has none), the other is refused; killed, the holder's lock is stale."""
    from distributed import LocalCluster

    a = write(tmp_path, MINI, "a.toml")
    b = write(tmp_path, MINI.replace("duration = 0.2", "duration = 0.3"), "b.toml")
    out = tmp_path / "o"
    with LocalCluster(n_workers=0, processes=False, dashboard_address=None,
                      scheduler_kwargs={"host": "127.0.0.1", "protocol": "tcp"}) as c:
        cmd = [sys.executable, "-m", "phalanx.cli.app", "sweep", "--out", str(out),
               "--scheduler", c.scheduler_address]
        procs = [subprocess.Popen(cmd + [str(f)], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True) for f in (a, b)]
        try:
            deadline = time.monotonic() + 40
            while all(p.poll() is None for p in procs):
                assert time.monotonic() < deadline, "neither sweep was refused"
                time.sleep(0.1)
            loser = next(p for p in procs if p.poll() is not None)
            winner = next(p for p in procs if p is not loser)
            err = loser.stderr.read()
            assert loser.returncode == 2 and err.count("\n") == 1, err
            assert err.startswith("error: ") and "another sweep is writing into it" in err
            assert f"pid {winner.pid}" in err
            assert winner.poll() is None  # still holding the folder
        finally:
            for p in procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGKILL)
                p.communicate(timeout=30)
    held = json.loads((out / LOCK_NAME).read_text())
    assert held["pid"] == winner.pid and lock_holder_alive(held) is False
    with lock_output(out) as lock:  # what the next sweep into it does
        assert lock.took_over == held


def fake_part(out, plan, task):
    """Write a task's part as a finished sweep would (no simulation)."""
    rows = [{"run_id": r["run_id"], "status": "ok", "shape_error": 0.1, "wall_time_s": 0.1}
            for r in task["runs"]]
    write_part(out, {"task_id": task["task_id"], "rows": rows, "trajectories": [],
                     "worker": "test:1", "wall_s": 0.2, "compile_s": 0.0},
               plan, {r.run_id: r for r in plan.runs})


def half_done(out, sweep_file, parts=2):
    """An output folder of ``sweep_file`` with its first ``parts`` tasks done."""
    plan = load_sweep_file(sweep_file)
    prepare_output(out, plan, resume=False)
    write_plan(out, plan)
    write_manifest(out, plan, 2, {"complete": False})
    for t in make_tasks(plan, 2)[:parts]:
        fake_part(out, plan, t)
    return plan


def test_case9_a_folder_mixing_two_sweeps_is_refused_by_load_and_report(tmp_path):
    out = tmp_path / "o"
    half_done(out, write(tmp_path, MINI, "a.toml"), parts=4)
    assert len(load_sweep(out)) == 8
    # the same runs (same axes, seeds, ids) of another base, written into the same folder
    # (the same tasks: each part replaced by the other sweep's, as in the issue)
    other = load_sweep_file(write(tmp_path, MINI.replace("m = 0.2", "m = 0.3"), "b.toml"))
    for t in make_tasks(other, 2):
        fake_part(out, other, t)
    assert len(part_files(out)) == 4
    with pytest.raises(SweepError, match="8 of its 8 runs are not in its plan.parquet as comp"):
        load_sweep(out)
    r, _ = cli("sweep-report", out)
    assert_refused(r, "two sweeps wrote into it?", "--overwrite")
    for t in make_tasks(other, 4):  # other tasks: the runs twice
        fake_part(out, other, t)
    with pytest.raises(SweepError, match="8 runs are in two metrics parts"):
        load_sweep(out)


# --- case 10: --resume of an edited sweep file ------------------------------------------


@pytest.fixture
def resumable(tmp_path):
    out = tmp_path / "o"
    plan = half_done(out, write(tmp_path, MINI, "s.toml"))
    before = {p.name: p.read_bytes() for p in part_files(out)}
    yield tmp_path, out, plan
    after = {p.name: p.read_bytes() for p in part_files(out)}
    assert after == before  # nothing already computed is lost


@pytest.mark.parametrize(
    "edit, needles",
    [
        (("failure_time = 0.05", "failure_time = 0.1"),
         ["4 of its 8 runs (2 of them done) have other settings in",
          "failures.0.time = 0.05 there, 0.1 now"]),
        (("seeds = 2", "seeds = 3"),
         ["has 4 runs that its sweep has not (first new: sensing.snr_db = 'none', "
          "failed_robot = 'none', seed = 2)", "lacks 0 of its 8 runs"]),
        (("failure_time = 0.05", 'failure_time = 0.05\nname = "robot"'),
         ["its sweep's axes are 'sensing.snr_db', 'failed_robot' (grid)",
          "has 'sensing.snr_db', 'robot' (grid)"]),
        (("dt = 0.01", "dt = 0.005"), ["8 of its 8 runs", "simulation.dt = 0.01 there"]),
    ],
    ids=["failure_time", "extra_seed", "renamed_axis", "base"],
)
def test_case10_resume_of_a_changed_sweep_is_refused(resumable, edit, needles):
    tmp_path, out, _ = resumable
    f = write(tmp_path, MINI.replace(*edit), "s.toml")
    r, _ = cli("sweep", f, "--out", out, "--resume", "--workers", "1")
    assert_refused(r, f"--out {out}: ", *needles,
                   "--resume continues only the same sweep; give a new --out, or --overwrite")
    assert not (out / LOCK_NAME).exists()


def test_case10_resume_of_the_same_sweep_and_overwrite(resumable):
    tmp_path, out, plan = resumable
    assert len(prepare_output(out, plan, resume=True)) == 4
    # what does not change a result does not change a run: names, defaults written out
    same = MINI.replace('name = "tiny"', 'name = "renamed"').replace(
        'shape = "polygon"', 'shape = "polygon"\nradius = 1.0')
    assert len(prepare_output(out, load_sweep_file(write(tmp_path, same, "t.toml")),
                              resume=True)) == 4
    with pytest.raises(SweepError, match="--resume and --overwrite: give one of them"):
        prepare_output(out, plan, resume=True, overwrite=True)
    r, _ = cli("sweep", tmp_path / "s.toml", "--out", out, "--resume", "--overwrite")
    assert_refused(r, "give one of them")
    other = tmp_path / "o2"
    half_done(other, tmp_path / "s.toml")
    assert prepare_output(other, plan, resume=False, overwrite=True) == {}
    assert not part_files(other) and not (other / "sweep.json").exists()


# --- fuzz: generated sweep files, --dry-run ---------------------------------------------

BASE = ('{name = "f", robots = {count = 3, m = 0.2, J = 1.0, L = 0.1, random = {seed = 0}}, '
        'formation = {shape = "polygon"}, controller = {kind = "feedback_linearization"}, '
        'simulation = {dt = 0.01, duration = 0.05}}')


def toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else "inf" if v == math.inf else "-inf" \
            if v == -math.inf else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(map(toml, v)) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {toml(x)}" for k, x in v.items()) + "}"


FIELDS = ["sensing.snr_db", "failed_robot", "controller.k1", "robots.count", "robots.m",
          "simulation.duration", "simulation.dt", "formation.radius", "robots.preset",
          "controller.model.m_error", ["controller.k1", "controller.k2"]]
BAD_FIELDS = ["nope.field", "simulation", "seed", "failures", "robots.random.x.9",
              ["failed_robot", "failed_robot"], "controller.k1.x"]


def mostly(good, bad, k=3):
    """``good`` about k times as often as ``bad``."""
    return st.sampled_from([True] * k + [False]).flatmap(lambda ok: good if ok else bad)


floats = mostly(st.floats(0.01, 50), st.sampled_from(
    [0.0, -1.0, 1e300, -1e308, 1e308, math.inf, -math.inf, math.nan, 1e-320]), k=2)
scalars = mostly(
    st.one_of(st.just("none"), st.integers(1, 6), st.floats(0.01, 40)),
    st.one_of(st.integers(-3, 0), st.sampled_from([10**6, 2**63 - 1]), floats, st.booleans(),
              st.text(max_size=4), st.lists(st.integers(-1, 3), max_size=3)))
sizes = mostly(st.integers(1, 4), st.sampled_from([-1, 0, 200_001, 10**6, 10**7]))
exponents = mostly(st.floats(-2, 2), st.sampled_from([300, 308, 309, 400, -400, 1e10]))
sources = st.one_of(
    st.fixed_dictionaries({"values": mostly(st.lists(scalars, min_size=1, max_size=4),
                                            st.just([]))}),
    st.fixed_dictionaries({"linspace": st.tuples(floats, floats, sizes).map(list)}),
    st.fixed_dictionaries({"logspace": st.tuples(exponents, exponents, sizes).map(list)}),
    st.fixed_dictionaries({"range": st.tuples(floats, floats, floats).map(list)}),
)


@st.composite
def axes(draw):
    f = draw(mostly(st.sampled_from(FIELDS), st.sampled_from(BAD_FIELDS)))
    axis = {"field": f, **draw(sources)}
    if draw(st.booleans()):
        axis["name"] = draw(mostly(st.sampled_from(["a", "b"]),
                                   st.sampled_from(["seed", "run_id"])))
    if draw(mostly(st.just(f == "failed_robot"), st.booleans())):
        axis["failure_time"] = draw(mostly(st.floats(0, 0.05), floats))
    return axis


sweeps = st.fixed_dictionaries(
    {"axes": st.lists(axes(), max_size=4),
     "seeds": mostly(st.integers(1, 3), st.one_of(
         st.sampled_from([-1, 0, 100_001, 10**7, 10**12]),
         st.lists(st.integers(-1, 4), max_size=4)))},
    optional={
        "mode": mostly(st.sampled_from(["grid", "zip"]), st.just("diagonal")),
        "batch_size": mostly(st.integers(1, 8), st.sampled_from([-1, 0, 10**6])),
        "outputs": st.fixed_dictionaries({}, optional={
            "trajectories": st.booleans(), "trajectory_points": st.integers(-1, 10**6),
            "extra_metrics": st.sampled_from(["ok", "all", "some"])}),
        "overrides": st.sampled_from([{"simulation": {"dt": 0.025}}, {"robots": {"count": 0}},
                                      {"nope": 1}]),
    },
)


class Hang(Exception):
    pass


def dry_run_in_process(path) -> tuple[int, str, str]:
    """``phalanx sweep PATH --dry-run`` in this process, at most 30 s."""
    from phalanx.cli.app import main

    def alarm(*_):
        raise Hang(f"phalanx sweep {path} --dry-run ran over 30 s")

    out, err = io.StringIO(), io.StringIO()
    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, 30)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main(["sweep", str(path), "--dry-run"])
                rc = 0
            except SystemExit as e:
                rc = e.code
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    return rc, out.getvalue(), err.getvalue()


@settings(derandomize=True, max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(sweep=sweeps, broken=mostly(st.just(False), st.just(True), k=7))
def test_fuzz_generated_sweep_files_dry_run(tmp_path, sweep, broken):
    lines = [f"base = {BASE}"] + [f"{k} = {toml(v)}" for k, v in sweep.items()]
    text = "\n".join(lines) + "\n"
    if broken:  # half a file
        text = text[: len(text) // 2]
    f = write(tmp_path, text, "fuzz.toml")
    rc, out, err = dry_run_in_process(f)
    if rc == 0:
        assert out.startswith(f"{f}: ok (") and not err, (text, out, err)
    else:
        assert rc == 2, (text, rc, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (text, err)
