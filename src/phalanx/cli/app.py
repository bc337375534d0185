"""The ``phalanx`` command line: run, validate, reproduce, plot, animate (and more, see
``phalanx --help``).

Every error a user can cause prints one line on stderr and exits with code 2; ``--debug``
(anywhere on the command line) shows the traceback. A run that diverges writes everything
computed up to the divergence and exits with code 3. On a terminal, long runs show a
progress bar on stderr (never with ``--quiet`` or ``--json``); ``--json`` prints only JSON
on stdout.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from importlib import resources
from pathlib import Path
from typing import Annotated

import typer

from phalanx.errors import PhalanxError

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
    STATE["debug"] = STATE["debug"] or debug
    from phalanx.cli import compile_cache

    compile_cache.enable()  # before anything compiles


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


def show_progress(quiet: bool = False, as_json: bool = False) -> bool:
    """Progress bars only for a person at a terminal: not with --quiet or --json, not when
    stderr is a file or a pipe (tests, scripts, CI), not with TERM=dumb."""
    if quiet or as_json or os.environ.get("TERM") == "dumb":
        return False
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def _import_outputs(outputs, draw: bool = True, netcdf: bool = True) -> None:
    """Import what writing a run's outputs needs (draw: the figures; netcdf: result.nc)."""
    try:
        from phalanx.io import results  # noqa: F401 - xarray
        from phalanx.io.results import _import_netcdf_writer

        if netcdf:
            _import_netcdf_writer()
        if draw and (outputs.plots or outputs.report or outputs.animation):
            from phalanx.io import plotting

            plotting.warm_up()
        if draw and (outputs.animation or outputs.report):
            from phalanx.io import animation  # noqa: F401
        if outputs.report:
            from phalanx.io import report  # noqa: F401
    except Exception:  # noqa: BLE001 - imported again (and reported) where they are used
        pass


def run_to_folder(scenario, out: Path, *, quiet: bool = True, fmt: str = "png", on_progress=None,
                  source: str | None = None, artifacts: dict | None = None, on_stage=None,
                  pool=None) -> dict:
    """Run one scenario and write result.nc, metrics.json, figures (``scenario.outputs.plots``),
    animation.gif (``outputs.animation``) and report.html (``outputs.report``) into out.

    on_progress(t_sim, steps, wall): called as the simulation advances (see
    :mod:`phalanx.cli.progress`); on_stage(text): told what is being written after it.
    artifacts: a dict that receives the result, the figure paths and the report's
    animation, for a report over several runs. pool: a
    :class:`phalanx.cli.render_worker.RenderPool` whose helper processes draw the figures
    (the same files). Returns the metrics.
    """
    from phalanx import runner
    from phalanx.cli.render_worker import output_pieces, write_piece
    from phalanx.config.scenario import build

    # the output modules (xarray, h5netcdf; matplotlib where this process draws) import
    # while XLA compiles the run, which releases the interpreter. This thread imports
    # nothing until that thread is done: two threads importing one package at once can
    # fail on the package's own import cycles.
    draw = pool is None or pool.draws_locally
    built = build(scenario)
    warm = threading.Thread(target=_import_outputs, args=(scenario.outputs, draw, pool is None),
                            daemon=True)
    warm.start()
    if on_progress is None:
        traj, wall = runner.simulate_built(built)
    else:
        from phalanx.cli.progress import simulate_chunked

        traj, wall = simulate_chunked(built, on_progress)
    warm.join()
    result = runner.result_of(built, traj, wall)
    stage = on_stage or (lambda text: None)
    pieces = ["netcdf", *output_pieces(scenario.outputs)]
    local = pieces if pool is None else pool.submit(result, pieces, out, fmt)
    stage("writing result.nc and figures")
    result.write_metrics(out / "metrics.json")
    done = {}
    try:
        for piece in local:  # result.nc first, when it is this process's
            if piece == "animation":
                stage("writing animation.gif")
            done[piece] = write_piece(result, piece, out, fmt)
    finally:  # also when a figure failed here: the helpers' files, and the data, are kept
        if pool is not None:
            done.update(pool.collect())
        if "netcdf" not in done:
            done["netcdf"] = write_piece(result, "netcdf", out, fmt)
    for piece in pieces:  # whatever the helpers did not deliver
        if piece not in done:
            done[piece] = write_piece(result, piece, out, fmt)
    figures = None
    if scenario.outputs.plots:
        figures = {p.split(":", 1)[1]: done[p] for p in pieces
                   if p.startswith("figure:") and done[p] is not None}
    anim = None
    if scenario.outputs.report:
        from phalanx.io.report import write_report

        stage("writing report.html")
        anim = done["report_animation"]
        write_report(result, out, figures=figures, animation=anim, source=source)
    if artifacts is not None:
        artifacts.update(result=result, figures=figures, animation=anim, source=source)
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
    as_json: Annotated[bool, typer.Option("--json", help="Print the metrics as JSON on stdout (and nothing else).")] = False,
):
    """Run a scenario; write result.nc, metrics.json, figures and report.html into OUT.

    The figures are trajectory.png, potential.png, shape_error.png, distances.png,
    inputs.png, speeds.png and controller.png; animation.gif too when the scenario's
    [outputs] asks for it. Exit code 3 if the run diverges (what was computed is written).
    """
    from phalanx.cli.render_worker import RenderPool
    from phalanx.config.scenario import load_scenario

    STATE["fast_exit"] = True  # see console()
    pool = RenderPool.start()  # first: the helpers import matplotlib while this process imports JAX
    try:
        s = load_scenario(scenario)
        out = _out_dir(out)
        _enable_x64()
        quiet = quiet or as_json
        _say(f"running {s.name} ({s.robots.count} robots, {s.simulation.duration:g} s, {s.simulation.loop} loop)", quiet)
        if show_progress(quiet, as_json):
            from phalanx.cli.progress import ProgressBar

            with ProgressBar() as bar:
                cb = bar.start_run(s.name, s.simulation.duration, s.simulation.n_steps)
                metrics = run_to_folder(s, out, quiet=quiet, on_progress=cb, source=str(scenario),
                                        on_stage=bar.stage, pool=pool)
                bar.finish_run()
        else:
            metrics = run_to_folder(s, out, quiet=quiet, source=str(scenario), pool=pool)
    finally:
        if pool is not None:
            pool.close()
    if as_json:
        typer.echo(json.dumps(_json_safe(metrics)))
    elif not quiet:
        _print_metrics(metrics)
        extra = " and report.html" if s.outputs.report else ""
        typer.echo(f"wrote {out}/result.nc, metrics.json, figures{extra}", err=True)
    if metrics.get("diverged"):
        _report_divergence(metrics, s.name)
        raise typer.Exit(EXIT_DIVERGED)


