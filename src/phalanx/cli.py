"""The ``phalanx`` command line: run, validate, reproduce (and more, see ``phalanx --help``).

Every error a user can cause prints one line on stderr and exits with code 2; ``--debug``
shows the traceback. A run that diverges writes everything computed up to the divergence
and exits with code 3.
"""

from __future__ import annotations

import json
import os
import sys
import time
from importlib import resources
from pathlib import Path
from typing import Annotated

import typer

from .errors import PhalanxError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Formation control of swarms of nonholonomic differential-drive robots "
    "(Ranjbarsahraei, Roopaei, Khosravi 2011, and baselines).",
    pretty_exceptions_enable=False,
)
STATE = {"debug": False}
EXIT_USER, EXIT_DIVERGED = 2, 3


class UsageError(PhalanxError):
    pass


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks of errors.")] = False,
):
    STATE["debug"] = debug


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def _out_dir(out: Path) -> Path:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out {out}: cannot create the folder ({e.strerror}): choose a writable path")
    if not os.access(out, os.W_OK):
        raise UsageError(f"--out {out}: the folder is not writable: choose a writable path")
    return out


def _say(msg: str, quiet: bool):
    if not quiet:
        typer.echo(msg, err=True)


def run_to_folder(scenario, out: Path, *, quiet: bool = True, fmt: str = "png") -> dict:
    """Run one scenario and write result.nc, metrics.json and figures into out."""
    from . import runner
    from .plotting import write_run_figures

    result = runner.run(scenario)
    result.save(out / "result.nc")
    result.write_metrics(out / "metrics.json")
    if scenario.outputs.plots:
        write_run_figures(result.dataset, out, fmt)
    return result.metrics


def _report_divergence(metrics: dict, name: str) -> None:
    d = metrics["divergence"]
    typer.echo(
        f"error: {name} diverged at t = {d['time_s']:.4g} s, robot {d['robot']} ({d['cause']}): "
        f"{d['advice']}; the trajectory up to then is written",
        err=True,
    )


@app.command()
def run(
    scenario: Annotated[Path, typer.Argument(help="Scenario TOML file.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path("out"),
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the metrics as JSON on stdout.")] = False,
):
    """Run a scenario: writes result.nc, metrics.json, trajectory.png, potential.png into OUT."""
    from .scenario import load_scenario

    s = load_scenario(scenario)
    out = _out_dir(out)
    _enable_x64()
    _say(f"running {s.name} ({s.robots.count} robots, {s.simulation.duration:g} s, {s.simulation.loop} loop)", quiet)
    metrics = run_to_folder(s, out, quiet=quiet)
    if as_json:
        typer.echo(json.dumps(_json_safe(metrics)))
    elif not quiet:
        _print_metrics(metrics)
        typer.echo(f"wrote {out}/result.nc, metrics.json and figures", err=True)
    if metrics.get("diverged"):
        _report_divergence(metrics, s.name)
        raise typer.Exit(EXIT_DIVERGED)


def _json_safe(m):
    from .results import _clean

    return _clean(m)


def _print_metrics(m: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title="metrics", show_header=True)
    t.add_column("metric")
    t.add_column("value", justify="right")
    for k, v in m.items():
        if isinstance(v, dict):
            continue
        t.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    Console(stderr=True).print(t)


@app.command()
def validate(scenario: Annotated[Path, typer.Argument(help="Scenario TOML file.")]):
    """Check a scenario file without running it."""
    from .scenario import load_scenario

    s = load_scenario(scenario)
    typer.echo(f"{scenario}: ok ({s.name}: {s.robots.count} robots, {s.formation.shape}, "
               f"{s.controller_config().kind}, {s.simulation.loop} loop, {s.simulation.n_steps} steps)")


def paper_examples_dir() -> Path:
    """examples/paper of the working folder if present, else the copy shipped in the package."""
    local = Path("examples/paper")
    if local.is_dir() and any(local.glob("*.toml")):
        return local
    return Path(str(resources.files("phalanx") / "paper_examples"))


SUMMARY_KEYS = (
    "final_potential", "settling_time_s", "shape_error", "min_distance", "peak_force",
    "peak_torque", "hinf_ratio", "wall_time_s", "diverged",
)


@app.command()
def reproduce(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path("reproduce"),
    examples: Annotated[Path | None, typer.Option(help="Folder of scenario files (default: the paper's examples).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
):
    """Run every example of the paper and write figures and a summary table (Markdown, JSON)."""
    from .scenario import load_scenario

    folder = examples or paper_examples_dir()
    files = sorted(Path(folder).glob("*.toml"))
    if not files:
        raise UsageError(f"--examples {folder}: no .toml scenario files there")
    scenarios = [load_scenario(f) for f in files]  # validate all before running any
    out = _out_dir(out)
    _enable_x64()
    rows = {}
    t0 = time.perf_counter()
    for s in scenarios:
        _say(f"running {s.name} ...", quiet)
        sub = _out_dir(out / s.name)
        m = run_to_folder(s, sub, quiet=quiet)
        rows[s.name] = {k: m.get(k) for k in SUMMARY_KEYS} | {"paper_figure": s.paper_figure}
        if m.get("diverged"):
            _report_divergence(m, s.name)
    write_summary(rows, out)
    _say(f"wrote {out}/summary.md and summary.json ({time.perf_counter() - t0:.1f} s)", quiet)
    if not quiet:
        typer.echo((out / "summary.md").read_text())
    if any(r["diverged"] for r in rows.values()):
        raise typer.Exit(EXIT_DIVERGED)


def write_summary(rows: dict, out: Path) -> None:
    (out / "summary.json").write_text(json.dumps(_json_safe(rows), indent=2) + "\n")
    cols = ["example", "paper figure", *SUMMARY_KEYS]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for name, r in rows.items():
        cells = [name, r.get("paper_figure") or ""]
        for k in SUMMARY_KEYS:
            v = r.get(k)
            cells.append("" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v)))
        lines.append("| " + " | ".join(cells) + " |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")


def _register_commands() -> None:
    """Add the commands of every module in :mod:`phalanx.commands`."""
    import importlib
    import pkgutil

    from . import commands

    for mod in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        importlib.import_module(f"{commands.__name__}.{mod.name}").register(app)


_register_commands()


def main() -> None:
    """Console entry point: user errors as one line, exit code 2."""
    debug = "--debug" in sys.argv[1:]
    try:
        rc = app(standalone_mode=False)
        if isinstance(rc, int) and rc:
            sys.exit(rc)
    except PhalanxError as e:
        if debug:
            raise
        typer.echo(f"error: {e}", err=True)
        sys.exit(EXIT_USER)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except typer.Abort:
        typer.echo("aborted", err=True)
        sys.exit(130)
    except Exception as e:  # click usage errors
        import click

        if isinstance(e, click.exceptions.ClickException):
            if debug:
                raise
            e.show()
            sys.exit(EXIT_USER)
        if isinstance(e, OSError) and not debug:
            typer.echo(f"error: {e.strerror or e}: {getattr(e, 'filename', '') or ''}", err=True)
            sys.exit(EXIT_USER)
        raise


if __name__ == "__main__":
    main()
