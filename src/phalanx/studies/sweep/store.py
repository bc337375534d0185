"""The sweep output folder: Parquet metrics parts, the manifest, trajectories, and loading.

Layout (only the driver writes; every file is written to a hidden temporary name and
renamed into place, so a killed sweep leaves no partial file)::

    DIR/sweep.toml                    the sweep file as given
    DIR/sweep.json                    manifest: name, axes, seeds, batch size, base hash, counts
    DIR/plan.parquet                  one row per planned run: run_id, axis coordinates, seed
    DIR/metrics/part-<task>.parquet   the metrics table, one part per finished task
    DIR/trajectories/batch-<task>.nc  downsampled trajectories (``[outputs] trajectories``)
    DIR/report/                       summary table and plots (:mod:`phalanx.studies.sweep.report`)
    DIR/sweep.lock                    while a sweep writes: its pid, host and start time

A row per run: ``run_id`` (a hash of the axis values and the seed), the axis coordinates,
``seed``, ``scenario_hash`` (a hash of the run's resolved settings,
:func:`~phalanx.studies.sweep.plan.resolved_settings`), ``status`` (``ok``,
``non-finite state``, ``state out of bound`` or ``error``),
every metric of :mod:`phalanx.analysis.metrics` (``divergence`` flattened to
``divergence_*``), ``wall_time_s`` (the task's wall time, compilation included, over its
runs) and the task's ``batch_id``, ``batch_size``, ``batch_wall_s``, ``compile_s``,
``worker``. :func:`load_sweep` reads it as one pandas DataFrame or xarray Dataset;
:func:`completed_runs` says which runs a resumed sweep can skip.

One writer at a time (:func:`lock_output`): a sweep holds ``DIR/sweep.lock`` while it
writes; a second is refused, and a lock whose process is gone (same host) is taken over.
``--resume`` continues only the same sweep (:func:`check_resume`): the same axes, the same
runs, each with the same ``scenario_hash``.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from phalanx.config.sweep import SweepError
from phalanx.studies.sweep.plan import Plan, RunSpec, apply_settings, first_difference

FORMAT_VERSION = 2
"""The version of the folder's layout, in the manifest (2: run identities, the lock)."""
LOCK_NAME = "sweep.lock"
"""The lock file of a folder a sweep is writing into."""
DIVERGED = ("non-finite state", "state out of bound")
"""The statuses of runs that diverged."""
STRING_COLUMNS = ("run_id", "scenario_hash", "status", "error", "divergence_cause",
                  "batch_id", "worker")
"""Columns stored as strings in every part (so parts concatenate)."""