def _json_safe(m):
    from phalanx.io.results import _clean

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
    from phalanx.config.scenario import load_scenario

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
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON on stdout (and nothing else).")] = False,
    adaptation: Annotated[bool, typer.Option(help="Also compare Example II's adaptive controller with feedback linearization given the same wrong model (OUT/adaptation).")] = True,
):
    """Run every example of the paper; write summary.md, summary.json and report.html.

    Each example goes into OUT/NAME as with 'phalanx run'; report.html compares every
    example with the paper's claims; OUT/adaptation shows what adaptation buys.
    """
    from phalanx.cli.render_worker import RenderPool
    from phalanx.io.report import compare_with_paper, write_reproduce_report
    from phalanx.config.scenario import load_scenario

    STATE["fast_exit"] = True  # see console()
    folder = examples or paper_examples_dir()
    if not Path(folder).is_dir():
        raise UsageError(f"--examples {folder}: no such folder: give a folder of .toml scenario files")
    files = sorted(Path(folder).glob("*.toml"))
    if not files:
        raise UsageError(f"--examples {folder}: no .toml scenario files there")
    scenarios = [load_scenario(f) for f in files]  # validate all before running any
    out = _out_dir(out)
    _enable_x64()
    quiet = quiet or as_json
    rows, runs = {}, []
    t0 = time.perf_counter()
    bar = None
    if show_progress(quiet, as_json):
        from phalanx.cli.progress import ProgressBar

        bar = ProgressBar(total_runs=len(scenarios)).__enter__()
    pool = RenderPool.start()
    try:
        for f, s in zip(files, scenarios):
            if bar is None:
                _say(f"running {s.name} ...", quiet)
            sub = _out_dir(out / s.name)
            art: dict = {}
            cb = bar.start_run(s.name, s.simulation.duration, s.simulation.n_steps) if bar else None
            m = run_to_folder(s, sub, quiet=quiet, on_progress=cb, source=str(f), artifacts=art,
                              on_stage=bar.stage if bar else None, pool=pool)
            if bar:
                bar.finish_run()
            cmp = compare_with_paper(art["result"]) or {}
            rows[s.name] = {k: m.get(k) for k in SUMMARY_KEYS} | {
                "paper_figure": s.paper_figure,
                "paper_claim": cmp.get("claim"),
                "paper_claim_reproduced": cmp.get("reproduced"),
            }
            if s.outputs.report:
                runs.append(art)
            if m.get("diverged"):
                _report_divergence(m, s.name)
    finally:
        if pool is not None:
            pool.close()
        if bar is not None:
            bar.__exit__(None, None, None)
    write_summary(rows, out)
    ex2 = [s for s in scenarios if s.name == "example2" and s.controller_config().kind == "adaptive_fuzzy_hinf"]
    if adaptation and ex2:
        from phalanx.studies.adaptation import adaptation_study

        _say("running the adaptation study (example2 against feedback linearization, same guess) ...", quiet)
        adaptation_study(ex2[0], out / "adaptation")
    wall = time.perf_counter() - t0
    if runs:
        write_reproduce_report(runs, out, wall_s=wall)
    _say(f"wrote {out}/summary.md, summary.json{' and report.html' if runs else ''} ({wall:.1f} s)", quiet)
    if as_json:
        typer.echo(json.dumps(_json_safe(rows)))
    elif not quiet:
        typer.echo((out / "summary.md").read_text())
    if any(r["diverged"] for r in rows.values()):
        raise typer.Exit(EXIT_DIVERGED)


