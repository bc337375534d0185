"""``phalanx import-bag``: a recorded run (a ROS 2 bag) judged as ``phalanx run`` judges a
simulated one: result.nc, metrics.json, figures and report.html."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def _names(text: str | None) -> list[str] | None:
    if text is None:
        return None
    names = [t.strip() for t in text.split(",") if t.strip()]
    return names or None


def register(app: typer.Typer) -> None:
    """Add ``import-bag`` to the command line ``app``."""

    @app.command("import-bag")
    def import_bag(
        bag: Annotated[Path, typer.Argument(help="A rosbag2 folder (or its .mcap file).")],
        formation: Annotated[str, typer.Option(
            "--formation", help="A scenario TOML file (robots, formation, controller) or a "
                                "shape name (hexagon, polygon, line).")],
        out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path("out"),
        topics: Annotated[str | None, typer.Option(
            "--topics", help="Comma-separated topics to read (pose topics: Odometry, "
                             "PoseStamped, /tf; Twist topics as commands); default: all of "
                             "those types.")] = None,
        robots: Annotated[str | None, typer.Option(
            "--robots", help="Comma-separated robot names (topic namespaces or frame "
                             "prefixes), in formation order; default: all, in natural "
                             "order.")] = None,
        rate: Annotated[float | None, typer.Option(
            "--rate", help="Rate of the common clock [Hz]; default: the slowest pose "
                           "topic's.")] = None,
        clock: Annotated[str, typer.Option(
            "--clock", help="Times from the messages' header stamps (header) or the bag's "
                            "receive times (bag).")] = "header",
        preset: Annotated[str, typer.Option(
            "--preset", help="Robot preset with a shape name (m, J for the inputs).")
        ] = "turtlebot3_burger",
        radius: Annotated[float, typer.Option(
            "--radius", help="Formation radius [m] with a shape name.")] = 1.0,
        overwrite: Annotated[bool, typer.Option(
            "--overwrite", help="Replace an earlier run in OUT.")] = False,
        quiet: Annotated[bool, typer.Option(
            "--quiet", "-q", help="Print nothing but errors.")] = False,
    ):
        """Read a recorded run and write result.nc, metrics.json, figures and report.html
        into OUT, as 'phalanx run' does.

        Poses come from Odometry, PoseStamped or TF, commands from Twist topics; the robots
        are resampled to one clock; inputs (F, tau) are those that moved the recorded
        velocities under the scenario's m and J. Gaps and clock jumps are printed and kept
        in the result. Nothing is written into OUT unless the whole import succeeds.
        """
        from phalanx.cli.app import UsageError, _enable_x64, _open_out, _print_metrics, _say
        from phalanx.io import outputs
        from phalanx.io.bags import BagError
        from phalanx.live import result_of_bag

        if clock not in ("header", "bag"):
            raise UsageError(f"--clock {clock}: use header or bag")
        if rate is not None and not rate > 0:
            raise UsageError(f"--rate {rate}: give a rate > 0 [Hz]")
        if not radius > 0:
            raise UsageError(f"--radius {radius}: give a radius > 0 [m]")
        from phalanx.model.robots import PRESETS

        if preset not in PRESETS:
            raise UsageError(f"--preset {preset}: use one of {', '.join(PRESETS)}")
        _enable_x64()
        try:
            res, tracks = result_of_bag(bag, formation, topics=_names(topics),
                                        robots=_names(robots), clock=clock, rate=rate,
                                        preset=preset, radius=radius)
        except ValueError as e:
            if isinstance(e, BagError):
                raise
            raise BagError(" ".join(str(e).split())) from None
        for line in tracks.gaps:
            typer.echo(f"warning: {line}", err=True)
        import json

        from phalanx.config.scenario import scenario_from_dict

        scenario = scenario_from_dict(json.loads(res.dataset.attrs["scenario"]), str(bag))
        staged = _open_out(out, overwrite, "import-bag")
        try:
            plan = outputs.plan_outputs(scenario.outputs, source=str(bag))
            outputs.write_outputs(res, plan, staged.path)
            staged.commit({"scenario": scenario.name})
        finally:
            staged.discard()
        if not quiet:
            _print_metrics(res.metrics)
        _say(f"wrote {out}/result.nc, metrics.json, figures ({len(tracks.robots)} robots: "
             f"{', '.join(tracks.robots)})", quiet)
