"""``phalanx animate``: an animation (GIF or MP4) of a run from its result.nc."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def animate(
        result: Annotated[Path, typer.Argument(help="A result.nc written by 'phalanx run'.")],
        out: Annotated[
            Path | None,
            typer.Option(
                "--out",
                "-o",
                metavar="FILE",
                help="Output file, .gif or .mp4 (default: animation.gif beside RESULT).",
            ),
        ] = None,
        fps: Annotated[float, typer.Option(help="Frames per second.")] = 20.0,
        duration: Annotated[
            float | None,
            typer.Option(
                help="Length of the animation in seconds "
                "(default: the simulated time, at most 15 s)."
            ),
        ] = None,
        max_frames: Annotated[
            int,
            typer.Option(
                help="At most this many frames; above it the frame rate is lowered "
                "to keep the length."
            ),
        ] = 300,
        size: Annotated[
            int, typer.Option(help="Frame width and height in pixels (a multiple of 16).")
        ] = 640,
        trail: Annotated[
            float | None,
            typer.Option(
                help="Length of the fading trails in seconds of simulated time "
                "(default: a quarter of the run)."
            ),
        ] = None,
        until: Annotated[
            float | None,
            typer.Option(help="Animate the run only up to this simulated time, in seconds."),
        ] = None,
        warp: Annotated[
            str,
            typer.Option(
                metavar="motion|time",
                help="How frames are spread over the run: 'motion', by the arc length of the "
                "robots' motion (dense where they move, fast where they are still), or "
                "'time', evenly in time.",
            ),
        ] = "motion",
        quiet: Annotated[
            bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")
        ] = False,
        overwrite: Annotated[
            bool, typer.Option(help="Replace FILE when no phalanx command wrote it (an "
                               "animation phalanx wrote is replaced without it).")
        ] = False,
    ):
        """Animate a run from its result.nc into a GIF or an MP4.

        Robots are drawn as differential-drive bodies with wheels and look-ahead points,
        with fading trails, the target shape fitted to the current positions, the time and
        the potential; each robot carries its number, failed robots are crossed. GIF
        through Pillow, MP4 (H.264) through imageio-ffmpeg's own ffmpeg (the 'video' extra:
        pip install 'phalanx[video]'). Frames are spread by the robots' motion (--warp).
        """
        from phalanx.cli.app import _say, show_progress
        from phalanx.io.animation import animate as make_animation
        from phalanx.io.outputs import list_files, unlisted_files
        from phalanx.io.results import load_result

        target = out if out is not None else result.parent / "animation.gif"
        if target.is_dir():
            from phalanx.cli.app import UsageError

            raise UsageError(f"--out {target}: is a folder: give a file, e.g. {target}/run.gif")
        if not overwrite and unlisted_files(target.parent, [target.name]):
            from phalanx.cli.app import UsageError

            raise UsageError(f"--out {target}: the file exists and no phalanx command wrote it: "
                             "add --overwrite to replace it, or choose another name")
        res = load_result(result)
        kw = {
            "fps": fps,
            "duration": duration,
            "max_frames": max_frames,
            "size": size,
            "trail": trail,
            "until": until,
            "warp": warp,
        }
        if show_progress(quiet):
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

            with Progress(
                "[bold]frames",
                BarColumn(),
                MofNCompleteColumn(),
                TimeRemainingColumn(),
                console=Console(stderr=True),
                transient=True,
            ) as p:
                task = p.add_task("frames", total=None)
                info = make_animation(
                    res, target, **kw, on_frame=lambda i, n: p.update(task, completed=i, total=n)
                )
        else:
            info = make_animation(res, target, **kw)
        list_files(Path(info.path).parent, [Path(info.path).name], "animate")
        _say(
            f"wrote {info.path} ({info.n_frames} frames at {info.fps:.3g} fps, "
            f"{info.duration_s:.3g} s, "
            f"{info.size_px}x{info.size_px} px, t = {info.frame_times[0]:.3g} to "
            f"{info.frame_times[-1]:.3g} s)",
            quiet,
        )
