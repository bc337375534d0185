"""``phalanx complexity``: Fig. 2 of the paper, rules per robot and measured step time against N."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def complexity(
        out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path(
            "complexity"
        ),
        ns: Annotated[
            str, typer.Option(help="Comma-separated swarm sizes.")
        ] = "2,4,8,16,32,64,128,256,512",
        repeats: Annotated[
            int, typer.Option(help="Timed calls per controller and N (median).")
        ] = 20,
        dtype: Annotated[str, typer.Option(help="float64 or float32.")] = "float64",
        quiet: Annotated[
            bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")
        ] = False,
        overwrite: Annotated[bool, typer.Option(
            help="Replace files in OUT that no phalanx command wrote (this command's own "
                 "earlier files are replaced without it).")] = False,
    ):
        """Reproduce Fig. 2: complexity.png, complexity.md, complexity.json in OUT."""
        from phalanx.cli.app import UsageError, _claim, _out_dir
        from phalanx.io.outputs import list_files

        try:
            sizes = [int(x) for x in ns.split(",") if x.strip()]
        except ValueError:
            raise UsageError(
                f"--ns {ns!r}: give whole numbers separated by commas, e.g. 2,4,8"
            ) from None
        if not sizes or min(sizes) < 2 or max(sizes) > 4096:
            raise UsageError(f"--ns {ns!r}: sizes must be between 2 and 4096")
        if repeats < 1:
            raise UsageError(f"--repeats {repeats}: use at least 1")
        if dtype not in ("float64", "float32"):
            raise UsageError(f"--dtype {dtype!r}: use float64 or float32")
        out = _out_dir(out)
        names = ["complexity.png", "complexity.md", "complexity.json"]
        _claim(out, names, overwrite)
        from phalanx.studies.complexity import complexity_study, write_complexity

        def say(msg):
            if not quiet:
                typer.echo(msg, err=True)

        res = complexity_study(sizes, repeats=repeats, dtype=dtype, progress=say)
        write_complexity(res, out)
        list_files(out, names, "complexity")
        if not quiet:
            typer.echo((out / "complexity.md").read_text())
