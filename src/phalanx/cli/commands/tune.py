"""``phalanx tune``: scenario parameters tuned by the gradient of an objective of the run
(:mod:`phalanx.tune`). JAX, optax and matplotlib are imported inside the command."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import typer

_OVERWRITE_HELP = (
    "Replace an earlier tune in OUT (its files are removed; files that phalanx did not write "
    "are never touched: such a folder is refused)."
)


def register(app: typer.Typer) -> None:
    """Add ``tune`` to the command line ``app``."""
    app.command("tune")(tune)


def parse_bounds(text: str | None) -> dict[str, tuple[float | None, float | None]]:
    """``"controller.k1=1:50,controller.k2=:20"`` -> {path: (lower, upper)} (None: open).

    Raises :class:`phalanx.tune.TuneError` (one line) for an entry that is not
    ``PATH=LOW:HIGH``.
    """
    from phalanx.tune import TuneError as UsageError

    out: dict[str, tuple[float | None, float | None]] = {}
    if not text:
        return out
    for entry in text.split(","):
        entry = entry.strip()
        if not entry:
            continue
        path, eq, rng = entry.partition("=")
        lo_s, colon, hi_s = rng.partition(":")
        if not eq or not colon or not path.strip():
            raise UsageError(
                f"--bounds {entry!r}: write PATH=LOW:HIGH (either end may be empty), "
                "e.g. controller.k1=1:50"
            )
        try:
            lo = float(lo_s) if lo_s.strip() else None
            hi = float(hi_s) if hi_s.strip() else None
        except ValueError:
            raise UsageError(
                f"--bounds {entry!r}: the ends must be numbers, e.g. controller.k1=1:50"
            ) from None
        if any(v is not None and math.isnan(v) for v in (lo, hi)) or (
            lo is not None and hi is not None and not lo < hi
        ):
            raise UsageError(f"--bounds {entry!r}: give LOW < HIGH")
        out[path.strip()] = (lo, hi)
    return out


def tune(
    ctx: typer.Context,
    scenario: Annotated[Path, typer.Argument(metavar="SCENARIO", help="Scenario TOML file.")],
    params: Annotated[
        str,
        typer.Option(
            "--params",
            "-p",
            metavar="PATH,...",
            help="Dotted float fields to tune, joined by commas (as in sweep files), e.g. "
            "controller.k1,controller.k2.",
        ),
    ],
    objective: Annotated[
        str,
        typer.Option(
            "--objective",
            help="final_potential, settling, effort, min_clearance, or a weighted sum, e.g. "
            "'final_potential+0.1*effort'.",
        ),
    ] = "final_potential",
    steps: Annotated[int, typer.Option("--steps", "-n", metavar="N", help="Optimiser steps.")] = 20,
    learning_rate: Annotated[
        float,
        typer.Option(
            "--learning-rate",
            "--lr",
            metavar="RATE",
            help="Learning rate (> 0), a step relative to each parameter's start.",
        ),
    ] = 0.05,
    optimizer: Annotated[
        str, typer.Option("--optimizer", metavar="adam|sgd", help="optax's optimiser.")
    ] = "adam",
    bounds: Annotated[
        str | None,
        typer.Option(
            "--bounds",
            metavar="PATH=LOW:HIGH,...",
            help="Bounds PATH=LOW:HIGH joined by commas (an end may be empty), within each "
            "field's own range.",
        ),
    ] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path("out/tune"),
    overwrite: Annotated[bool, typer.Option("--overwrite", help=_OVERWRITE_HELP)] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the iterations and metrics as JSON on stdout.")
    ] = False,
):
    """Tune scenario parameters by the gradient of an objective of the run (optax).

    OUT gets objective.png (the objective over the steps), tune.json and tune.md (the
    iterations and the metrics before and after) and tuned.toml (the scenario with the best
    values). The gradient is forward-mode automatic differentiation through the run; see
    the README's "Tuning gains by gradient". OUT must be empty or new, or hold an earlier
    run and --overwrite be given.
    """
    from phalanx import tune as tuning
    from phalanx.cli.app import UsageError, _enable_x64, _json_safe, _open_out, _say
    from phalanx.config.scenario import load_scenario

    s = load_scenario(scenario)
    # every input checked before anything compiles
    if not (math.isfinite(learning_rate) and learning_rate > 0):
        raise UsageError(f"--learning-rate {learning_rate:g}: give a number > 0, e.g. 0.05")
    if steps < 0:
        raise UsageError(f"--steps {steps}: give a whole number >= 0, e.g. 20")
    box = parse_bounds(bounds)
    tuning.parse_objective(objective)
    tuning.resolve_parameters(s, params)
    tuning._optax()
    quiet = quiet or as_json
    staged = _open_out(out, overwrite, "tune")
    try:
        _enable_x64()
        _say(f"tuning {params} of {s.name} for {objective} ({steps} steps)", quiet)

        def show(h):
            vals = ", ".join(f"{p} = {v:.6g}" for p, v in h["values"].items())
            _say(f"step {h['step']}: objective {h['objective']:.6g} ({vals})", quiet)

        result = tuning.tune(
            scenario,
            params,
            objective,
            steps=steps,
            learning_rate=learning_rate,
            optimizer=optimizer,
            bounds=box,
            on_step=show,
        )
        folder = staged.path
        tuning.plot_objective(result, folder / "objective.png")
        data = _json_safe(result.to_dict())
        (folder / "tune.json").write_text(json.dumps(data, indent=2) + "\n")
        (folder / "tune.md").write_text(result.markdown())
        (folder / "tuned.toml").write_text(result.toml())
        staged.commit({"scenario": s.name})
    finally:
        staged.discard()
    if as_json:
        typer.echo(json.dumps(data))
    elif not quiet:
        typer.echo(result.markdown())
        _say(f"wrote {out}/objective.png, tune.json, tune.md and tuned.toml", quiet)