# --- Writing files ----------------------------------------------------------------------


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Callable[[Path], None]) -> Path:
    """Write a file through a hidden temporary file in the same folder, renamed into place.

    Readers see the old file or the whole new one, never part of it.

    Parameters
    ----------
    path
        The file to write.
    write
        Writes the content to the path it is given (the temporary file).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    _fsync_dir(path.parent)
    return path


def write_text(path: Path, text: str) -> None:
    """Write a text file with :func:`atomic_write`.

    Parameters
    ----------
    path
        The file.
    text
        Its content.
    """
    atomic_write(path, lambda p: p.write_text(text))


def _rows_frame(rows: list[dict], plan: Plan, by_id: dict[str, RunSpec], extra: dict):
    import pandas as pd

    recs = []
    for row in rows:
        spec = by_id[row["run_id"]]
        rec = {"run_id": row["run_id"], **spec.coords, "seed": spec.seed,
               "scenario_hash": spec.scenario_hash, "status": row.get("status", "error")}
        rec.update({k: v for k, v in row.items() if k not in rec})
        rec.update(extra)
        recs.append(rec)
    df = pd.DataFrame.from_records(recs)
    for c in STRING_COLUMNS + ("error",):
        if c not in df:
            df[c] = None
    for c in df.columns:
        if c in STRING_COLUMNS:
            df[c] = df[c].astype("str")
        elif c in plan.axes or c == "seed":
            continue
        elif df[c].dtype == object:
            try:
                df[c] = df[c].astype(float)
            except (TypeError, ValueError):
                df[c] = df[c].astype("str")
    return df


def _trajectory_dataset(block: dict):
    import numpy as np
    import xarray as xr

    n_robot = block["x"].shape[-1]
    return xr.Dataset(
        {
            "t": (("run", "sample"), block["t"], {"units": "s"}),
            "x": (("run", "sample", "robot"), block["x"], {"units": "m"}),
            "y": (("run", "sample", "robot"), block["y"], {"units": "m"}),
            "theta": (("run", "sample", "robot"), block["theta"], {"units": "rad"}),
            "potential": (("run", "sample"), block["potential"]),
            "shape_error": (("run", "sample"), block["shape_error"], {"units": "m"}),
            "status": (("run",), np.asarray(block["status"], dtype=str)),
        },
        coords={"run": np.asarray(block["run_id"], dtype=str),
                "robot": np.arange(1, n_robot + 1)},
    )


def write_part(out: Path, result: dict, plan: Plan, by_id: dict[str, RunSpec]) -> Path:
    """Write one finished task: its trajectories (if any) first, then its metrics part.

    Parameters
    ----------
    out
        The sweep's output folder.
    result
        What :func:`phalanx.studies.sweep.engine.run_task` returned.
    plan
        The sweep.
    by_id
        run_id -> :class:`~phalanx.studies.sweep.plan.RunSpec` of the plan's runs.

    Returns
    -------
    Path
        The metrics part written.
    """
    tid = result["task_id"]
    if result.get("trajectories"):
        tdir = out / "trajectories"
        tdir.mkdir(exist_ok=True)
        for k, block in enumerate(result["trajectories"]):
            name = f"batch-{tid}.nc" if len(result["trajectories"]) == 1 else f"batch-{tid}-{k}.nc"
            ds = _trajectory_dataset(block)
            atomic_write(tdir / name, lambda p, ds=ds: ds.to_netcdf(p, engine="h5netcdf"))
    extra = {
        "batch_id": tid,
        "batch_size": len(result["rows"]),
        "batch_wall_s": float(result["wall_s"]),
        "compile_s": float(result["compile_s"]),
        "worker": result["worker"],
    }
    df = _rows_frame(result["rows"], plan, by_id, extra)
    mdir = out / "metrics"
    mdir.mkdir(exist_ok=True)
    return atomic_write(mdir / f"part-{tid}.parquet", lambda p: df.to_parquet(p, index=False))


def manifest(plan: Plan, batch_size: int, extra: dict | None = None) -> dict:
    """The content of ``sweep.json``.

    Parameters
    ----------
    plan
        The sweep.
    batch_size
        Runs per task.
    extra
        More keys (``complete``).

    Returns
    -------
    dict
        Name, description, source, version, base hash, mode, axes (name, field, values),
        seeds, number of runs, batch size, shape group sizes, whether trajectories are kept.
    """
    from phalanx._version import __version__

    axes = []
    for a in plan.sweep.axes:
        axes.append({"name": a.label, "field": a.field, "values": plan.axis_values[a.label]})
    m = {
        "format_version": FORMAT_VERSION,
        "name": plan.sweep.name,
        "description": plan.sweep.description,
        "source": plan.source,
        "phalanx_version": __version__,
        "base_hash": plan.base_hash,
        "base_settings": plan.base_settings,
        "mode": plan.sweep.mode,
        "axes": axes,
        "seeds": plan.seeds,
        "n_runs": plan.size,
        "batch_size": batch_size,
        "groups": {g: len(v) for g, v in plan.groups.items()},
        "trajectories": plan.sweep.outputs.trajectories,
    }
    if extra:
        m.update(extra)
    return m


def write_manifest(out: Path, plan: Plan, batch_size: int, extra: dict | None = None) -> None:
    """Write ``sweep.json`` into the output folder.

    Parameters
    ----------
    out
        The sweep's output folder.
    plan, batch_size, extra
        As for :func:`manifest`.
    """
    write_text(out / "sweep.json", json.dumps(manifest(plan, batch_size, extra), indent=2) + "\n")


def write_plan(out: Path, plan: Plan) -> None:
    """Write ``plan.parquet``: run_id, axis coordinates, seed, shape group, scenario_hash,
    scenario_settings (JSON: where they differ from the manifest's ``base_settings``).

    Parameters
    ----------
    out
        The sweep's output folder.
    plan
        The sweep.
    """
    import pandas as pd

    df = pd.DataFrame.from_records(
        [{"run_id": r.run_id, **r.coords, "seed": r.seed, "group": r.group,
          "scenario_hash": r.scenario_hash, "scenario_settings": json.dumps(r.settings)}
         for r in plan.runs]
    )
    atomic_write(out / "plan.parquet", lambda p: df.to_parquet(p, index=False))


# --- Reading the folder -----------------------------------------------------------------


def part_files(out: Path) -> list[Path]:
    """The metrics parts of an output folder.

    Parameters
    ----------
    out
        The sweep's output folder.

    Returns
    -------
    list of Path
        ``metrics/part-*.parquet``, sorted.
    """
    return sorted((Path(out) / "metrics").glob("part-*.parquet"))


def read_manifest(out: Path) -> dict:
    """Read ``sweep.json`` of an output folder.

    Parameters
    ----------
    out
        The sweep's output folder.

    Returns
    -------
    dict
        The manifest (:func:`manifest`); a missing or unreadable one raises
        :class:`~phalanx.config.sweep.SweepError`.
    """
    p = Path(out) / "sweep.json"
    if not p.exists():
        raise SweepError(
            f"{out}: not a sweep output folder (no sweep.json): give the --out folder of "
            "phalanx sweep"
        )
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SweepError(
            f"{p}: unreadable manifest ({e.__class__.__name__}): rerun the sweep into a new folder"
        ) from None


def completed_runs(out: Path, *, repair: bool = False) -> dict[str, str]:
    """The runs an output folder's metrics parts hold.

    Parameters
    ----------
    out
        The sweep's output folder.
    repair
        Remove leftover temporary files, move unreadable parts to ``metrics/unreadable/``
        (their runs are run again) and drop trajectory files of tasks that have no metrics
        part.

    Returns
    -------
    dict
        run_id -> batch_id of every run in the parts.
    """
    import pyarrow.parquet as pq

    out = Path(out)
    done: dict[str, str] = {}
    if repair:
        for sub in ("metrics", "trajectories", "report", "."):
            for tmp in (out / sub).glob(".*.tmp"):
                tmp.unlink(missing_ok=True)
    parts = set()
    for p in part_files(out):
        try:
            ids = pq.read_table(p, columns=["run_id"]).column("run_id").to_pylist()
        except Exception:  # noqa: BLE001 - any reader failure means the part is unusable
            if not repair:
                raise SweepError(
                    f"{p}: unreadable metrics part: run phalanx sweep --resume to repair"
                ) from None
            bad = out / "metrics" / "unreadable"
            bad.mkdir(exist_ok=True)
            os.replace(p, bad / p.name)
            continue
        tid = p.stem.removeprefix("part-")
        parts.add(tid)
        for r in ids:
            if r in done:
                raise SweepError(
                    f"{out}: run {r} is in two parts ({done[r]}, {tid}): remove one of them"
                )
            done[r] = tid
    if repair and (out / "trajectories").is_dir():
        for f in (out / "trajectories").glob("batch-*.nc"):
            tid = f.stem.removeprefix("batch-").split("-")[0]
            if tid not in parts:
                f.unlink()
    return done


def ensure_folder(out: Path) -> Path:
    """Create a sweep's output folder (and its ``metrics/``) if missing; check it is writable.

    Parameters
    ----------
    out
        The folder.

    Returns
    -------
    Path
        ``out``; a file, or a folder that cannot be created or written, raises
        :class:`~phalanx.config.sweep.SweepError`.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out}: is a file: give a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics").mkdir(exist_ok=True)
    except OSError as e:
        raise SweepError(
            f"--out {out}: cannot create the folder ({e.strerror}): choose a writable path"
        ) from None
    if not os.access(out, os.W_OK):
        raise SweepError(f"--out {out}: the folder is not writable: choose a writable path")
    return out


