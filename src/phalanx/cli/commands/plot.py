"""``phalanx plot``: redraw every figure of a run from its result.nc, without rerunning."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from phalanx.io.outputs import FIGURE_NAMES


class FigureFormat(StrEnum):
    png = "png"
    svg = "svg"
    pdf = "pdf"


def register(app: typer.Typer) -> None:
    @app.command()
    def plot(
        result: Annotated[Path, typer.Argument(help="A result.nc written by 'phalanx run'.")],
        out: Annotated[
            Path | None,
            typer.Option("--out", "-o", help="Output folder (default: the result's folder)."),
        ] = None,
        fmt: Annotated[
            FigureFormat,
            typer.Option(
                "--format", "-f", help="Figure format: png (screen), svg or pdf (print, vector)."
            ),
        ] = FigureFormat.png,
        only: Annotated[
            list[str] | None,
            typer.Option(
                "--figure", help=f"Draw only this figure (repeatable): {', '.join(FIGURE_NAMES)}."
            ),
        ] = None,
        report: Annotated[
            bool,
            typer.Option(
                "--report", help="Also write report.html (figures, animation, metrics, scenario)."
            ),
        ] = False,
        quiet: Annotated[
            bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")
        ] = False,
        overwrite: Annotated[
            bool, typer.Option(help="Replace files in OUT that no phalanx command wrote (a "
                               "run's own figures are replaced without it).")
        ] = False,
    ):
        """Redraw the figures of a run from its result.nc, without rerunning.

        Writes trajectory, potential, shape_error, distances, inputs, speeds and controller
        as NAME.FORMAT into OUT (with --report, report.html too).
        """
        from phalanx.cli.app import UsageError, _claim, _out_dir, _say
        from phalanx.io.outputs import list_files

        names = list(only or FIGURE_NAMES)
        bad = [n for n in names if n not in FIGURE_NAMES]
        if bad:
            raise UsageError(
                f"--figure {bad[0]}: no such figure: use one of {', '.join(FIGURE_NAMES)}"
            )
        from phalanx.io.results import load_result

        res = load_result(result)
        folder = _out_dir(out if out is not None else result.parent)
        _claim(folder, [f"{n}.{fmt.value}" for n in names] + (["report.html"] if report else []),
               overwrite)
        from phalanx.io.plotting import write_all_figures

        written = write_all_figures(res.dataset, folder, fmt.value, names=names)
        if report:
            from phalanx.io.report import write_report

            figs = written if fmt.value != "pdf" else None
            written["report"] = write_report(res, folder, figures=figs)
        list_files(folder, [Path(p).relative_to(folder) for p in written.values()], "plot")
        _say(
            f"wrote {len(written)} files into {folder}: "
            + ", ".join(p.name for p in written.values()),
            quiet,
        )
