"""Running a sweep on dask.distributed: the cluster, the worker tasks, retries and progress.

:func:`run_sweep` plans the sweep (:mod:`~phalanx.studies.sweep.plan`), prepares the output
folder (:mod:`~phalanx.studies.sweep.store`), submits one dask task per batch of runs and
writes each task's part as it finishes. A task (:func:`run_task`) runs its batch as one
``jax.vmap`` call on a worker. The default cluster is a :class:`distributed.LocalCluster`
with one single-threaded worker process per core, started and stopped here;
``scheduler="tcp://host:port"`` uses an existing cluster: it is probed first
(:func:`probe_scheduler`: a TCP connection that must bring dask's greeting within
:data:`PROBE_TIMEOUT_S`), so that a wrong address or another kind of service is refused in
one line instead of a hang. Workers set phalanx's XLA:CPU
options (:func:`phalanx.sim.configure_xla_cpu`) and ``jax_enable_x64`` themselves, and
share JAX's persistent compilation cache.

A sweep holds its output folder's lock while it writes
(:func:`~phalanx.studies.sweep.store.lock_output`): a second sweep into the same folder is
refused. ``resume=True`` skips runs already in ``metrics/``, after checking that the sweep
is the folder's (:func:`~phalanx.studies.sweep.store.check_resume`). A worker that dies
mid-task has its task retried by the scheduler on another worker
(``distributed.scheduler.allowed-failures``); a task that fails for good leaves its runs for
a later ``resume``.

Test hooks (:class:`SweepHooks`, for tests only; the command line fills them from its
environment): ``pause_after_parts=k`` makes the driver print
``phalanx-test-hook: paused after k parts`` on stderr after writing k parts and then sleep
forever (to be killed); ``kill_worker_once=PATH`` makes the first task that finds no file
at PATH create it and SIGKILL its own worker process.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import struct
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from phalanx.config.sweep import SweepError
from phalanx.studies.sweep.plan import Plan, load_sweep_file, make_tasks
from phalanx.studies.sweep.store import (
    DIVERGED,
    ensure_folder,
    load_sweep,
    lock_output,
    prepare_output,
    read_manifest,
    write_manifest,
    write_part,
    write_plan,
    write_text,
)

DEFAULT_CACHE = "~/.cache/phalanx/jax"
"""JAX's persistent compilation cache on the workers (``~`` is each worker's home)."""
SCHEMES = ("tcp", "tls", "ucx", "inproc", "ws", "wss")
"""The protocols a scheduler address may use."""
PROBE_TIMEOUT_S = 5.0
"""How long the scheduler probe waits to connect, and then for dask's greeting [s]."""
CONNECT_TIMEOUT_S = 20.0
"""How long dask's client may take to connect to the scheduler after the probe [s]."""


@dataclass(frozen=True)
class SweepHooks:
    """Test hooks of a sweep (see the module docstring); the defaults do nothing.

    pause_after_parts: after writing this many parts, say so on stderr and sleep forever
    (0: never); kill_worker_once: a marker file: the first task that finds none creates it
    and SIGKILLs its own worker process (None: never).
    """

    pause_after_parts: int = 0
    kill_worker_once: str | None = None

    def for_tasks(self) -> dict:
        """What the worker tasks get: plain data."""
        return {"kill_worker_once": self.kill_worker_once} if self.kill_worker_once else {}


# --- Progress ---------------------------------------------------------------------------