def _discard_results(out: Path) -> None:
    """Remove what a sweep wrote into ``out`` (only its own files; for ``--overwrite``)."""
    for pattern in ("metrics/part-*.parquet", "metrics/unreadable/part-*.parquet",
                    "trajectories/batch-*.nc", "report/summary.*", "report/*.png",
                    "sweep.json", "plan.parquet", "sweep.toml", "**/.*.tmp"):
        for f in out.glob(pattern):
            if f.is_file():
                f.unlink()


def part_hashes(out: Path) -> dict[str, str | None]:
    """run_id -> scenario_hash of every run in an output folder's metrics parts.

    Parameters
    ----------
    out
        The sweep's output folder (after :func:`completed_runs` with ``repair``).

    Returns
    -------
    dict
        The hash each run was computed with (None in a part written before run
        identities, :data:`FORMAT_VERSION` 1).
    """
    import pyarrow.parquet as pq

    found: dict[str, str | None] = {}
    for p in part_files(out):
        cols = pq.read_schema(p).names
        table = pq.read_table(p, columns=[c for c in ("run_id", "scenario_hash") if c in cols])
        ids = table.column("run_id").to_pylist()
        hashes = (table.column("scenario_hash").to_pylist() if "scenario_hash" in cols
                  else [None] * len(ids))
        found.update(zip(ids, hashes, strict=True))
    return found


