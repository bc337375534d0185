"""``phalanx sweep`` and ``phalanx sweep-report``: studies over seeds, noise, faults and gains.

Heavy modules (JAX, dask, pandas, matplotlib) are imported inside the commands.

Test hooks (environment variables read here, for tests only; the library takes them as
:class:`phalanx.studies.sweep.engine.SweepHooks`): ``PHALANX_SWEEP_TEST_PAUSE_AFTER_PARTS=k``
makes the sweep print ``phalanx-test-hook: paused after k parts`` on stderr after writing k
parts and then sleep forever (to be killed); ``PHALANX_SWEEP_TEST_KILL_WORKER_ONCE=PATH``
makes the first task that finds no file at PATH create it and SIGKILL its own worker process.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated

import typer

from phalanx.errors import PhalanxError

#: the metrics of every run, the values of ``sweep-report --metric`` (listed in its help)
REPORT_METRICS = (
    "shape_error", "final_potential", "settling_time_s", "min_distance", "peak_force",
    "peak_torque", "control_effort", "centroid_drift", "collisions", "min_clearance",
    "peak_wheel_speed_ratio", "peak_wheel_torque_ratio", "safety_infeasible_steps", "wall_time_s",
)
HOOK_PAUSE = "PHALANX_SWEEP_TEST_PAUSE_AFTER_PARTS"
HOOK_KILL = "PHALANX_SWEEP_TEST_KILL_WORKER_ONCE"


class HookError(PhalanxError):
    """A test hook variable with a value that cannot be used."""


def hooks_from_env(environ: Mapping[str, str] | None = None):
    """The sweep's test hooks, from the environment.

    Parameters
    ----------
    environ
        The environment to read (default: :data:`os.environ`).

    Returns
    -------
    phalanx.studies.sweep.engine.SweepHooks
        The hooks the variables ask for (none when they are unset or empty).
    """
    from phalanx.studies.sweep.engine import SweepHooks

    env = os.environ if environ is None else environ
    raw = env.get(HOOK_PAUSE, "0") or "0"
    try:
        pause = int(raw)
    except ValueError:
        raise HookError(
            f"{HOOK_PAUSE}={raw!r}: give a whole number of parts, or unset it"
        ) from None
    return SweepHooks(pause_after_parts=pause, kill_worker_once=env.get(HOOK_KILL) or None)


def register(app: typer.Typer) -> None:
    """Add ``sweep`` and ``sweep-report`` to the command line ``app``."""
    app.command("sweep")(sweep)
    app.command("sweep-report")(sweep_report)


def sweep(
    sweep_file: Annotated[Path, typer.Argument(metavar="SWEEP.toml", help="Sweep TOML file.")],
    out: Annotated[Path | None, typer.Option(
        "--out", "-o", help="Output folder (default: runs/<sweep name>).")] = None,
    scheduler: Annotated[str | None, typer.Option(
        "--scheduler",
        help="Address of a running dask scheduler, tcp://HOST:PORT (default: a local cluster).",
    )] = None,
    workers: Annotated[int | None, typer.Option(
        "--workers", "-w",
        help="Worker processes of the local cluster (default: one per core).")] = None,
    batch_size: Annotated[int | None, typer.Option(
        "--batch-size", "-b",
        help="Runs per task (default: the file's batch_size, else chosen).")] = None,
    resume: Annotated[bool, typer.Option(
        "--resume",
        help="Continue the sweep in OUT: skip the runs done (the same sweep file only).",
    )] = False,
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="Discard the results in OUT and start afresh.")] = False,
    dry_run: Annotated[bool, typer.Option(
        "--dry-run", help="Validate and print the plan; run nothing.")] = False,
    no_report: Annotated[bool, typer.Option(
        "--no-report", help="Do not write the report at the end.")] = False,
    compile_cache: Annotated[str, typer.Option(
        "--compile-cache",
        help="Folder of JAX's persistent compilation cache on the workers ('none': off).",
    )] = "~/.cache/phalanx/jax",
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
):
    """Run a sweep: many variants of a scenario in batches on dask; a metrics table in OUT.

    OUT gets sweep.json, plan.parquet, metrics/part-*.parquet (a row per run), optional
    trajectories/*.nc and report/ (summary table and plots). One sweep at a time writes
    into OUT (it holds OUT/sweep.lock); --resume refuses a sweep file whose runs changed.
    """
    from phalanx.cli.app import require_extra

    require_extra("phalanx sweep", "distributed", "pyarrow")
    from phalanx.studies.sweep import load_sweep_file, make_tasks, run_sweep

    hooks = hooks_from_env()  # the environment is read here, once, at the command's start
    if resume and overwrite:
        from phalanx.studies.sweep import SweepError

        raise SweepError("--resume and --overwrite: give one of them")
    plan = load_sweep_file(sweep_file)  # every variant validated before anything runs
    if dry_run:
        bs = (batch_size or plan.sweep.batch_size
              or plan.auto_batch_size(workers or os.cpu_count() or 1))
        tasks = make_tasks(plan, bs)
        typer.echo(
            f"{sweep_file}: ok ({plan.sweep.name}: {plan.size} runs = "
            + " x ".join(f"{len(v)} {k}" for k, v in plan.axis_values.items())
            + (" x " if plan.axis_values else "")
            + f"{len(plan.seeds)} seeds; {len(plan.groups)} shape group(s); "
            f"{len(tasks)} tasks of up to {bs} runs)"
        )
        return
    target = out or Path("runs") / plan.sweep.name
    cache = None if compile_cache.lower() in ("none", "off", "") else compile_cache
    if cache is None:
        from phalanx.cli import compile_cache as cc

        cc.keep_from_children()
    outcome = run_sweep(
        plan, target, scheduler=scheduler, workers=workers, batch_size=batch_size, resume=resume,
        overwrite=overwrite, quiet=quiet, report=False if no_report else None, cache_dir=cache,
        hooks=hooks,
    )
    if outcome.failed_tasks:
        typer.echo(
            f"error: {len(outcome.failed_tasks)} tasks failed for good "
            f"(first: {outcome.failed_tasks[0]}); "
            f"run again with --resume --out {target} to retry their runs",
            err=True,
        )
        raise typer.Exit(3)
    if not quiet and outcome.report:
        typer.echo(f"report: {target / 'report'}", err=True)


def sweep_report(
    folder: Annotated[Path, typer.Argument(metavar="DIR", help="Output folder of phalanx sweep.")],
    metric: Annotated[str, typer.Option(
        "--metric", "-m", metavar="METRIC",
        help="Metric to plot against the axes: " + ", ".join(REPORT_METRICS)
        + " (or any other column of the results).")] = "shape_error",
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
):
    """Write a sweep's summary table and plots into DIR/report.

    With the default metric the table is DIR/report/summary.md; with another, it goes to
    DIR/report/summary_METRIC.md beside it (summary.md is kept), and the plots to
    METRIC_vs_AXIS.png.
    """
    from phalanx.cli.app import require_extra

    require_extra("phalanx sweep-report", "pyarrow")
    from phalanx.studies.sweep.report import summary_path, write_report

    files = write_report(folder, metric=metric)
    if not quiet:
        typer.echo(summary_path(folder, metric).read_text())
        typer.echo(f"wrote {len(files)} files in {folder / 'report'}", err=True)
