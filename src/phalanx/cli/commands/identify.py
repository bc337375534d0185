"""``phalanx identify``: fit m and J of (9) (and the wheel speed limit where it shows) to a
recorded run or a result.nc, and write a robot preset scenarios can use."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    """Add ``identify`` to the command line ``app``."""

    @app.command()
    def identify(
        source: Annotated[Path, typer.Argument(
            help="A rosbag2 (Odometry and WrenchStamped topics) or a result.nc.",
            metavar="BAG_OR_RESULT")],
        out: Annotated[Path, typer.Option(
            "--out", "-o", help="The preset file to write (a scenario TOML).")
        ] = Path("preset.toml"),
        preset: Annotated[str | None, typer.Option(
            "--preset", help="The robots' base preset (wheel geometry, limits); default: "
                             "the run's, or turtlebot3_burger for a bag.")] = None,
        formation: Annotated[Path | None, typer.Option(
            "--formation", help="A scenario whose formation, controller and simulation the "
                                "preset file keeps (default: the run's, or a 1 m hexagon).")
        ] = None,
        level: Annotated[float, typer.Option(
            "--level", help="Confidence level of the intervals.")] = 0.95,
        topics: Annotated[str | None, typer.Option(
            "--topics", help="Comma-separated bag topics to read.")] = None,
        robots: Annotated[str | None, typer.Option(
            "--robots", help="Comma-separated robot names to use (bag).")] = None,
        clock: Annotated[str, typer.Option(
            "--clock", help="Bag times: header stamps (header) or receive times (bag).")
        ] = "header",
        overwrite: Annotated[bool, typer.Option(
            "--overwrite", help="Replace OUT if it exists.")] = False,
        quiet: Annotated[bool, typer.Option(
            "--quiet", "-q", help="Print nothing but errors.")] = False,
    ):
        """Fit m v' = F and J omega' = tau to measured velocities and inputs by least squares;
        print m and J with confidence intervals; write them as a robot preset (a scenario
        file whose [robots] has the base preset and the fitted m, J).

        The wheel speed limit is reported where the data show saturation (then the samples
        at the limit are left out of the fit).
        """
        import json

        from phalanx.cli.app import UsageError, _say
        from phalanx.cli.commands.import_bag import _names
        from phalanx.studies.identify import identify_bag, identify_result, write_preset

        if out.exists() and not overwrite:
            raise UsageError(f"--out {out}: exists already: give --overwrite or a new file")
        if out.exists() and out.is_dir():
            raise UsageError(f"--out {out}: is a folder: give a .toml file name")
        if not out.parent.exists():
            raise UsageError(f"--out {out}: the folder {out.parent} does not exist: create it")
        if clock not in ("header", "bag"):
            raise UsageError(f"--clock {clock}: use header or bag")
        base = None
        if formation is not None:
            from phalanx.config.scenario import load_scenario

            base = json.loads(load_scenario(formation).model_dump_json())
        if source.suffix == ".nc" and source.is_file():
            from phalanx.io.results import load_result

            res = load_result(source)
            ident = identify_result(res, preset=preset, level=level)
            if base is None:
                base = res.scenario
        else:
            ident = identify_bag(source, preset=preset or "turtlebot3_burger", level=level,
                                 topics=_names(topics), robots=_names(robots), clock=clock)
        write_preset(ident, out, base)
        pct = int(round(100 * level))
        m, J = ident.m, ident.J
        _say(f"m = {m.value:.5g} kg ({pct} % interval {m.low:.5g} .. {m.high:.5g}), "
             f"J = {J.value:.5g} kg m^2 ({J.low:.5g} .. {J.high:.5g}) from {m.samples} samples",
             quiet)
        if ident.max_wheel_speed is not None:
            _say(f"wheel speed limit seen: {ident.max_wheel_speed:.4g} rad/s", quiet)
        _say(f"wrote {out}", quiet)