def _refuse_resume(out: Path, why: str) -> SweepError:
    return SweepError(
        f"--out {out}: {why}: --resume continues only the same sweep; give a new --out, "
        "or --overwrite to discard its results"
    )


def _where(spec: RunSpec) -> str:
    return ", ".join(f"{k} = {v!r}" for k, v in [*spec.coords.items(), ("seed", spec.seed)])


def check_resume(out: Path, plan: Plan, done: dict[str, str]) -> None:
    """Check that ``plan`` is the sweep whose runs ``out`` holds (for ``--resume``).

    The same axis names and mode, the same runs (run ids) as the folder's ``plan.parquet``,
    and each run with the same ``scenario_hash`` (:func:`~phalanx.studies.sweep.plan.
    resolved_settings`) as there and as in the metrics parts: a changed setting, an extra
    or missing seed or value, or a renamed axis is refused in one line that says how many
    runs changed and the first setting that differs.

    Parameters
    ----------
    out
        The sweep's output folder.
    plan
        The sweep to continue.
    done
        The runs done (:func:`completed_runs`).
    """
    import pandas as pd

    if not done:
        return  # nothing computed: the folder is simply reused
    man = read_manifest(out)
    old_axes = [a.get("name") for a in man.get("axes", [])]
    if old_axes != plan.axes or man.get("mode", "grid") != plan.sweep.mode:
        def show(axes, mode):
            return (", ".join(f"'{a}'" for a in axes) or "none") + f" ({mode})"

        raise _refuse_resume(
            out, f"its sweep's axes are {show(old_axes, man.get('mode', 'grid'))}, "
            f"{plan.source} has {show(plan.axes, plan.sweep.mode)}"
        )
    hashes = part_hashes(out)
    ppath = out / "plan.parquet"
    cols = []
    if ppath.exists():
        import pyarrow.parquet as pq

        cols = pq.read_schema(ppath).names
    if None in hashes.values() or "scenario_hash" not in cols:
        raise _refuse_resume(
            out, "it was written by an older phalanx, without run identities, so a changed "
            "setting cannot be told"
        )
    old = pd.read_parquet(ppath, columns=["run_id", "scenario_hash", "scenario_settings"])
    old_hash = dict(zip(old["run_id"], old["scenario_hash"], strict=True))
    added = [r for r in plan.runs if r.run_id not in old_hash]
    ids = {r.run_id for r in plan.runs}
    removed = [r for r in old_hash if r not in ids]
    if added or removed:
        first = f"first new: {_where(added[0])}" if added else "none new"
        raise _refuse_resume(
            out, f"{plan.source} has {len(added)} runs that its sweep has not ({first}) and "
            f"lacks {len(removed)} of its {len(old_hash)} runs (the seeds or axis values "
            "changed)"
        )
    for rid, h in hashes.items():
        if old_hash.get(rid) != h:
            raise SweepError(
                f"--out {out}: run {rid} of its metrics is not in its plan.parquet as "
                "computed (two sweeps wrote into it?): give a new --out, or --overwrite"
            )
    changed = [r for r in plan.runs if old_hash[r.run_id] != r.scenario_hash]
    if changed:
        first = changed[0]
        row = old.set_index("run_id").loc[first.run_id]
        was = apply_settings(man.get("base_settings") or {}, json.loads(row["scenario_settings"]))
        diff = first_difference(was, plan.run_settings(first)) or "its scenario hash"
        n_done = sum(1 for r in changed if r.run_id in done)
        raise _refuse_resume(
            out, f"{len(changed)} of its {len(old_hash)} runs ({n_done} of them done) have "
            f"other settings in {plan.source} (first: {_where(first)}: {diff})"
        )