def write_summary(rows: dict, out: Path) -> None:
    (out / "summary.json").write_text(json.dumps(_json_safe(rows), indent=2) + "\n")
    cols = ["example", "paper figure", *SUMMARY_KEYS, "paper claim"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    verdict = {True: "reproduced", False: "not reproduced", None: ""}
    for name, r in rows.items():
        cells = [name, r.get("paper_figure") or ""]
        for k in SUMMARY_KEYS:
            v = r.get(k)
            cells.append("" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v)))
        cells.append(verdict.get(r.get("paper_claim_reproduced"), ""))
        lines.append("| " + " | ".join(cells) + " |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")


def _register_commands() -> None:
    """Add the commands of every module in :mod:`phalanx.cli.commands`."""
    import importlib
    import pkgutil

    from phalanx.cli import commands

    for mod in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        importlib.import_module(f"{commands.__name__}.{mod.name}").register(app)


_register_commands()


def _click_exception_types() -> tuple[type, ...]:
    """Click's exception base classes: typer's vendored copy and click itself, if present."""
    import importlib

    found = []
    for name in ("typer._click.exceptions", "click.exceptions"):
        try:
            found.append(importlib.import_module(name).ClickException)
        except (ImportError, AttributeError):
            pass
    return tuple(found)


def _usage_line(e) -> str:
    """A click usage error as one line: what is wrong and where to look."""
    msg = " ".join(str(e.format_message()).split()).replace("Value error, ", "").rstrip(".")
    ctx = getattr(e, "ctx", None)
    where = f": see '{ctx.command_path} --help'" if ctx is not None else ""
    return f"error: {msg}{where}"


def main(argv: list[str] | None = None) -> None:
    """Console entry point: user errors as one line on stderr with exit code 2."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    if debug:  # accepted anywhere, not only before the command
        args = [a for a in args if a != "--debug"]
        STATE["debug"] = True
    click_errors = _click_exception_types()
    try:
        rc = app(args=args, prog_name="phalanx", standalone_mode=False)
        if isinstance(rc, int) and rc:
            sys.exit(rc)
    except PhalanxError as e:
        if debug:
            raise
        typer.echo(f"error: {' '.join(str(e).split())}", err=True)
        sys.exit(EXIT_USER)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except typer.Abort:
        typer.echo("aborted", err=True)
        sys.exit(130)
    except KeyboardInterrupt:
        if debug:
            raise
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except Exception as e:
        if click_errors and isinstance(e, click_errors):
            if type(e).__name__ == "NoArgsIsHelpError":  # bare 'phalanx': typer printed the help
                sys.exit(EXIT_USER)
            if debug:
                raise
            typer.echo(_usage_line(e), err=True)
            sys.exit(getattr(e, "exit_code", EXIT_USER) or EXIT_USER)
        if isinstance(e, OSError) and not debug:
            where = getattr(e, "filename", None)
            typer.echo(f"error: {e.strerror or e}{': ' + str(where) if where else ''}", err=True)
            sys.exit(EXIT_USER)
        raise


def console() -> None:
    """The ``phalanx`` executable: :func:`main`, then, after ``run`` and ``reproduce``, an
    exit without the interpreter's teardown. With JAX loaded the teardown frees every
    module, cache and backend one by one: 0.3 s of a 3.5 s ``phalanx run``, for memory the
    system takes back anyway. Output is flushed, JAX's pending effects are waited for,
    logging is shut down, every file is closed already; ``PHALANX_FAST_EXIT=0`` (or
    running under coverage) exits the usual way."""
    try:
        main()
        rc = 0
    except SystemExit as e:
        rc = e.code
    if not STATE.get("fast_exit") or os.environ.get("PHALANX_FAST_EXIT", "1") == "0" \
            or "coverage" in sys.modules:
        sys.exit(rc)
    if rc is None:
        rc = 0
    elif not isinstance(rc, int):
        print(rc, file=sys.stderr)
        rc = 1
    try:
        if "jax" in sys.modules:
            import jax

            jax.effects_barrier()
        import logging

        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
    except Exception:  # noqa: BLE001 - e.g. a closed stdout: the usual exit reports it
        sys.exit(rc)
    os._exit(rc)


if __name__ == "__main__":
    console()
