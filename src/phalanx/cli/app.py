"""The ``phalanx`` command line: run, validate, reproduce, plot, animate (and more, see
``phalanx --help``).

Every error a user can cause prints one line on stderr and exits with code 2; ``--debug``
(anywhere on the command line) shows the traceback. A run that diverges writes everything
computed up to the divergence and exits with code 3. On a terminal, long runs show a
progress bar on stderr (never with ``--quiet`` or ``--json``); ``--json`` prints only JSON
on stdout.

The environment is read once, when the command line starts (:class:`Settings`); the
commands pass what it says down as arguments.
"""

from __future__ import annotations

import inspect
import json
import os
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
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
EXIT_USER, EXIT_DIVERGED, EXIT_INTERRUPTED = 2, 3, 130


class UsageError(PhalanxError):
    """A command line the user can fix (bad option, unusable folder): one line, exit code 2."""


#: top-level module -> the extra of pyproject.toml that installs it (a missing one is a
#: one-line error naming the pip command)
EXTRA_OF_MODULE = {"distributed": "sweep", "dask": "sweep", "pyarrow": "sweep",
                   "imageio_ffmpeg": "video"}


class MissingExtra(PhalanxError):
    """An optional dependency a command needs is not installed: one line with the pip command."""


def _installed(module: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def missing_extra_message(module: str, what: str | None = None) -> str | None:
    """The one line for a missing module of an extra, or None when no extra installs it."""
    top = module.split(".")[0]
    extra = EXTRA_OF_MODULE.get(top)
    if extra is None:
        return None
    return (f"{what or 'this'} needs the '{extra}' extra ({top} is not installed): "
            f"pip install 'phalanx[{extra}]'")


def require_extra(what: str, *modules: str) -> None:
    """Raise :class:`MissingExtra` when one of the modules is not installed.

    Parameters
    ----------
    what : str
        What needs them, e.g. ``"phalanx sweep"``.
    *modules : str
        Top-level module names (keys of :data:`EXTRA_OF_MODULE`).
    """
    for m in modules:
        if not _installed(m):
            raise MissingExtra(missing_extra_message(m, what))


@dataclass(frozen=True)
class Settings:
    """What the environment says, read once when the command line starts.

    Parameters
    ----------
    render_worker : bool
        Start helper processes that write figures (:mod:`phalanx.cli.render_worker`);
        off with ``PHALANX_RENDER_WORKER=0``.
    fast_exit : bool
        End ``run`` and ``reproduce`` without the interpreter's teardown (:func:`console`);
        off with ``PHALANX_FAST_EXIT=0``.
    compile_cache : Path or None
        The folder of JAX's persistent compilation cache, None when off
        (:func:`phalanx.cli.compile_cache.cache_setting`: ``PHALANX_COMPILE_CACHE``,
        ``PHALANX_CACHE_DIR``, ``XDG_CACHE_HOME``, ``JAX_COMPILATION_CACHE_DIR``).
    jax_variables : frozenset of str
        The JAX cache variables the user set (left as they are).
    xla_flags : bool
        Add phalanx's XLA:CPU options to ``XLA_FLAGS`` at the start
        (:func:`phalanx.sim.configure_xla_cpu`); off with ``PHALANX_XLA_FLAGS=0``.
    pause_before_move : Path or None
        A test hook (``PHALANX_TEST_PAUSE_BEFORE_MOVE=FILE``): ``run`` and ``reproduce``
        create FILE when their outputs are written aside, then wait (at most 300 s, until
        FILE is removed) before moving them into place, so that a test can interrupt them
        there.
    """

    render_worker: bool = True
    fast_exit: bool = True
    compile_cache: Path | None = None
    jax_variables: frozenset[str] = frozenset()
    xla_flags: bool = True
    pause_before_move: Path | None = None

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> Settings:
        """The settings of an environment.

        Parameters
        ----------
        environ : mapping or None
            The environment; None: this process's (``os.environ``).

        Returns
        -------
        Settings
        """
        from phalanx.cli import compile_cache

        env = os.environ if environ is None else environ
        return cls(
            render_worker=env.get("PHALANX_RENDER_WORKER", "1") != "0",
            fast_exit=env.get("PHALANX_FAST_EXIT", "1") != "0",
            compile_cache=compile_cache.cache_setting(env),
            jax_variables=frozenset(v for v in compile_cache.JAX_VARIABLES if v in env),
            xla_flags=env.get("PHALANX_XLA_FLAGS", "1") != "0",
            pause_before_move=(
                Path(env["PHALANX_TEST_PAUSE_BEFORE_MOVE"])
                if env.get("PHALANX_TEST_PAUSE_BEFORE_MOVE")
                else None
            ),
        )


def _settings(ctx: typer.Context) -> Settings:
    """The command line's :class:`Settings` (``ctx.obj``, set by the callback)."""
    root = ctx.find_root()
    if not isinstance(root.obj, Settings):
        root.obj = Settings.from_env()
    return root.obj


@app.callback()
def _main(
    ctx: typer.Context,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks of errors.")] = False,
):
    STATE["debug"] = STATE["debug"] or debug
    from phalanx.cli import compile_cache

    settings = _settings(ctx)
    # before anything compiles
    compile_cache.enable(settings.compile_cache, user_set=settings.jax_variables)


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def _out_dir(out: Path) -> Path:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(
            f"--out {out}: cannot create the folder ({e.strerror}): choose a writable path"
        ) from e
    if not os.access(out, os.W_OK):
        raise UsageError(f"--out {out}: the folder is not writable: choose a writable path")
    return out


def _claim(folder: Path, names, overwrite: bool, option: str = "--out") -> None:
    """Refuse (one line, exit 2) to write ``names`` into ``folder`` where one of them is a
    file no phalanx command wrote, unless ``overwrite``: a command's own earlier files (in
    the folder's manifest) are replaced, a user's never without being asked."""
    from phalanx.io.outputs import unlisted_files

    if overwrite:
        return
    clash = unlisted_files(folder, names)
    if clash:
        shown = ", ".join(clash[:3]) + (f" and {len(clash) - 3} more" if len(clash) > 3 else "")
        raise UsageError(
            f"{option} {folder}: holds {shown}, which no phalanx command wrote: add "
            "--overwrite to replace it, or choose another folder")


_OVERWRITE_HELP = (
    "Replace an earlier run in OUT (its files are removed; files that no run wrote are "
    "never touched: such a folder is refused)."
)


def _open_out(out: Path, overwrite: bool, command: str):
    """The output folder, checked, and the folder beside it that the outputs are written
    into (:class:`phalanx.io.outputs.StagedFolder`)."""
    from phalanx.io.outputs import StagedFolder

    return StagedFolder.open(out, overwrite=overwrite, option="--out", command=command)


def _pause_before_move(ctx: typer.Context) -> None:
    """The test hook of :attr:`Settings.pause_before_move`."""
    flag = _settings(ctx).pause_before_move
    if flag is None:
        return
    flag.write_text("written aside\n")
    t0 = time.monotonic()
    while flag.exists() and time.monotonic() - t0 < 300:
        time.sleep(0.02)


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


def run_to_folder(
    scenario,
    out: Path,
    *,
    quiet: bool = True,
    fmt: str = "png",
    on_progress=None,
    source: str | None = None,
    artifacts: dict | None = None,
    on_stage=None,
    pool=None,
) -> dict:
    """Run one scenario and write its outputs into a folder.

    What is written is the plan :func:`phalanx.io.outputs.plan_outputs` makes of
    ``scenario.outputs``: result.nc, metrics.json, the figures (``plots``),
    animation.gif (``animation``) and report.html (``report``).

    Parameters
    ----------
    scenario : phalanx.config.scenario.Scenario
        The scenario.
    out : Path
        The output folder (it exists).
    quiet : bool
        Unused (what is printed is the caller's).
    fmt : str
        Format of the figures: png, svg or pdf.
    on_progress : callable or None
        ``on_progress(t_sim, steps, wall)``, called as the simulation advances (see
        :mod:`phalanx.cli.progress`); None: the run is one call.
    source : str or None
        The scenario file's path, shown in the report.
    artifacts : dict or None
        Receives ``result``, ``figures`` ({name: path} or None), ``animation`` (the
        report's GIF bytes or None) and ``source``, for a report over several runs.
    on_stage : callable or None
        ``on_stage(text)``: told what is being written.
    pool : phalanx.cli.render_worker.RenderPool or None
        Helper processes that write part of the outputs (the same files).

    Returns
    -------
    dict
        The run's metrics.
    """
    from phalanx import runner
    from phalanx.config.scenario import build
    from phalanx.io import outputs

    plan = outputs.plan_outputs(scenario.outputs, fmt=fmt, source=source)
    # the writers' modules (xarray, h5netcdf; matplotlib where this process draws) import
    # while XLA compiles the run, which releases the interpreter. This thread imports
    # nothing until that thread is done: two threads importing one package at once can
    # fail on the package's own import cycles.
    built = build(scenario)
    expected = plan if pool is None else pool.expected_local(plan)
    warm = threading.Thread(target=outputs.import_writers, args=(list(expected),), daemon=True)
    warm.start()
    done = None
    if scenario.outputs.stream:  # result.nc written as the run goes
        nc = outputs.NetCDF()
        result = runner.stream_built(built, out / nc.file, on_progress=on_progress)
        done = {nc: out / nc.file}
        warm.join()
    else:
        if on_progress is None:
            traj, wall = runner.simulate_built(built)
        else:
            from phalanx.cli.progress import simulate_chunked

            traj, wall = simulate_chunked(built, on_progress)
        warm.join()
        result = runner.result_of(built, traj, wall)
    done = outputs.write_outputs(result, plan, out, done=done, helpers=pool, on_stage=on_stage)
    if artifacts is not None:
        figures = None
        if scenario.outputs.plots:
            figures = {
                p.name: done[p]
                for p in plan
                if isinstance(p, outputs.Figure) and done[p] is not None
            }
        artifacts.update(
            result=result,
            figures=figures,
            animation=done.get(outputs.ReportAnimation()),
            source=source,
        )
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
    ctx: typer.Context,
    scenario: Annotated[Path, typer.Argument(help="Scenario TOML file.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path("out"),
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the metrics as JSON on stdout (and nothing else).")
    ] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help=_OVERWRITE_HELP)] = False,
):
    """Run a scenario; write result.nc, metrics.json, figures and report.html into OUT.

    The figures are trajectory.png, potential.png, shape_error.png, distances.png,
    inputs.png, speeds.png and controller.png; animation.gif too when the scenario's
    [outputs] asks for it. Exit code 3 if the run diverges (what was computed is written).
    OUT must be empty or new, or hold an earlier run and --overwrite be given; the outputs
    are written beside it and moved into place when complete.
    """
    from phalanx.cli.render_worker import RenderPool
    from phalanx.config.scenario import load_scenario

    STATE["fast_exit"] = True  # see console()
    # first: the helpers import matplotlib while this process imports JAX
    pool = RenderPool.start(enabled=_settings(ctx).render_worker)
    staged = None
    try:
        s = load_scenario(scenario)
        staged = _open_out(out, overwrite, "run")
        _enable_x64()
        quiet = quiet or as_json
        _say(
            f"running {s.name} ({s.robots.count} robots, {s.simulation.duration:g} s, "
            f"{s.simulation.loop} loop)",
            quiet,
        )
        if show_progress(quiet, as_json):
            from phalanx.cli.progress import ProgressBar

            with ProgressBar() as bar:
                cb = bar.start_run(s.name, s.simulation.duration, s.simulation.n_steps)
                metrics = run_to_folder(
                    s,
                    staged.path,
                    quiet=quiet,
                    on_progress=cb,
                    source=str(scenario),
                    on_stage=bar.stage,
                    pool=pool,
                )
                bar.finish_run()
        else:
            metrics = run_to_folder(s, staged.path, quiet=quiet, source=str(scenario), pool=pool)
        if pool is not None:  # the helpers have delivered: nothing writes aside any more
            pool.close()
            pool = None
        _pause_before_move(ctx)
        staged.commit({"scenario": s.name})
    finally:
        try:
            if pool is not None:
                pool.close()
        finally:
            if staged is not None:
                staged.discard()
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
    from rich.markup import escape
    from rich.table import Table

    from phalanx.io.numbers import format_number

    t = Table(title="metrics", show_header=True)
    t.add_column("metric")
    t.add_column("value", justify="right")
    for k, v in m.items():
        if isinstance(v, dict):
            continue
        t.add_row(k, escape(format_number(v)))
    Console(stderr=True).print(t)