def prepare_output(out: Path, plan: Plan, *, resume: bool,
                   overwrite: bool = False) -> dict[str, str]:
    """Check and prepare an output folder for a sweep (hold its lock: :func:`lock_output`).

    Parameters
    ----------
    out
        The folder (created if missing).
    plan
        The sweep to run into it.
    resume
        Continue the sweep the folder holds (:func:`check_resume`); without it, a folder
        with results is an error.
    overwrite
        Discard the results the folder holds (only the files a sweep writes) and start
        afresh.

    Returns
    -------
    dict
        run_id -> batch_id of the runs already done (empty unless resuming); a folder of
        another sweep raises :class:`~phalanx.config.sweep.SweepError`.
    """
    if resume and overwrite:
        raise SweepError("--resume and --overwrite: give one of them")
    out = ensure_folder(out)
    if overwrite:
        _discard_results(out)
    has_parts = bool(part_files(out))
    if has_parts and not resume:
        raise SweepError(
            f"--out {out}: already holds results of a sweep: add --resume to continue it, "
            "--overwrite to discard them, or give another --out"
        )
    done: dict[str, str] = {}
    if resume:
        done = completed_runs(out, repair=True)
        check_resume(out, plan, done)
    return done


# --- One writer at a time -----------------------------------------------------------------


