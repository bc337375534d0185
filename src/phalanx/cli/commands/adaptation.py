"""``phalanx adaptation``: the adaptive controller against feedback linearization, both
given the same wrong model."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    from phalanx.cli.app import paper_examples_dir

    # examples/paper of the working folder, else the copy shipped in the package: a path
    # that exists from any folder
    default_scenario = paper_examples_dir() / "example2.toml"

    @app.command()
    def adaptation(
        scenario: Annotated[
            Path,
            typer.Argument(
                help="Scenario using the adaptive controller (default: the paper's Example II: "
                "examples/paper of the working folder, else the copy shipped with phalanx)."
            ),
        ] = default_scenario,
        out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path(
            "adaptation"
        ),
        overwrite: Annotated[bool, typer.Option(
            help="Replace files in OUT that no phalanx command wrote (this command's own "
                 "earlier files are replaced without it).")] = False,
        quiet: Annotated[bool, typer.Option(
            "--quiet", "-q", help="Print nothing but errors.")] = False,
    ):
        """What adaptation buys: same start, same wrong m and J, adaptive vs feedback linearization.
        Writes adaptation.png, adaptation.md and adaptation.json."""
        import jax

        from phalanx.config.scenario import load_scenario
        from phalanx.errors import ScenarioError
        from phalanx.studies.adaptation import adaptation_study

        s = load_scenario(scenario)
        if s.controller_config().kind != "adaptive_fuzzy_hinf":
            raise ScenarioError(
                f"{scenario}: controller.kind must be 'adaptive_fuzzy_hinf' for this comparison"
            )
        from phalanx.cli.app import _claim, _out_dir
        from phalanx.io.outputs import list_files

        out = _out_dir(out)
        names = ["adaptation.png", "adaptation.md", "adaptation.json"]
        _claim(out, names, overwrite)
        jax.config.update("jax_enable_x64", True)
        rows = adaptation_study(s, out)
        list_files(out, names, "adaptation")
        if quiet:
            return
        from phalanx.io.numbers import format_number

        for name, r in rows.items():
            typer.echo(
                f"{name}: shape error {format_number(r['shape_error'])} m, "
                f"final potential {format_number(r['final_potential'])}"
            )