def _fmt_s(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = round(s)
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


class Progress:
    """Runs done, rate and ETA on stderr: one line per finished task (rewritten on a TTY).

    The rate is the workers' throughput: ``workers`` x runs / busy seconds of the finished
    tasks, compilation left out (the first tasks carry it, and tasks finish in bursts, so
    the plain rate since the start is far off early on); without busy times, the rate
    since the first finished task. The line also gives the rate since the start, and the
    ETA at that rate (compilations included: a shape group not compiled yet carries its own).

    Parameters
    ----------
    total
        Runs in the sweep.
    done
        Runs done before this start (a resumed sweep).
    quiet
        Print nothing.
    stream
        Where to print (default: stderr).
    workers
        Worker processes (set again once the cluster is up).
    """

    def __init__(self, total: int, done: int, quiet: bool, stream=None, workers: int = 1):
        self.total, self.done, self.new = total, done, 0
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.workers = workers
        self.t0 = time.perf_counter()
        self.t_first: float | None = None
        self.n_first = 0
        self.busy_runs = 0
        self.busy_s = 0.0
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.issues = 0

    def rate(self) -> float:
        """Runs per second expected from here on."""
        if self.busy_s > 0:
            return self.workers * self.busy_runs / self.busy_s
        now = time.perf_counter()
        if self.t_first is not None and self.new > self.n_first and now - self.t_first > 1e-3:
            return (self.new - self.n_first) / (now - self.t_first)
        el = now - self.t0
        return self.new / el if el > 0 else float("nan")

    def update(self, n: int, issues: int = 0, busy_s: float | None = None) -> None:
        """Count a finished task and print the progress line.

        Parameters
        ----------
        n
            Runs the task finished.
        issues
            How many of them diverged or failed.
        busy_s
            Seconds the task computed, compilation excluded (None: unknown).
        """
        self.done += n
        self.new += n
        self.issues += issues
        if busy_s is not None and busy_s > 0:
            self.busy_runs += n
            self.busy_s += busy_s
        if self.t_first is None:
            self.t_first, self.n_first = time.perf_counter(), self.new
        if self.quiet:
            return
        el = time.perf_counter() - self.t0
        rate = self.rate()
        overall = self.new / el if el > 0 else float("nan")
        left = self.total - self.done
        # the ETA at the rate since the start, compilations included: tasks of shapes not
        # compiled yet carry theirs (the computing rate alone would promise far too soon)
        eta = left / overall if overall > 0 else float("inf")
        line = (
            f"sweep: {self.done}/{self.total} runs "
            f"({100 * self.done / max(self.total, 1):.0f} %), "
            f"{rate:.2f} runs/s computing, {overall:.2f} runs/s since the start, "
            f"elapsed {_fmt_s(el)}, ETA {_fmt_s(eta)}"
            + (f", {self.issues} diverged or failed" if self.issues else "")
        )
        if self.tty:
            self.stream.write("\r" + line.ljust(100) + ("\n" if left == 0 else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def say(self, msg: str) -> None:
        """Print one message line (nothing when quiet)."""
        if not self.quiet:
            if self.tty:
                self.stream.write("\r" + " " * 100 + "\r")
            self.stream.write(msg + "\n")
            self.stream.flush()


# --- The cluster ------------------------------------------------------------------------


def check_address(addr: str) -> str:
    """A scheduler address with its protocol (``HOST:PORT`` becomes ``tcp://HOST:PORT``).

    Parameters
    ----------
    addr
        The ``--scheduler`` address.

    Returns
    -------
    str
        The address; a malformed one raises :class:`~phalanx.config.sweep.SweepError`.
    """
    if "://" not in addr:
        if ":" not in addr:
            raise SweepError(
                f"--scheduler {addr}: give the scheduler's address as tcp://HOST:PORT"
            )
        addr = "tcp://" + addr
    scheme = addr.split("://", 1)[0]
    if scheme not in SCHEMES:
        raise SweepError(
            f"--scheduler {addr}: unknown protocol '{scheme}': use tcp://HOST:PORT"
        )
    return addr


def _host_port(addr: str) -> tuple[str, int]:
    rest = addr.split("://", 1)[1].split("/", 1)[0]
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise SweepError(f"--scheduler {addr}: give the scheduler's address as tcp://HOST:PORT")
    try:
        number = int(port)
        if not 0 < number < 65536:
            raise ValueError
    except ValueError:
        raise SweepError(
            f"--scheduler {addr}: port {port!r} is not a port number: give tcp://HOST:PORT"
        ) from None
    return host.strip("[]"), number


def _recv(sock, n: int, deadline: float, partial: bool = False) -> bytes:
    """Up to ``n`` bytes by ``deadline`` (TimeoutError, or what came when ``partial``)."""
    data = b""
    while len(data) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            if partial:
                break
            raise TimeoutError
        sock.settimeout(left)
        try:
            chunk = sock.recv(min(65536, n - len(data)))
        except (TimeoutError, OSError):
            if partial:
                break
            raise
        if not chunk:
            break
        data += chunk
    return data


def _shown(data: bytes) -> str:
    text = data[:60].decode("latin-1").split("\r")[0].split("\n")[0]
    return "".join(c if c.isprintable() else " " for c in text).strip() or f"{len(data)} bytes"


def _handshake() -> bytes:
    """A dask client's handshake, framed as dask's TCP comm frames it (empty without msgpack)."""
    try:
        import msgpack
    except ImportError:
        return b""
    frame = msgpack.packb({"compression": None, "python": list(sys.version_info[:3]),
                           "pickle-protocol": 5}, use_bin_type=True)
    prelude = struct.pack("QQ", 1, len(frame))
    return struct.pack("Q", len(prelude) + len(frame)) + prelude + frame


def probe_scheduler(addr: str, timeout: float = PROBE_TIMEOUT_S) -> None:
    """Check that a dask scheduler answers at ``addr``, bounded in time.

    A dask scheduler sends its handshake as soon as a connection opens: a frame count and
    frame lengths (8-byte integers), then a msgpack table. The probe connects (at most
    ``timeout``), sends a dask client's handshake (so that a service of another kind may
    answer at once, e.g. with an HTTP error), reads the greeting (at most ``timeout`` more)
    and checks it; a service that sends something else, or nothing, is refused. ``tls://``
    is only connected to (its greeting is encrypted); other protocols are left to dask.

    Parameters
    ----------
    addr
        The scheduler's address (:func:`check_address`).
    timeout
        Seconds to connect, and then to get the greeting.

    Raises
    ------
    SweepError
        One line: nothing listens, no answer in time, or not a dask scheduler.
    """
    addr = check_address(addr)
    scheme = addr.split("://", 1)[0]
    if scheme not in ("tcp", "tls"):
        return
    host, port = _host_port(addr)
    start = ("start one with `dask scheduler` and `dask worker ADDRESS`, or leave "
             "--scheduler out for a local cluster")
    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except TimeoutError:
        raise SweepError(
            f"--scheduler {addr}: no connection within {timeout:g} s: check the address; "
            + start
        ) from None
    except OSError as e:
        why = e.strerror or e.__class__.__name__
        raise SweepError(f"--scheduler {addr}: cannot connect ({why}): {start}") from None
    not_dask = (f"--scheduler {addr}: not a dask scheduler"
                " ({}): give the address of `dask scheduler` (tcp://HOST:8786 by default)")
    with sock:
        if scheme == "tls":
            return
        deadline = time.monotonic() + timeout
        try:
            sock.settimeout(timeout)
            sock.sendall(_handshake())
        except OSError:
            pass  # it may have answered and closed already: read what it sent
        try:
            head = _recv(sock, 16, deadline)
        except TimeoutError:
            raise SweepError(not_dask.format(f"it sent no dask greeting within {timeout:g} s")
                             ) from None
        except OSError as e:
            raise SweepError(not_dask.format(f"the connection failed: {e.__class__.__name__}")
                             ) from None
        if len(head) < 16:
            raise SweepError(not_dask.format(
                f"it closed the connection after {_shown(head) if head else 'nothing'}"))
        total, nframes = struct.unpack("QQ", head)
        if not (1 <= nframes <= 64 and 8 + 8 * nframes <= total <= 1 << 20):
            more = _recv(sock, 44, min(deadline, time.monotonic() + 0.5), partial=True)
            raise SweepError(not_dask.format(f"it answered {_shown(head + more)!r}"))
        try:
            body = _recv(sock, total - 8, deadline)
        except (TimeoutError, OSError):
            body = b""
        if len(body) < total - 8:
            raise SweepError(not_dask.format("its greeting was cut short"))
        lengths = struct.unpack(f"{nframes}Q", body[:8 * nframes])
        if sum(lengths) != total - 8 - 8 * nframes:
            raise SweepError(not_dask.format(f"it answered {_shown(head + body)!r}"))
        try:
            import msgpack

            hello = msgpack.unpackb(body[8 * nframes:8 * nframes + lengths[0]])
        except ImportError:
            return
        except Exception:  # noqa: BLE001 - anything not msgpack
            hello = None
        if not isinstance(hello, dict) or not ({"python", "compression"} & set(hello)):
            raise SweepError(not_dask.format(f"it answered {_shown(head + body)!r}"))


def _exit_at_close():
    """A worker plugin that ends the worker's process (``os._exit(0)``) when the worker
    closes: for the workers of a LocalCluster started here only, whose results are all in
    by then."""
    from distributed import WorkerPlugin

    class ExitAtClose(WorkerPlugin):
        def teardown(self, worker):
            os._exit(0)

    return ExitAtClose()


class _Cluster:
    """A dask client on a fresh LocalCluster (started and stopped here) or an existing one."""

    def __init__(self, scheduler: str | None, workers: int | None, quiet: bool):
        self.scheduler, self.workers, self.quiet = scheduler, workers, quiet
        self.cluster = self.client = None

    def __enter__(self):
        import logging

        from distributed import Client, LocalCluster

        if self.scheduler:
            addr = check_address(self.scheduler)
            probe_scheduler(addr)
            try:
                self.client = Client(addr, timeout=f"{CONNECT_TIMEOUT_S:g}s")
            except Exception as e:  # noqa: BLE001 - any failure to connect is one line
                raise SweepError(
                    f"--scheduler {addr}: cannot connect ({e.__class__.__name__}): start one "
                    "with `dask scheduler` and `dask worker ADDRESS`, or leave --scheduler "
                    "out for a local cluster"
                ) from None
        else:
            n = self.workers or os.cpu_count() or 1
            self.cluster = LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                silence_logs=logging.ERROR if self.quiet else logging.WARNING,
            )
            self.client = Client(self.cluster)
            # our own workers end at once when the cluster closes: their interpreter's
            # teardown (JAX, XLA) can outlast the nanny's 4 s and be killed with a warning
            self.client.register_plugin(_exit_at_close(), name="phalanx-exit-at-close")
        return self

    def n_workers(self) -> int:
        if self.cluster is not None:
            return len(self.cluster.workers) or 1
        try:
            self.client.wait_for_workers(1, timeout=60)
        except (TimeoutError, OSError):
            raise SweepError(
                f"--scheduler {self.scheduler}: the cluster has no workers: start some with "
                "`dask worker`"
            ) from None
        return max(1, len(self.client.scheduler_info(n_workers=-1).get("workers", {})))

    def __exit__(self, *exc):
        try:
            if self.client is not None:
                self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()


# --- Worker tasks -----------------------------------------------------------------------


def sweep_config(cfg):
    """The SimConfig a sweep compiles its runs with: ``cfg`` with its RK4 stages looped.

    Each worker compiles one batched program per shape group and reuses it for every task;
    with the stages looped XLA compiles one copy of the vector field instead of four (as
    :func:`phalanx.runner.once` does for a single run), which for the adaptive controller
    cuts the compilation about threefold at the same speed per step. The results are those
    of :func:`phalanx.run` (which loops the stages too), to round-off those of the unrolled
    loop.
    """
    return cfg._replace(stages="looped")


def _one_line(e: Exception) -> str:
    msg = " ".join(str(e).split()) or e.__class__.__name__
    return f"{e.__class__.__name__}: {msg}"[:500]


def _flatten_metrics(m: dict) -> dict:
    out = {}
    for k, v in m.items():
        if k == "divergence":
            continue
        if isinstance(v, dict):
            for kk, vv in v.items():
                out[f"{k}_{kk}"] = vv
        else:
            out[k] = v
    div = m.get("divergence") or {}
    out["divergence_time_s"] = div.get("time_s", math.nan)
    out["divergence_robot"] = div.get("robot", math.nan)
    out["divergence_cause"] = div.get("cause")
    return out


def _downsample(built, tr, points: int) -> dict:
    import numpy as np

    from phalanx.analysis.metrics import lookahead_points, shape_error_series

    nv = max(int(tr.n_valid), 1)
    idx = np.unique(np.linspace(0, nv - 1, min(points, nv)).round().astype(int))
    idx = np.concatenate([idx, np.full(points - len(idx), idx[-1])]) if len(idx) < points else idx
    plant = np.asarray(tr.plant)[idx]
    z = lookahead_points(plant, np.asarray(built.system.robots.L))
    return {
        "t": np.asarray(tr.t)[idx],
        "x": plant[..., 0],
        "y": plant[..., 1],
        "theta": plant[..., 2],
        "potential": np.asarray(tr.potential)[idx],
        "shape_error": shape_error_series(z, built.system.formation.shape_pairs()),
    }


def _stack(arrs):
    import numpy as np

    return np.stack(arrs)


def _worker_setup(cache_dir: str | None) -> None:
    import jax

    from phalanx.sim import configure_xla_cpu

    configure_xla_cpu()  # XLA:CPU options; they must be set before JAX's backend starts
    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    if cache_dir:
        from phalanx.studies.batch import enable_compilation_cache

        path = os.path.expanduser(cache_dir)
        try:
            os.makedirs(path, exist_ok=True)
            enable_compilation_cache(path)
        except OSError:
            pass  # no cache: compile as usual


def _kill_worker_once(marker: str) -> None:
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        os.close(fd)
        os.kill(os.getpid(), signal.SIGKILL)
    except FileExistsError:
        pass


def run_task(task: dict) -> dict:
    """Run one task on a worker: build its runs, batch them by exact signature, measure.

    Parameters
    ----------
    task
        A task of :func:`~phalanx.studies.sweep.plan.make_tasks`, with ``cache_dir``,
        ``hooks`` (:meth:`SweepHooks.for_tasks`), ``trajectory_points`` (None: no
        trajectories) and ``extra_metrics`` added.

    Returns
    -------
    dict
        ``task_id``, ``rows`` (one dict per run, in the task's order), ``trajectories``
        (downsampled blocks), ``worker`` (host:pid), ``wall_s`` and ``compile_s``. A failure
        inside the task becomes rows with ``status = "error"`` (the task still counts).
    """
    t0 = time.perf_counter()
    _worker_setup(task.get("cache_dir"))
    from phalanx.config.scenario import build, scenario_from_dict
    from phalanx.studies import batch

    worker = f"{socket.gethostname()}:{os.getpid()}"
    hooks = task.get("hooks") or {}
    if hooks.get("kill_worker_once"):
        _kill_worker_once(hooks["kill_worker_once"])
    rows: dict[str, dict] = {}
    trajs: list[dict] = []
    builts, ids = [], []
    for r in task["runs"]:
        try:
            built = build(scenario_from_dict(r["scenario"], r["run_id"]))
            built.cfg = sweep_config(built.cfg)
            builts.append(built)
            ids.append(r["run_id"])
        except Exception as e:  # noqa: BLE001 - recorded in the row, the sweep goes on
            rows[r["run_id"]] = {"status": "error", "error": _one_line(e)}
    compile_s = 0.0
    points = task.get("trajectory_points")
    for idx in batch.group_by_signature(builts).values():
        sub = [builts[i] for i in idx]
        try:
            res = batch.run_batch(sub, pad_to=task.get("pad_to"), keep_trajectories=bool(points),
                                  features_hint=task.get("features"),
                                  extra_metrics=task.get("extra_metrics", "ok"))
        except Exception as e:  # noqa: BLE001
            for i in idx:
                rows[ids[i]] = {"status": "error", "error": _one_line(e)}
            continue
        compile_s += res.compile_s
        for j, i in enumerate(idx):
            rows[ids[i]] = _flatten_metrics(res.metrics[j])
        if points:
            samples = [_downsample(sub[j], res.trajectories[j], points) for j in range(len(sub))]
            block = {k: _stack([s[k] for s in samples]) for k in samples[0]}
            block["run_id"] = [ids[i] for i in idx]
            block["status"] = [res.metrics[j]["status"] for j in range(len(sub))]
            trajs.append(block)
    wall = time.perf_counter() - t0
    ordered = []
    for r in task["runs"]:
        row = {"run_id": r["run_id"], **rows[r["run_id"]]}
        row["wall_time_s"] = row.get("wall_time_s", wall / len(task["runs"]))
        ordered.append(row)
    return {
        "task_id": task["task_id"],
        "rows": ordered,
        "trajectories": trajs,
        "worker": worker,
        "wall_s": wall,
        "compile_s": compile_s,
    }


# --- The driver -------------------------------------------------------------------------


@dataclass
class SweepOutcome:
    """What :func:`run_sweep` did.

    out: the folder; n_runs: runs in the sweep; n_before: runs done before this start;
    n_new: runs done now; wall_s: the driver's wall time [s]; failed_tasks: one line per
    task that failed for good; n_diverged, n_error: runs in the folder that diverged or
    failed; report: the report files written.
    """

    out: Path
    n_runs: int
    n_before: int
    n_new: int
    wall_s: float
    failed_tasks: list[str]
    n_diverged: int = 0
    n_error: int = 0
    report: list[Path] = field(default_factory=list)

    @property
    def runs_per_s(self) -> float:
        """New runs per second of the driver's wall time."""
        return self.n_new / self.wall_s if self.wall_s > 0 else float("nan")


def _pause_forever(written: int) -> None:
    sys.stderr.write(f"phalanx-test-hook: paused after {written} parts\n")
    sys.stderr.flush()
    while True:
        time.sleep(3600)


def run_sweep(
    sweep: str | Path | Plan,
    out: str | Path,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    batch_size: int | None = None,
    resume: bool = False,
    overwrite: bool = False,
    quiet: bool = False,
    report: bool | None = None,
    cache_dir: str | None = DEFAULT_CACHE,
    stream=None,
    hooks: SweepHooks | None = None,
) -> SweepOutcome:
    """Run a sweep into an output folder (layout: :mod:`phalanx.studies.sweep.store`).

    Parameters
    ----------
    sweep
        A sweep file, or a :class:`~phalanx.studies.sweep.plan.Plan`.
    out
        The output folder.
    scheduler
        Address of an existing dask scheduler (default: a local cluster).
    workers
        Worker processes of the local cluster (default: one per core).
    batch_size
        Runs per task (default: the sweep file's, else
        :func:`~phalanx.studies.sweep.plan.auto_batch_size`; a resumed sweep keeps its
        first batch size).
    resume
        Continue the sweep in ``out``, skipping the runs done; the sweep must be the
        folder's (:func:`~phalanx.studies.sweep.store.check_resume`).
    overwrite
        Discard the results in ``out`` first (not with ``resume``).
    quiet
        Print nothing.
    report
        Write the report at the end (default: the sweep file's ``outputs.report``).
    cache_dir
        JAX's persistent compilation cache on the workers (None: off).
    stream
        Where progress goes (default: stderr).
    hooks
        Test hooks (default: none).

    Returns
    -------
    SweepOutcome
        Sizes, timing, failed tasks and report files.

    Raises
    ------
    SweepError
        One line, before anything runs: a bad option, a scheduler that is not a dask one
        (:func:`probe_scheduler`), a folder another sweep is writing into, or a resume of a
        changed sweep.
    """
    t_start = time.perf_counter()
    hooks = hooks or SweepHooks()
    plan = sweep if isinstance(sweep, Plan) else load_sweep_file(sweep)
    out = Path(out)
    if workers is not None and workers < 1:
        raise SweepError(f"--workers {workers}: give at least 1")
    if batch_size is not None and batch_size < 1:
        raise SweepError(f"--batch-size {batch_size}: give at least 1")
    if resume and overwrite:
        raise SweepError("--resume and --overwrite: give one of them")
    if scheduler:
        probe_scheduler(scheduler)  # before anything is written
    ensure_folder(out)
    lock = lock_output(out)
    try:
        return _sweep_locked(plan, out, lock, t_start=t_start, scheduler=scheduler,
                             workers=workers, batch_size=batch_size, resume=resume,
                             overwrite=overwrite, quiet=quiet, report=report,
                             cache_dir=cache_dir, stream=stream, hooks=hooks)
    finally:
        lock.release()


def _sweep_locked(plan: Plan, out: Path, lock, *, t_start: float, scheduler, workers,
                  batch_size, resume: bool, overwrite: bool, quiet: bool, report, cache_dir,
                  stream, hooks: SweepHooks) -> SweepOutcome:
    """:func:`run_sweep` once the folder's lock is held."""
    done = prepare_output(out, plan, resume=resume, overwrite=overwrite)
    progress = Progress(plan.size, len(done), quiet, stream)
    if lock.took_over is not None:
        h = lock.took_over
        progress.say(f"sweep: took over the lock of a sweep that is gone (pid {h.get('pid')} "
                     f"on {h.get('host')}, since {h.get('started_utc', '?')})")
    by_id = {r.run_id: r for r in plan.runs}
    failed: list[str] = []
    old_bs = None
    if resume and (out / "sweep.json").exists():
        old_bs = read_manifest(out).get("batch_size")
    if plan.sweep_text:
        write_text(out / "sweep.toml", plan.sweep_text)
    write_plan(out, plan)
    todo = plan.size - len(done)
    if todo == 0:
        progress.say(f"sweep: all {plan.size} runs are done in {out}")
        bs = batch_size or old_bs or plan.sweep.batch_size or plan.auto_batch_size(workers or 1)
        write_manifest(out, plan, bs, {"complete": True})
    else:
        progress.say(
            f"sweep {plan.sweep.name}: {plan.size} runs"
            + (f" ({len(done)} done, {todo} to run)" if done else "")
            + f", {len(plan.groups)} shape group(s); starting "
            + (f"scheduler {scheduler}" if scheduler
               else f"a local cluster of {workers or os.cpu_count()} workers")
        )
        with _Cluster(scheduler, workers, quiet) as eng:
            n_workers = eng.n_workers()
            progress.workers = n_workers
            bs = (batch_size or old_bs or plan.sweep.batch_size
                  or plan.auto_batch_size(n_workers))
            write_manifest(out, plan, bs, {"complete": False})
            tasks = make_tasks(plan, bs, set(done))
            progress.say(f"sweep: {len(tasks)} tasks of up to {bs} runs on {n_workers} workers")
            failed = _run_tasks(eng.client, tasks, plan, out, by_id, progress, cache_dir, hooks)
        write_manifest(out, plan, bs, {"complete": not failed})
    wall = time.perf_counter() - t_start
    outcome = SweepOutcome(out, plan.size, len(done), progress.new, wall, failed)
    df = load_sweep(out)
    if len(df):
        outcome.n_diverged = int(df["status"].isin(DIVERGED).sum())
        outcome.n_error = int((df["status"] == "error").sum())
    if report if report is not None else plan.sweep.outputs.report:
        from phalanx.studies.sweep.report import write_report

        outcome.report = write_report(out)
    progress.say(
        f"sweep: {len(df)}/{plan.size} runs in {out} ({outcome.n_new} new in {_fmt_s(wall)}, "
        f"{outcome.runs_per_s:.2f} runs/s overall, {progress.rate():.2f} runs/s computing; "
        f"{outcome.n_diverged} diverged, "
        f"{outcome.n_error} errors)"
    )
    return outcome


def _run_tasks(client, tasks: list[dict], plan: Plan, out: Path, by_id: dict,
               progress: Progress, cache_dir: str | None, hooks: SweepHooks) -> list[str]:
    """Submit the tasks, write each part as its task finishes; one line per failed task."""
    from distributed import as_completed

    nonce = uuid.uuid4().hex[:8]
    outputs = plan.sweep.outputs
    points = outputs.trajectory_points if outputs.trajectories else None
    task_hooks = hooks.for_tasks()
    futures = []
    for i, t in enumerate(tasks):
        t.update({"cache_dir": cache_dir, "hooks": task_hooks, "trajectory_points": points,
                  "extra_metrics": outputs.extra_metrics})
        futures.append(
            client.submit(run_task, t, key=f"phalanx-sweep-{t['task_id']}-{nonce}",
                          pure=False, priority=-i)
        )
    failed: list[str] = []
    written = 0
    try:
        for fut in as_completed(futures):
            try:
                res = fut.result()
            except Exception as e:  # noqa: BLE001 - a task that failed for good
                failed.append(_one_line(e))
                progress.say(f"sweep: a task failed for good ({_one_line(e)}): "
                             "its runs are left for --resume")
                fut.release()
                continue
            fut.release()
            write_part(out, res, plan, by_id)
            written += 1
            bad = sum(1 for r in res["rows"] if r.get("status") != "ok")
            progress.update(len(res["rows"]), bad, res["wall_s"] - res["compile_s"])
            if hooks.pause_after_parts and written >= hooks.pause_after_parts:
                _pause_forever(written)
    except KeyboardInterrupt:
        progress.say(f"sweep: interrupted; {progress.done} of {plan.size} runs are in {out}: "
                     "continue with --resume")
        raise
    return failed