def _process_start(pid: int) -> float | None:
    """When process ``pid`` started [Unix time] (Linux /proc; None: unknown)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        ticks = int(stat.rsplit(")", 1)[1].split()[19])
        boot = next(float(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines()
                    if line.startswith("btime"))
        return boot + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return None


def _pid_state(pid: int) -> str:
    """'alive', 'zombie' or 'gone'."""
    if pid == os.getpid():
        return "alive"
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return "gone"
    except PermissionError:
        return "alive"  # another user's
    except (OSError, OverflowError, ValueError):
        return "gone"
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        return "zombie" if state in ("Z", "X") else "alive"
    except (OSError, IndexError):
        return "alive"


def lock_holder_alive(info: dict) -> bool | None:
    """Whether the process a lock file names still runs.

    Parameters
    ----------
    info
        The lock file's content (:func:`lock_output`).

    Returns
    -------
    bool or None
        True: it runs (on this host); False: it is gone (no such process, a zombie, or a
        process of that pid started after the lock); None: it is on another host, so
        unknown.
    """
    if info.get("host") != socket.gethostname():
        return None
    try:
        pid = int(info["pid"])
    except (KeyError, TypeError, ValueError):
        return False
    if _pid_state(pid) != "alive":
        return False
    started = _process_start(pid)
    try:
        locked = float(info.get("started", 0))
    except (TypeError, ValueError):
        locked = 0.0
    return not (started is not None and locked and started > locked + 2.0)  # pid reused


@dataclass
class OutputLock:
    """The lock a sweep holds on its output folder (:func:`lock_output`).

    path: the lock file; info: what it records; took_over: the content of a stale lock
    it replaced (None: there was none).
    """

    path: Path
    info: dict
    took_over: dict | None = None

    def release(self) -> None:
        """Remove the lock file, if it is still this one."""
        try:
            if json.loads(self.path.read_text()).get("token") == self.info["token"]:
                self.path.unlink()
        except (OSError, ValueError, AttributeError):
            pass

    def __enter__(self) -> OutputLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _read_lock(path: Path) -> dict | None:
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) else None


def _create_lock(path: Path, text: str) -> bool:
    """Create the lock file with its whole content at once; False if it exists."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        tmp.write_text(text)
        try:
            os.link(tmp, path)  # atomic, and the file is whole when it appears
            return True
        except FileExistsError:
            return False
        except OSError:  # no hard links here: create it exclusively instead
            try:
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                return False
            with os.fdopen(fd, "w") as f:
                f.write(text)
            return True
    finally:
        tmp.unlink(missing_ok=True)


def _take_over(path: Path, stale: dict | None) -> None:
    """Remove a stale lock, if it is still the one judged stale (one taker at a time)."""
    try:
        import fcntl
    except ImportError:  # no flock: remove it as it is
        fcntl = None
    guard = path.with_name(f".{path.name}.guard")
    with open(guard, "a") as g:
        if fcntl is not None:
            fcntl.flock(g, fcntl.LOCK_EX)
        try:
            if _read_lock(path) == stale:
                path.unlink()
        except FileNotFoundError:
            pass


def lock_output(out: Path, *, wait_unreadable_s: float = 5.0) -> OutputLock:
    """Take the exclusive lock of a sweep's output folder: ``OUT/sweep.lock``.

    The lock file records the pid, host and start time of the sweep (and its command line);
    it is created whole and at once (a hard link), so of two sweeps started together one
    gets it. A lock held by a running process, or by one on another host (which cannot be
    checked), refuses the second sweep in one line; a lock whose process is gone (no such
    pid, a zombie, or a pid reused since) is taken over.

    Parameters
    ----------
    out
        The folder (it must exist: :func:`ensure_folder`).
    wait_unreadable_s
        A lock file that cannot be read (e.g. edited by hand) is taken over once it is
        older than this [s].

    Returns
    -------
    OutputLock
        The lock; release it with :meth:`OutputLock.release` (or use it in ``with``).
    """
    out = Path(out)
    path = out / LOCK_NAME
    now = time.time()
    info = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": now,
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(now)),
        "command": " ".join(sys.argv)[:300],
        "token": uuid.uuid4().hex,
    }
    text = json.dumps(info, indent=2) + "\n"
    took_over = None
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        try:
            if _create_lock(path, text):
                return OutputLock(path, info, took_over)
        except OSError as e:
            raise SweepError(
                f"--out {out}: cannot create its lock file ({e.strerror}): choose a writable "
                "path"
            ) from None
        try:
            holder = _read_lock(path)
            age = time.time() - path.stat().st_mtime
        except FileNotFoundError:
            continue  # released meanwhile: try again
        if holder is None:
            if age < wait_unreadable_s:
                time.sleep(0.2)
                continue
            _take_over(path, None)
            took_over = {}
            continue
        alive = lock_holder_alive(holder)
        if alive is False:
            _take_over(path, holder)
            took_over = holder
            continue
        who = (f"pid {holder.get('pid')} on {holder.get('host')}, since "
               f"{holder.get('started_utc', '?')}")
        hint = "" if alive else f"; if it is no longer running, remove {path}"
        raise SweepError(
            f"--out {out}: another sweep is writing into it ({who}): wait for it to end, or "
            f"give another --out{hint}"
        )
    raise SweepError(f"--out {out}: cannot take its lock {path}: remove it if no sweep runs")


