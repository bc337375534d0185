"""``phalanx compare``: run one scenario (or a study file) under several controllers."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    """Add ``compare`` to the command line ``app``."""
    @app.command()
    def compare(
        scenario: Annotated[Path, typer.Argument(
            help="Scenario TOML file, or a study file (one with a 'study' table, "
                 "e.g. examples/studies/compare_paper.toml).")],
        controllers: Annotated[str | None, typer.Option(
            "--controllers", "-c",
            help="Comma-separated controller names: kinematic, pd_gradient, fl_nominal, "
                 "fl_oracle, fuzzy_smc, adaptive_fuzzy_hinf (default: all available).")] = None,
        out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path("compare"),
        variants: Annotated[str, typer.Option(
            help="Variant set for a scenario file: 'none' or 'robustness' (+-50 % m and J, "
                 "constant and sinusoidal disturbance, 30/20/10 dB noise).")] = "none",
        duration: Annotated[float | None, typer.Option(
            help="Override the simulated duration in seconds (a multiple of dt).")] = None,
        mass_error: Annotated[float | None, typer.Option(
            help="Nominal model: relative mass error of every model-based controller "
                 "(0.5: 50 % heavier than the truth).")] = None,
        inertia_error: Annotated[float | None, typer.Option(
            help="Nominal model: relative inertia error (see --mass-error).")] = None,
        quiet: Annotated[bool, typer.Option(
            "--quiet", "-q", help="Print nothing but errors.")] = False,
        overwrite: Annotated[bool, typer.Option(
            help="Replace files in OUT that no phalanx command wrote (a comparison's own "
                 "earlier files are replaced without it).")] = False,
    ):
        """Run the same scenario under each controller; write comparison.md/.json/.csv and
        figures."""
        import jax

        from phalanx.cli.app import _claim, _out_dir
        from phalanx.config.compare import CompareError, Nominal, is_study_file
        from phalanx.io.outputs import list_files
        from phalanx.studies.compare import compare_scenario, compare_study, write_comparison

        if not scenario.exists():
            raise CompareError(f"{scenario}: no such file: check the path")
        names = None
        if controllers is not None:
            names = [c.strip() for c in controllers.split(",") if c.strip()]
            if not names:
                raise CompareError("--controllers is empty: give names separated by commas")
        nominal = None
        if mass_error is not None or inertia_error is not None:
            for flag, v in (("--mass-error", mass_error), ("--inertia-error", inertia_error)):
                if v is not None and not v > -1:
                    raise CompareError(f"{flag} {v}: a relative error must be > -1")
            nominal = Nominal(m_error=mass_error or 0.0, J_error=inertia_error or 0.0)
        out = _out_dir(out)
        _claim(out, _comparison_files(out), overwrite)
        jax.config.update("jax_enable_x64", True)

        def say(msg):
            if not quiet:
                typer.echo(msg, err=True)

        if is_study_file(scenario):
            if nominal is not None or variants != "none":
                raise CompareError(
                    "--variants, --mass-error and --inertia-error apply to a scenario file; "
                    "a study file sets them in its [[variants]] and [nominal] tables")
            comp = compare_study(scenario, names, duration=duration, progress=say)
        else:
            comp = compare_scenario(scenario, names, variants=variants, duration=duration,
                                    nominal=nominal, progress=say)
        written = write_comparison(comp, out)
        list_files(out, [p.relative_to(out) for p in written], "compare")
        if not quiet:
            typer.echo((out / "comparison.md").read_text())
            say(f"wrote {out}/comparison.md, comparison.json, comparison.csv and figures")


def _comparison_files(out: Path) -> list[str]:
    """What a comparison may write into ``out`` (its per-case figures by their suffixes,
    the cases being known only once it is planned)."""
    top = ["comparison.md", "comparison.json", "comparison.csv", "shape_error.png",
           "potential.png", "effort.png", "summary.png"]
    per_case = [p.relative_to(out).as_posix() for p in sorted((out / "figures").glob("*.png"))
                if p.name.endswith(("_shape_error.png", "_potential.png", "_effort.png"))]
    return top + per_case

