"""The sweep output folder: Parquet metrics parts, the manifest, trajectories, and loading.

Layout (only the driver writes; every file is written to a hidden temporary name and
renamed into place, so a killed sweep leaves no partial file)::

    DIR/sweep.toml                    the sweep file as given
    DIR/sweep.json                    manifest: name, axes, seeds, batch size, base hash, counts
    DIR/plan.parquet                  one row per planned run: run_id, axis coordinates, seed
    DIR/metrics/part-<task>.parquet   the metrics table, one part per finished task
    DIR/trajectories/batch-<task>.nc  downsampled trajectories (``[outputs] trajectories``)
    DIR/report/                       summary table and plots (:mod:`phalanx.studies.sweep.report`)

A row per run: ``run_id`` (a hash of the axis values and the seed), the axis coordinates,
``seed``, ``status`` (``ok``, ``non-finite state``, ``state out of bound`` or ``error``),
every metric of :mod:`phalanx.analysis.metrics` (``divergence`` flattened to
``divergence_*``), ``wall_time_s`` (the task's wall time, compilation included, over its
runs) and the task's ``batch_id``, ``batch_size``, ``batch_wall_s``, ``compile_s``,
``worker``. :func:`load_sweep` reads it as one pandas DataFrame or xarray Dataset;
:func:`completed_runs` says which runs a resumed sweep can skip.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Literal

from phalanx.config.sweep import SweepError
from phalanx.studies.sweep.plan import Plan, RunSpec

FORMAT_VERSION = 1
"""The version of the folder's layout, in the manifest."""
DIVERGED = ("non-finite state", "state out of bound")
"""The statuses of runs that diverged."""
STRING_COLUMNS = ("run_id", "status", "error", "divergence_cause", "batch_id", "worker")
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
               "status": row.get("status", "error")}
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
    """Write ``plan.parquet``: run_id, axis coordinates, seed and shape group of every run.

    Parameters
    ----------
    out
        The sweep's output folder.
    plan
        The sweep.
    """
    import pandas as pd

    df = pd.DataFrame.from_records(
        [{"run_id": r.run_id, **r.coords, "seed": r.seed, "group": r.group} for r in plan.runs]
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


def prepare_output(out: Path, plan: Plan, *, resume: bool) -> dict[str, str]:
    """Check and prepare an output folder for a sweep.

    Parameters
    ----------
    out
        The folder (created if missing).
    plan
        The sweep to run into it.
    resume
        Continue the sweep the folder holds; without it, a folder with results is an error.

    Returns
    -------
    dict
        run_id -> batch_id of the runs already done (empty unless resuming); a folder of
        another sweep raises :class:`~phalanx.config.sweep.SweepError`.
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
    has_parts = bool(part_files(out))
    if has_parts and not resume:
        raise SweepError(
            f"--out {out}: already holds results of a sweep: add --resume to continue it, "
            "or give another --out"
        )
    done: dict[str, str] = {}
    if resume and (out / "sweep.json").exists():
        old = read_manifest(out)
        if old.get("base_hash") != plan.base_hash:
            raise SweepError(
                f"--out {out}: its sweep has another base scenario (or seed fields) than "
                f"{plan.source}: resume with the same sweep file, or give another --out"
            )
        done = completed_runs(out, repair=True)
        ids = {r.run_id for r in plan.runs}
        extra = [r for r in done if r not in ids]
        if extra:
            raise SweepError(
                f"--out {out}: holds {len(extra)} runs that {plan.source} does not define "
                "(its axes or seeds changed): resume with the same sweep file, or give "
                "another --out"
            )
    elif resume:
        done = completed_runs(out, repair=True)
    return done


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
    if (out / "plan.parquet").exists() and len(df):
        order = pd.read_parquet(out / "plan.parquet", columns=["run_id"])["run_id"]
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