@app.command()
def validate(scenario: Annotated[Path, typer.Argument(help="Scenario TOML file.")]):
    """Check a scenario file without running it."""
    from phalanx.config.scenario import load_scenario

    s = load_scenario(scenario)
    typer.echo(
        f"{scenario}: ok ({s.name}: {s.robots.count} robots, {s.formation.shape}, "
        f"{s.controller_config().kind}, {s.simulation.loop} loop, {s.simulation.n_steps} steps)"
    )


def paper_examples_dir() -> Path:
    """examples/paper of the working folder if present, else the copy shipped in the package."""
    local = Path("examples/paper")
    if local.is_dir() and any(local.glob("*.toml")):
        return local
    return Path(str(resources.files("phalanx") / "paper_examples"))


SUMMARY_KEYS = (
    "final_potential",
    "settling_time_s",
    "shape_error",
    "min_distance",
    "peak_force",
    "peak_torque",
    "hinf_ratio",
    "wall_time_s",
    "diverged",
)


@app.command()
def reproduce(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path("reproduce"),
    examples: Annotated[
        Path | None, typer.Option(help="Folder of scenario files (default: the paper's examples).")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the summary as JSON on stdout (and nothing else).")
    ] = False,
    adaptation: Annotated[
        bool,
        typer.Option(
            help="Also compare Example II's adaptive controller with feedback linearization "
            "given the same wrong model (OUT/adaptation)."
        ),
    ] = True,
    overwrite: Annotated[bool, typer.Option("--overwrite", help=_OVERWRITE_HELP)] = False,
):
    """Run every example of the paper; write summary.md, summary.json and report.html.

    Each example goes into OUT/NAME as with 'phalanx run' (NAME: the scenario's name made
    a safe folder name); report.html and summary.md compare every example with the paper's
    claims, each with a verdict (reproduced, borderline or not reproduced) and the criteria
    and tolerances it comes from;
    OUT/adaptation shows what adaptation buys. OUT must be empty or new, or hold an earlier
    run and --overwrite be given; it is written beside and moved into place when complete.
    """
    from phalanx.cli.render_worker import RenderPool
    from phalanx.config.scenario import load_scenario
    from phalanx.io.outputs import MANIFEST, safe_name
    from phalanx.io.report import compare_with_paper, write_reproduce_report

    STATE["fast_exit"] = True  # see console()
    folder = examples or paper_examples_dir()
    if not Path(folder).is_dir():
        raise UsageError(
            f"--examples {folder}: no such folder: give a folder of .toml scenario files"
        )
    files = sorted(Path(folder).glob("*.toml"))
    if not files:
        raise UsageError(f"--examples {folder}: no .toml scenario files there")
    scenarios = [load_scenario(f) for f in files]  # validate all before running any
    staged = _open_out(out, overwrite, "reproduce")
    try:
        _enable_x64()
        quiet = quiet or as_json
        rows, runs, folders = {}, [], {}
        # the folders of the examples: safe names, none twice, none of reproduce's own
        taken = {"adaptation", "summary.md", "summary.json", "report.html", MANIFEST}
        t0 = time.perf_counter()
        bar = None
        if show_progress(quiet, as_json):
            from phalanx.cli.progress import ProgressBar

            bar = ProgressBar(total_runs=len(scenarios)).__enter__()
        pool = RenderPool.start(enabled=_settings(ctx).render_worker)
        try:
            for f, s in zip(files, scenarios, strict=True):
                if bar is None:
                    _say(f"running {s.name} ...", quiet)
                sub = staged.path / safe_name(s.name, taken)
                taken.add(sub.name)
                sub.mkdir()
                art: dict = {}
                cb = (
                    bar.start_run(s.name, s.simulation.duration, s.simulation.n_steps)
                    if bar
                    else None
                )
                m = run_to_folder(
                    s,
                    sub,
                    quiet=quiet,
                    on_progress=cb,
                    source=str(f),
                    artifacts=art,
                    on_stage=bar.stage if bar else None,
                    pool=pool,
                )
                if bar:
                    bar.finish_run()
                cmp = compare_with_paper(art["result"]) or {}
                key = s.name if s.name not in rows else sub.name
                folders[key] = sub.name
                rows[key] = {k: m.get(k) for k in SUMMARY_KEYS} | {
                    "paper_figure": s.paper_figure,
                    "paper_claim": cmp.get("claim"),
                    "paper_claim_reproduced": cmp.get("reproduced"),
                    "paper_claim_verdict": cmp.get("verdict"),
                    "paper_claim_criteria": cmp.get("criteria"),
                    "paper_claim_preconditions": cmp.get("preconditions"),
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
        write_summary(rows, staged.path)
        ex2 = [
            s
            for s in scenarios
            if s.name == "example2" and s.controller_config().kind == "adaptive_fuzzy_hinf"
        ]
        if adaptation and ex2:
            from phalanx.studies.adaptation import adaptation_study

            _say(
                "running the adaptation study (example2 against feedback linearization, "
                "same guess) ...",
                quiet,
            )
            adaptation_study(ex2[0], staged.path / "adaptation")
        wall = time.perf_counter() - t0
        if runs:
            write_reproduce_report(runs, staged.path, wall_s=wall)
        _pause_before_move(ctx)
        staged.commit({"folders": folders})
        _say(
            f"wrote {out}/summary.md, summary.json{' and report.html' if runs else ''} "
            f"({wall:.1f} s)",
            quiet,
        )
    finally:
        staged.discard()
    if as_json:
        typer.echo(json.dumps(_json_safe(rows)))
    elif not quiet:
        typer.echo((out / "summary.md").read_text())
    if any(r["diverged"] for r in rows.values()):
        raise typer.Exit(EXIT_DIVERGED)


def write_summary(rows: dict, out: Path) -> None:
    """summary.json (every digit) and summary.md (rounded): a row per example with its
    verdict on the paper's claim, then the criteria of each verdict and the rule."""
    from phalanx.io.numbers import format_number
    from phalanx.io.report import rules_text

    (out / "summary.json").write_text(json.dumps(_json_safe(rows), indent=2) + "\n")
    cols = ["example", "paper figure", *SUMMARY_KEYS, "paper claim"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    old = {True: "reproduced", False: "not reproduced"}
    for name, r in rows.items():
        cells = [name, r.get("paper_figure") or ""]
        for k in SUMMARY_KEYS:
            v = r.get(k)
            cells.append(format_number(v))
        verdict = r.get("paper_claim_verdict") or old.get(r.get("paper_claim_reproduced"), "")
        cells.append(verdict)
        lines.append("| " + " | ".join(cells) + " |")
    judged = [(n, r) for n, r in rows.items() if r.get("paper_claim_criteria")]
    if judged:
        lines += ["", "Verdicts on the paper's claims: " + rules_text(), "",
                  "| example | what is compared | measured | limit | rule | outcome |",
                  "|---|---|---|---|---|---|"]
        for name, r in judged:
            for c in r["paper_claim_criteria"]:
                u = f" {c['unit']}" if c.get("unit") else ""
                lines.append(
                    f"| {name} | {c['what']} | {format_number(c['measured'])}{u} | "
                    f"{format_number(c['limit'])}{u} | {c['rule']} | {c['outcome']} |"
                )
            for pc in r.get("paper_claim_preconditions") or []:
                lines.append(f"| {name} | precondition: {pc['what']} | "
                             f"{'met' if pc['met'] else 'not met'} | | the paper's setup | "
                             f"{'met' if pc['met'] else 'not met: not reproduced'} |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")


def _register_commands() -> None:
    """Add the commands of every module in :mod:`phalanx.cli.commands`."""
    import importlib
    import pkgutil

    from phalanx.cli import commands

    for mod in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        importlib.import_module(f"{commands.__name__}.{mod.name}").register(app)


def _reflow(text: str | None) -> str | None:
    """A docstring as help text: each paragraph one line, wrapped by the terminal's width
    (a paragraph starting with ``\\b`` is kept as written), ``[...]`` not taken for Rich
    markup."""
    if not text:
        return text
    from rich.markup import escape

    paragraphs = inspect.cleandoc(text).split("\n\n")
    return "\n\n".join(
        escape(p if p.startswith("\b") else " ".join(p.split())) for p in paragraphs
    )


#: what the value of an option is, shown after it in the help (``--fps FPS``), by the
#: option's parameter name; options not listed show their name in capitals
METAVARS = {
    "out": "DIR", "examples": "DIR", "fps": "FPS", "duration": "SECONDS", "max_frames": "N",
    "size": "PIXELS", "trail": "SECONDS", "until": "SECONDS", "controllers": "NAME,...",
    "variants": "none|robustness", "mass_error": "FRACTION", "inertia_error": "FRACTION",
    "ns": "N,N,...", "repeats": "N", "dtype": "float64|float32",
    "scheduler": "tcp://HOST:PORT", "workers": "N", "batch_size": "N",
    "compile_cache": "DIR|none", "figure": "NAME", "only": "NAME", "metric": "METRIC",
}


def value_name(param) -> str:
    """The name of an option's value in the help: its metavar, its choices (``png|svg``),
    :data:`METAVARS`, else its name in capitals; never a type such as ``<path>``."""
    if param.metavar:
        return param.metavar
    desc = getattr(param, "type_descriptor", None)  # typer's description of the type
    choices = (getattr(desc, "choices", None) if getattr(desc, "is_choice", False)
               else getattr(getattr(param, "type", None), "choices", None))
    if choices:
        return "|".join(str(c) for c in choices)
    return METAVARS.get(param.name or "", (param.name or "value").upper())


def _polish_param(param) -> None:
    """Help of one option or argument as a person reads it (see :class:`_Command`)."""
    from typer import core

    if getattr(param, "_phalanx_polished", False):
        return
    param._phalanx_polished = True
    if getattr(param, "help", None):
        from rich.markup import escape

        param.help = escape(" ".join(param.help.split()))
    if type(param) is core.TyperOption:
        param.__class__ = _Option
    elif type(param) is core.TyperArgument:
        param.__class__ = _Argument


def _command_classes():
    """The help of the commands: flags without a ``<bool>`` type, arguments named as
    ``SCENARIO`` (not ``{scenario}``) in the usage line and their panel."""
    from typer import core

    class Option(core.TyperOption):
        def display_type_rich(self, ctx):
            if self.is_flag and self.metavar is None:
                return None
            return value_name(self)

    class Argument(core.TyperArgument):
        @property
        def display_name_raw(self) -> str:
            return self.metavar or (self.name or "").upper()

        def _usage_display_name(self) -> str:
            name = self.display_name_raw if self.required else f"[{self.display_name_raw}]"
            return name + ("..." if self.nargs != 1 else "")

        def display_type_rich(self, ctx):
            return None  # the argument's name says what it is (SCENARIO, RESULT, DIR)

    class Command(core.TyperCommand):
        def get_params(self, ctx):
            params = super().get_params(ctx)
            for p in params:
                _polish_param(p)
            return params

    class Group(core.TyperGroup):
        def get_params(self, ctx):
            params = super().get_params(ctx)
            for p in params:
                _polish_param(p)
            return params

    return Option, Argument, Command, Group


_Option, _Argument, _Command, _Group = _command_classes()


def _polish_help(typer_app: typer.Typer) -> None:
    """Every command's help: its docstring reflowed (:func:`_reflow`), its options and
    arguments through :class:`_Command`."""
    from typer import core

    group_cls = getattr(typer_app.info, "cls", None)  # a type, or typer's default placeholder
    if not isinstance(group_cls, type) or group_cls is core.TyperGroup:
        typer_app.info.cls = _Group
    for info in typer_app.registered_commands:
        if info.cls in (None, core.TyperCommand):
            info.cls = _Command
        info.help = _reflow(info.help if info.help is not None else inspect.getdoc(info.callback))


_register_commands()
_polish_help(app)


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


def main(argv: list[str] | None = None, settings: Settings | None = None) -> None:
    """Run the command line: user errors as one line on stderr with exit code 2.

    Parameters
    ----------
    argv : list of str or None
        The arguments; None: ``sys.argv[1:]``.
    settings : Settings or None
        What the environment says; None: read it now (:meth:`Settings.from_env`).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    settings = Settings.from_env() if settings is None else settings
    debug = "--debug" in args
    if debug:  # accepted anywhere, not only before the command
        args = [a for a in args if a != "--debug"]
        STATE["debug"] = True
    click_errors = _click_exception_types()
    try:
        rc = app(args=args, prog_name="phalanx", standalone_mode=False, obj=settings)
        if rc == EXIT_INTERRUPTED:  # typer's answer to a KeyboardInterrupt (SIGINT)
            typer.echo("interrupted", err=True)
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
        sys.exit(EXIT_INTERRUPTED)
    except ModuleNotFoundError as e:
        line = missing_extra_message(e.name or "")
        if debug or line is None:
            raise
        typer.echo(f"error: {line}", err=True)
        sys.exit(EXIT_USER)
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
    exit without the interpreter's teardown.

    With JAX loaded the teardown frees every module, cache and backend one by one, for
    memory the system takes back anyway. Output is flushed, JAX's pending effects are
    waited for, logging is shut down, every file is closed already;
    ``PHALANX_FAST_EXIT=0`` (:attr:`Settings.fast_exit`), or running under coverage,
    exits the usual way."""
    settings = Settings.from_env()
    if settings.xla_flags:
        # before anything starts JAX's backend (importing phalanx.sim starts nothing)
        from phalanx.sim._fast.xla import configure_xla_cpu

        configure_xla_cpu()
    try:
        main(settings=settings)
        rc = 0
    except SystemExit as e:
        rc = e.code
    if not STATE.get("fast_exit") or not settings.fast_exit or "coverage" in sys.modules:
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