def load_sweep(out: str | Path, kind: Literal["pandas", "xarray"] = "pandas"):
    """A sweep's results in one object.

    Parameters
    ----------
    out
        The sweep's output folder.
    kind
        ``"pandas"``: a DataFrame, a row per run in plan order; ``"xarray"``: a Dataset
        with the axes and ``seed`` as dimensions (``run`` for a zip sweep), one variable
        per column.

    Returns
    -------
    pandas.DataFrame or xarray.Dataset
        The finished runs (an unfinished sweep gives the runs done so far).
    """
    import pandas as pd

    out = Path(out)
    if not out.is_dir():
        raise SweepError(f"{out}: no such folder: give the --out folder of phalanx sweep")
    if not (out / "metrics").is_dir():
        raise SweepError(
            f"{out}: not a sweep output folder (no metrics/): give the --out folder of "
            "phalanx sweep"
        )
    parts = []
    for p in part_files(out):
        try:
            parts.append(pd.read_parquet(p))
        except Exception as e:  # noqa: BLE001
            raise SweepError(
                f"{p}: unreadable metrics part ({e.__class__.__name__}): run phalanx sweep "
                "--resume to repair"
            ) from None
    if parts:
        df = pd.concat(parts, ignore_index=True)
    else:
        df = pd.DataFrame({"run_id": pd.Series([], dtype="str"),
                           "status": pd.Series([], dtype="str")})
    if len(df) and not df["run_id"].is_unique:
        n = int(df["run_id"].duplicated().sum())
        raise SweepError(
            f"{out}: {n} runs are in two metrics parts (two sweeps wrote into it?): rerun the "
            "sweep with --overwrite, or into a new folder"
        )
    if (out / "plan.parquet").exists() and len(df):
        import pyarrow.parquet as pq

        cols = [c for c in ("run_id", "scenario_hash")
                if c in pq.read_schema(out / "plan.parquet").names]
        planned = pd.read_parquet(out / "plan.parquet", columns=cols)
        order = planned["run_id"]
        known = dict(zip(order, planned.get("scenario_hash", order), strict=True))
        if "scenario_hash" in planned and "scenario_hash" in df:
            stray = int((df["run_id"].map(known) != df["scenario_hash"]).sum())
        else:
            stray = int((~df["run_id"].isin(known)).sum())
        if stray:
            raise SweepError(
                f"{out}: {stray} of its {len(df)} runs are not in its plan.parquet as computed "
                "(two sweeps wrote into it?): rerun the sweep with --overwrite, or into a new "
                "folder"
            )
        rank = {r: i for i, r in enumerate(order)}
        df = df.assign(_rank=df["run_id"].map(rank)).sort_values("_rank", kind="stable")
        df = df.drop(columns="_rank").reset_index(drop=True)
    if kind == "pandas":
        return df
    if kind != "xarray":
        raise SweepError(f"kind = {kind!r}: use 'pandas' or 'xarray'")
    man = read_manifest(out)
    axes = [a["name"] for a in man.get("axes", [])]
    if man.get("mode") == "zip" or not axes:
        if not axes:
            return df.set_index("seed").to_xarray()
        return df.rename_axis("run").to_xarray().set_coords([*axes, "run_id"])
    return df.set_index([*axes, "seed"]).to_xarray()
