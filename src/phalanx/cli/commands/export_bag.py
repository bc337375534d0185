"""``phalanx export-bag``: a run's result.nc as a ROS 2 bag (MCAP or sqlite3)."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer


class Storage(StrEnum):
    mcap = "mcap"
    sqlite3 = "sqlite3"


def register(app: typer.Typer) -> None:
    """Add ``export-bag`` to the command line ``app``."""

    @app.command("export-bag")
    def export_bag(
        result: Annotated[Path, typer.Argument(help="A result.nc written by 'phalanx run'.")],
        out: Annotated[Path, typer.Argument(help="The bag folder to make (must not exist).")],
        storage: Annotated[Storage, typer.Option(
            "--storage", help="rosbag2 storage: mcap (ROS 2's default) or sqlite3.")
        ] = Storage.mcap,
        namespace: Annotated[str, typer.Option(
            "--namespace", help="Each robot's namespace; {i} is its number from 1.")
        ] = "robot_{i}",
        odom_frame: Annotated[str, typer.Option(
            "--odom-frame", help="The fixed frame of the poses.")] = "odom",
        base_frame: Annotated[str, typer.Option(
            "--base-frame", help="Each robot's body frame, as {namespace}/{base_frame}.")
        ] = "base_link",
        start: Annotated[float, typer.Option(
            "--start", help="Stamp of the run's t = 0 [s since the epoch].")] = 0.0,
        quiet: Annotated[bool, typer.Option(
            "--quiet", "-q", help="Print nothing but errors.")] = False,
    ):
        """Write a run as a rosbag2: per robot /NS/odom (Odometry) and /NS/cmd_vel (Twist),
        /tf (odom -> NS/base_link), /phalanx/lookahead and /phalanx/target_formation
        (MarkerArray), /clock.

        Readable by ros2 bag, Foxglove and PlotJuggler; needs the rosbags library (pip
        install "phalanx[ros]"). The bag is written beside OUT and renamed into place when
        complete.
        """
        from phalanx.cli.app import _say
        from phalanx.io.bags import export_bag as write_bag
        from phalanx.io.results import load_result

        res = load_result(result)
        counts = write_bag(res, out, storage=storage.value, namespace=namespace,
                           odom_frame=odom_frame, base_frame=base_frame, start=start)
        total = sum(c for _, c in counts.values())
        _say(f"wrote {out} ({storage.value}): {total} messages on {len(counts)} topics", quiet)
