"""``phalanx adaptation``: the adaptive controller against feedback linearization, both
given the same wrong model."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def adaptation(
        scenario: Annotated[
            Path,
            typer.Argument(
                help="Scenario using the adaptive controller (e.g. examples/paper/example2.toml)."
            ),
        ] = Path("examples/paper/example2.toml"),
        out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path(
            "adaptation"
        ),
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
        jax.config.update("jax_enable_x64", True)
        rows = adaptation_study(s, out)
        for name, r in rows.items():
            typer.echo(
                f"{name}: shape error {r['shape_error']:.3g} m, "
                f"final potential {r['final_potential']:.3g}"
            )
