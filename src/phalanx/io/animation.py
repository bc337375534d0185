"""Animations of a run: GIF (Pillow) or MP4 (H.264 through imageio-ffmpeg's bundled ffmpeg).

Each frame shows the robots as oriented differential-drive bodies with their two wheels
and their look-ahead points z_i = (x_i + L cos theta_i, y_i + L sin theta_i) of eq. (10),
fading trails of the robot centres, the target polygon fitted (rotation and translation,
:func:`phalanx.model.geometry.fit_similarity`) to the current look-ahead points, the time and
the formation potential F(z) of (51), and a strip of F(t) with the current time marked.
Failed robots (held stationary) keep their colour and get a red cross. With the run's scene
(:mod:`phalanx.model.scene`, the dataset's attribute ``scene``) each robot's body disc moves
with it and the obstacles (filled grey) and the arena (a rectangle) are drawn, all inside
the frame's fixed limits.

Each robot carries its number. The time, the playback speed (simulated seconds per
second of animation, which varies with the time warp) and the potential are printed above
the arena, beside the title; the legend sits in a row under them, so that nothing is drawn
over the arena's corners at any frame size (the layout is computed in pixels for the
frame's size).

The frame count is bounded (``max_frames``) so that long runs give short files:

    frames = min(round(fps * duration), max_frames, number of recorded times)

and when fewer frames than ``fps * duration`` are drawn the frame rate is lowered so the
animation still lasts ``duration`` seconds.

Frames are spread over the run by a *time warp* (``warp``): with ``"motion"`` (the
default) frame k of n sits where the run's progress

    p(t) = (1 - w) S(t) / S(T) + w (t - t0) / (T - t0),   w = MOTION_TIME_SHARE,

reaches k / (n - 1), S(t) being the arc length of the motion up to t (the summed path
lengths of every robot's wheel-axle centre and look-ahead point, so that turning on the
spot counts too). Where the robots move fast the frames are dense, where they are still
the time runs fast; the share w of plain time keeps the clock moving over a still tail.
``"time"`` spreads the frames evenly in time.

>>> from phalanx.io.animation import animate
>>> info = animate("out/ex1/result.nc", "ex1.gif", fps=15, duration=6)   # doctest: +SKIP
>>> info.n_frames, info.fps
"""

from __future__ import annotations

import io
import math
import tempfile
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from phalanx.errors import PhalanxError

FORMATS = ("gif", "mp4")
DEFAULT_FPS = 20.0
DEFAULT_MAX_FRAMES = 300
#: longest default animation [s]: longer runs play faster than real time
DEFAULT_MAX_DURATION = 15.0
#: how frames are spread over a run: by the arc length of the motion, or evenly in time
WARPS = ("motion", "time")
#: share of plain time in the motion warp's progress (the rest: arc length of the motion)
MOTION_TIME_SHARE = 0.25


class AnimationError(PhalanxError, ValueError):
    """An animation that cannot be made as asked (bad format, option or output path)."""


@dataclass(frozen=True)
class AnimationInfo:
    """What was written: path, frame count, frame rate [1/s], length [s], size [px], times [s]."""

    path: Path | None
    n_frames: int
    fps: float
    duration_s: float
    size_px: int
    frame_times: np.ndarray


def motion_progress(ds, time_share: float = MOTION_TIME_SHARE) -> np.ndarray:
    """Progress (R,) of a run from 0 to 1 at its records, for the motion time warp:
    ``(1 - time_share) S(t) / S(T) + time_share (t - t0) / (T - t0)`` with S the arc length
    of the motion (the summed path lengths [m] of every robot's wheel-axle centre and
    look-ahead point). Plain time where nothing moves."""
    t = np.asarray(ds["time"].values, float)
    if len(t) < 2 or not t[-1] > t[0]:
        return np.linspace(0.0, 1.0, len(t))
    centres = np.stack([ds["x"].values, ds["y"].values], -1)
    step = np.linalg.norm(np.diff(centres, axis=0), axis=-1).sum(1)
    if "z" in ds:
        step = step + np.linalg.norm(np.diff(ds["z"].values, axis=0), axis=-1).sum(1)
    step = np.where(np.isfinite(step), step, 0.0)
    s = np.r_[0.0, np.cumsum(step)]
    clock = (t - t[0]) / (t[-1] - t[0])
    if not s[-1] > 0:
        return clock
    return (1 - time_share) * s / s[-1] + time_share * clock


def _spread(progress: np.ndarray, n: int) -> np.ndarray:
    """n distinct record indices (n <= len(progress)) at evenly spaced progress, the first
    and last records included."""
    r = len(progress)
    if n >= r:
        return np.arange(r)
    if n == 1:
        return np.array([r - 1])
    want = np.linspace(progress[0], progress[-1], n)
    idx = np.clip(np.searchsorted(progress, want, side="left"), 0, r - 1)
    idx[0], idx[-1] = 0, r - 1
    for k in range(1, n):  # distinct: push forward, then back from the end
        idx[k] = max(idx[k], idx[k - 1] + 1)
    for k in range(n - 2, -1, -1):
        idx[k] = min(idx[k], idx[k + 1] - 1)
    return idx


def frame_plan(
    n_records: int, t_end: float, *, fps: float = DEFAULT_FPS, duration: float | None = None,
    max_frames: int = DEFAULT_MAX_FRAMES, progress: np.ndarray | None = None,
) -> tuple[np.ndarray, float, float]:
    """Record indices of the frames, the frame rate [1/s] and the length [s] of an animation.

    n_records: recorded times in the run; t_end: simulated duration [s]; duration: length of
    the animation [s] (default: the simulated time, at most :data:`DEFAULT_MAX_DURATION`);
    progress: (n_records,) non-decreasing progress of the run (:func:`motion_progress`),
    frames at even steps of it; None: evenly over the records.
    """
    if not (fps > 0 and math.isfinite(fps)):
        raise AnimationError(f"fps = {fps}: use a positive frame rate, e.g. 20")
    if duration is not None and not (duration > 0 and math.isfinite(duration)):
        raise AnimationError(f"duration = {duration}: use a positive length in seconds")
    if max_frames < 1:
        raise AnimationError(f"max_frames = {max_frames}: use at least 1")
    if duration is None:
        duration = min(max(t_end, 1.0 / fps), DEFAULT_MAX_DURATION)
    n = int(max(1, min(round(fps * duration), max_frames, n_records)))
    if n < fps * duration - 0.5:  # bounded: keep the length, lower the rate
        fps = n / duration
    if progress is not None and len(progress) == n_records:
        idx = _spread(np.maximum.accumulate(np.asarray(progress, float)), n)
    else:
        idx = np.unique(np.round(np.linspace(0, n_records - 1, n)).astype(int))
    return idx, float(fps), float(len(idx) / fps)


def _pixel_size(size: int) -> int:
    """Frame side [px], a multiple of 16 (H.264 macro blocks), at least 160."""
    if size < 160 or size > 4096:
        raise AnimationError(f"size = {size}: use a frame side between 160 and 4096 pixels")
    return int(16 * round(size / 16))


class FrameRenderer:
    """Draws frames of one run with matplotlib (Agg); ``render(k)`` gives record k as
    an (H, W, 3) uint8 image. Artists are created once and updated, which keeps a frame
    at a few tens of milliseconds."""

    def __init__(self, ds, *, size: int = 640, trail: float | None = None):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.collections import LineCollection
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch, Polygon

        from phalanx.io import plotting as P

        self.ds = ds
        self.t = ds["time"].values
        self.x, self.y, self.th = ds["x"].values, ds["y"].values, ds["theta"].values
        self.z = ds["z"].values
        self.pot = ds["potential"].values
        self.n = self.x.shape[1]
        self.fail_time = ds["fail_time"].values if "fail_time" in ds else np.full(self.n, np.inf)
        t_end = float(self.t[-1]) if len(self.t) else 0.0
        self.trail = max(t_end / 4, 1e-9) if trail is None else float(trail)
        self.rsize = 1.4 * P.robot_size(ds)  # a little larger than in still figures
        self._rgb = np.array([P.robot_color(i)[:3] for i in range(self.n)], float)
        self.size = size
        self._P = P
        with P.style():
            self.fig = fig = plt.figure(figsize=(size / 100, size / 100), dpi=100)
            ax = fig.add_axes([0.1, 0.3, 0.86, 0.64])
            axp = fig.add_axes([0.1, 0.07, 0.86, 0.15])
        self.ax, self.axp = ax, axp
        self.frame_times = None  # the times of the frames, for the playback speed
        scene = P.scene_of(ds)
        rho = None if scene is None else np.asarray(scene.radius, float)
        if rho is not None and len(rho) != self.n:
            rho = None
        # fixed limits over the whole run (centres, look-ahead points, final fitted target,
        # obstacles and arena)
        pts = np.concatenate([
            np.stack([self.x.ravel(), self.y.ravel()], 1), self.z.reshape(-1, 2),
            P.fitted_target_ring(ds, self.z[-1]),
            *([] if scene is None else [P.scene_points(scene)]),
        ])
        lo, hi = np.nanmin(pts, 0), np.nanmax(pts, 0)
        reach = 2 * self.rsize + (0.0 if rho is None or not len(rho) else float(rho.max()))
        c, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 0.2) * 1.12 + reach
        ax.set_xlim(c[0] - half, c[0] + half)
        ax.set_ylim(c[1] - half, c[1] + half)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x [m]", fontsize=9)
        ax.set_ylabel("y [m]", fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(True, alpha=0.3)
        self.title = fig.text(8 / size, 1 - 6 / size, str(ds.attrs.get("title", "run")),
                              ha="left", va="top", fontsize=10)
        scene_handles = [] if scene is None else P.draw_scene(ax, scene, zorder=0.5)
        self.discs = None
        if rho is not None and self.n:
            self.discs = P.body_discs(ax, np.c_[self.x[0], self.y[0]], rho,
                                      [P.robot_color(i) for i in range(self.n)], filled=True,
                                      zorder=0.8)
            scene_handles.append(Patch(facecolor=(0.5, 0.5, 0.5, 0.18), edgecolor="0.4",
                                       label="body"))
        self.trails = LineCollection([], linewidths=1.4, zorder=2)
        ax.add_collection(self.trails)
        (self.ring,) = ax.plot([], [], "k--", lw=1.0, zorder=1)
        self.bodies, self.wheels, self.crosses = [], [], []
        for i in range(self.n):
            col = P.robot_color(i)
            b = Polygon(np.zeros((5, 2)), closed=True, facecolor=col, edgecolor="k", lw=0.7,
                        zorder=4)
            ax.add_patch(b)
            self.bodies.append(b)
            ws = [
                Polygon(
                    np.zeros((4, 2)), closed=True, facecolor="k", edgecolor="k", lw=0.4, zorder=4
                )
                for _ in range(2)
            ]
            for w in ws:
                ax.add_patch(w)
            self.wheels.append(ws)
        self.rods = LineCollection([], colors="0.25", linewidths=0.7, zorder=5)
        ax.add_collection(self.rods)
        self.look = ax.scatter(
            np.zeros(self.n),
            np.zeros(self.n),
            s=14,
            zorder=6,
            c=[P.robot_color(i) for i in range(self.n)],
            edgecolors="k",
            linewidths=0.5,
        )
        (self.cross,) = ax.plot([], [], "x", color=P.FAILED_MARK, ms=10, mew=2.2, zorder=7)
        # robot numbers, beside each body (up and to the right, clear of its trail's end)
        self.numbers = [
            ax.text(0, 0, str(i + 1), fontsize=7, fontweight="bold", color=P.robot_color(i),
                    ha="left", va="bottom", zorder=8, clip_on=True)
            for i in range(self.n if self.n <= 50 else 0)
        ]
        self.text = fig.text(
            1 - 8 / size, 1 - 6 / size, "", ha="right", va="top", fontsize=8,
            family="monospace",
        )
        handles = [
            Line2D([], [], color="k", ls="--", lw=1.0, label="target (fitted)"),
            Line2D([], [], marker="o", ls="none", mfc="w", mec="k", ms=4, label="look-ahead point"),
        ]
        if np.isfinite(self.fail_time).any():
            handles.append(
                Line2D([], [], marker="x", ls="none", color=P.FAILED_MARK, mew=2, label="failed")
            )
        handles += scene_handles
        self._handles = handles
        # potential strip
        pot = P._positive(self.pot)
        axp.semilogy(self.t, pot, color="0.75", lw=1.0)
        (self.pot_done,) = axp.semilogy([], [], color="C0", lw=1.4)
        (self.pot_dot,) = axp.semilogy([], [], "o", color="C0", ms=4)
        self._pot = pot
        axp.set_xlim(self.t[0], max(self.t[-1], self.t[0] + 1e-9))
        axp.set_xlabel("time [s]", fontsize=8)
        axp.set_ylabel("F [m$^4$]", fontsize=8)
        axp.tick_params(labelsize=7)
        axp.grid(True, alpha=0.3)
        self._layout(axp)
        dt = np.diff(self.t)
        # enough decimals to tell consecutive records apart (dt = 0.01 s: two)
        step = float(np.median(dt)) if len(dt) else 0.01
        self._t_decimals = int(min(4, max(1, math.ceil(-math.log10(max(step, 1e-9)) - 1e-6))))
        # Blitting: draw the static parts (axes, ticks, legend, grey F(t)) once, then only the
        # moving artists on a copy of that background in each frame.
        # (drawn in this order: the discs under everything else that moves)
        self.moving = [
            *([] if self.discs is None else [self.discs]),
            self.ring,
            self.trails,
            *self.bodies,
            *(w for ws in self.wheels for w in ws),
            self.rods,
            self.look,
            self.cross,
            *self.numbers,
            self.text,
            self.pot_done,
            self.pot_dot,
        ]
        for a in self.moving:
            a.set_animated(True)
        fig.canvas.draw()
        self._background = fig.canvas.copy_from_bbox(fig.bbox)

    def _layout(self, axp) -> None:
        """Place the title line, the legend row, the arena and the F(t) strip for this
        frame size, from the sizes of their texts in pixels: nothing overlaps and every
        label stays inside the frame."""
        fig, ax, size = self.fig, self.ax, self.size
        r = fig.canvas.get_renderer()
        # the title line, and the text beside it at its tallest (two lines with failures)
        self.text.set_text("t\nfailed" if np.isfinite(self.fail_time).any() else "t")
        line = max(self.title.get_window_extent(r).height,
                   self.text.get_window_extent(r).height)
        self.text.set_text("")
        top = 6 + line + 4  # px from the top
        # the legend in a row under the title: as many columns as fit the width
        self.legend = None
        for ncol in range(len(self._handles), 0, -1):
            if self.legend is not None:
                self.legend.remove()
            self.legend = fig.legend(
                handles=self._handles, loc="upper center", ncols=ncol, fontsize=7,
                frameon=False, handlelength=1.6, columnspacing=1.0, borderaxespad=0.0,
                bbox_to_anchor=(0.5, 1 - top / size), bbox_transform=fig.transFigure,
            )
            box = self.legend.get_window_extent(r)
            if box.width <= size - 12:
                break
        top += (box.height if self._handles else 0) + 6
        strip = max(40.0, 0.13 * size)
        below, left = 36.0, 58.0  # px under an axes and left of it, first guesses
        for _ in range(2):  # place, measure the tick labels and axis labels, place again
            bottom = 4 + below
            arena_bottom = bottom + strip + below
            h = size - top - arena_bottom
            w = size - left - 10
            ax.set_position([left / size, arena_bottom / size, w / size, max(h, 20) / size])
            axp.set_position([left / size, bottom / size, w / size, strip / size])
            below = 4 + max(a.get_window_extent(r).y0 - a.xaxis.get_tightbbox(r).y0
                            for a in (ax, axp))
            left = 6 + max(a.get_window_extent(r).x0 - a.yaxis.get_tightbbox(r).x0
                           for a in (ax, axp))

    def render(self, k: int) -> np.ndarray:
        """Frame of record k: (size, size, 3) uint8 RGB."""
        P = self._P
        t = float(self.t[k])
        failed = self.fail_time <= t
        k0 = int(np.searchsorted(self.t, t - self.trail))
        idx = np.arange(k0, k + 1)
        if len(idx) > 80:
            idx = np.unique(np.r_[np.round(np.linspace(k0, k, 80)).astype(int), k])
        if len(idx) >= 2:
            age = (t - self.t[idx[1:]]) / max(self.trail, 1e-12)
            alpha = np.clip(1.0 - age, 0.05, 1.0) * 0.9
            # (robot, segment, end, xy) -> one segment list; colours as one (n, 4) array
            p = np.stack([self.x[idx].T, self.y[idx].T], -1)
            segs = np.stack([p[:, :-1], p[:, 1:]], 2).reshape(-1, 2, 2)
            cols = np.concatenate(
                [np.repeat(self._rgb, len(alpha), 0), np.tile(alpha, self.n)[:, None]], 1
            )
            self.trails.set_segments(segs)
            self.trails.set_color(cols)
        else:
            self.trails.set_segments([])
            self.trails.set_color("none")
        for i in range(self.n):
            xi, yi, ti = self.x[k, i], self.y[k, i], self.th[k, i]
            self.bodies[i].set_xy(P.robot_outline(xi, yi, ti, self.rsize))
            self.bodies[i].set_facecolor(P.robot_color(i))
            for w, pts in zip(self.wheels[i], P.robot_wheels(xi, yi, ti, self.rsize), strict=True):
                w.set_xy(pts)
        if self.discs is not None:
            self.discs.set_offsets(np.c_[self.x[k], self.y[k]])
        zk = self.z[k]
        self.rods.set_segments(np.stack([np.stack([self.x[k], self.y[k]], 1), zk], 1))
        self.look.set_offsets(zk)
        self.cross.set_data(self.x[k, failed], self.y[k, failed])
        off = 1.1 * self.rsize
        for i, num in enumerate(self.numbers):
            num.set_position((self.x[k, i] + off, self.y[k, i] + off))
        ring = P.fitted_target_ring(self.ds, zk)
        self.ring.set_data(ring[:, 0], ring[:, 1])
        nf = int(failed.sum())
        self.text.set_text(
            f"t = {t:.{self._t_decimals}f} s{self._speed(k)}  F = {self.pot[k]:.2e} m^4"
            + (f"\nfailed: {', '.join(str(i + 1) for i in np.nonzero(failed)[0])}" if nf else "")
        )
        self.pot_done.set_data(self.t[: k + 1], self._pot[: k + 1])
        self.pot_dot.set_data([t], [self._pot[k]])
        canvas = self.fig.canvas
        canvas.restore_region(self._background)
        for a in self.moving:
            (a.axes or self.fig).draw_artist(a)
        buf = np.asarray(canvas.buffer_rgba())
        return np.ascontiguousarray(buf[..., :3])

    def _speed(self, k: int) -> str:
        """`` (0.05×)``: simulated seconds per second of animation at record k, when the
        frames are known (:attr:`frame_times` [s] and :attr:`fps`)."""
        ft, fps = self.frame_times, getattr(self, "fps", None)
        if ft is None or fps is None or len(ft) < 2:
            return ""
        j = int(np.clip(np.searchsorted(ft, self.t[k]), 1, len(ft) - 1))
        rate = float(ft[j] - ft[j - 1]) * fps
        return f" ({rate:.2g}×)"

    def close(self):
        import matplotlib.pyplot as plt

        plt.close(self.fig)


def _to_rgb(color) -> tuple[float, float, float]:
    """A matplotlib colour as (r, g, b) in [0, 1]."""
    from matplotlib.colors import to_rgb

    return to_rgb(color)


def _gif_bytes(frames, fps: float) -> bytes:
    from PIL import Image

    ms = max(20, round(100.0 / fps) * 10)  # GIF delays are in 1/100 s; 20 ms is the floor
    # Adaptive palette per frame, quantised as frames arrive (P images are a third of RGB).
    ims = [
        Image.fromarray(f).quantize(
            colors=255, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE
        )
        for f in frames
    ]
    buf = io.BytesIO()
    ims[0].save(
        buf,
        format="GIF",
        save_all=True,
        append_images=ims[1:],
        duration=ms,
        loop=0,
        optimize=False,
        disposal=1,
    )
    return buf.getvalue()


def _write_mp4(frames, path: Path, fps: float, size: int) -> None:
    try:
        import imageio_ffmpeg
    except ImportError:
        raise AnimationError(
            f"{path.name}: MP4 needs the 'video' extra (imageio_ffmpeg is not installed): "
            "pip install 'phalanx[video]', or write a .gif"
        ) from None

    w = imageio_ffmpeg.write_frames(
        str(path),
        (size, size),
        fps=fps,
        codec="libx264",
        pix_fmt_in="rgb24",
        pix_fmt_out="yuv420p",
        quality=7,
        macro_block_size=16,
        ffmpeg_log_level="error",
        output_params=["-movflags", "+faststart"],
    )
    with warnings.catch_warnings():
        # JAX warns on every fork; this one is fork + exec of ffmpeg (no Python in the child)
        warnings.filterwarnings(
            "ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning
        )
        w.send(None)  # starts ffmpeg
    try:
        for f in frames:
            w.send(np.ascontiguousarray(f))
    finally:
        w.close()


def _check_output(path: Path) -> str:
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in FORMATS:
        raise AnimationError(
            f"--out {path}: unknown animation format '{path.suffix}': "
            "end the name with .gif or .mp4"
        )
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise AnimationError(
            f"--out {path}: cannot create the folder {path.parent} ({e.strerror}): "
            "choose a writable path"
        ) from e
    import os

    if not os.access(path.parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise AnimationError(
            f"--out {path}: the folder {path.parent} is not writable: choose a writable path"
        )
    return fmt


def _frames(renderer: FrameRenderer, idx, on_frame):
    for j, k in enumerate(idx):
        yield renderer.render(int(k))
        if on_frame is not None:
            on_frame(j + 1, len(idx))


def _prepare(run, *, fps, duration, max_frames, size, trail, until, warp="motion"):
    """Validated options: (dataset cut at ``until``, record indices, fps, length [s], size [px])."""
    from phalanx.io.plotting import as_dataset

    ds = as_dataset(run)
    size = _pixel_size(int(size))
    if trail is not None and not (trail >= 0 and math.isfinite(trail)):
        raise AnimationError(f"trail = {trail}: use a length in seconds >= 0")
    t = ds["time"].values
    if until is not None:
        if not (until > t[0] and math.isfinite(until)):
            raise AnimationError(f"until = {until}: use a time [s] after the start of the run")
        # times are sums of dt: allow for the rounding of "until = 1.0" against
        # t = 1.0000000000000007
        cut = int(np.searchsorted(t, until + 1e-9 * max(1.0, abs(until)), side="right"))
        ds = ds.isel(time=slice(0, cut))
        t = ds["time"].values
    if warp not in WARPS:
        raise AnimationError(f"warp = {warp!r}: use one of {', '.join(WARPS)}")
    idx, fps, length = frame_plan(
        len(t),
        float(t[-1]) if len(t) else 0.0,
        fps=fps,
        duration=duration,
        max_frames=int(max_frames),
        progress=motion_progress(ds) if warp == "motion" else None,
    )
    return ds, idx, fps, length, size


def _renderer(ds, idx, fps, size, trail) -> FrameRenderer:
    r = FrameRenderer(ds, size=size, trail=trail)
    r.frame_times, r.fps = ds["time"].values[idx], fps
    return r


def render_animation(
    run,
    fmt: str = "gif",
    *,
    fps: float = DEFAULT_FPS,
    duration: float | None = None,
    max_frames: int = DEFAULT_MAX_FRAMES,
    size: int = 640,
    trail: float | None = None,
    until: float | None = None,
    on_frame: Callable[[int, int], None] | None = None,
    warp: str = "motion",
) -> tuple[bytes, AnimationInfo]:
    """An animation of a run as bytes, and what it holds.

    See the module docstring for how the frame count is chosen.

    Parameters
    ----------
    run : xarray.Dataset, Result or path
        The run (a Dataset, a :class:`phalanx.io.results.Result` or a result.nc path).
    fmt : str
        ``gif`` or ``mp4``.
    fps : float
        Frames per second [1/s].
    duration : float or None
        Length [s]; None: the simulated time, at most :data:`DEFAULT_MAX_DURATION`.
    max_frames : int
        Bound on the frame count.
    size : int
        Frame side [px], rounded to a multiple of 16.
    trail : float or None
        Length of the fading trails [s of simulated time]; None: a quarter of the run.
    until : float or None
        Animate only up to this simulated time [s].
    on_frame : callable or None
        ``on_frame(i, n)``, called after each frame.
    warp : str
        ``"motion"``: frames spread by the arc length of the motion (dense where the
        robots move); ``"time"``: evenly in time (see the module docstring).

    Returns
    -------
    tuple
        ``(bytes, AnimationInfo)`` (the info's ``path`` is None).

    Raises
    ------
    AnimationError
        One line, for an unknown format or a bad option.
    """
    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise AnimationError(f"format {fmt!r}: use gif or mp4")
    ds, idx, fps, length, size = _prepare(
        run, fps=fps, duration=duration, max_frames=max_frames, size=size, trail=trail,
        until=until, warp=warp,
    )
    r = _renderer(ds, idx, fps, size, trail)
    try:
        if fmt == "gif":
            data = _gif_bytes(_frames(r, idx, on_frame), fps)
        else:
            with tempfile.TemporaryDirectory() as d:
                p = Path(d) / "a.mp4"
                _write_mp4(_frames(r, idx, on_frame), p, fps, size)
                data = p.read_bytes()
    finally:
        r.close()
    return data, AnimationInfo(None, len(idx), fps, length, size, ds["time"].values[idx])


def animate(
    run,
    path: str | Path,
    *,
    fps: float = DEFAULT_FPS,
    duration: float | None = None,
    max_frames: int = DEFAULT_MAX_FRAMES,
    size: int = 640,
    trail: float | None = None,
    until: float | None = None,
    on_frame: Callable[[int, int], None] | None = None,
    warp: str = "motion",
) -> AnimationInfo:
    """Write an animation of a run to a file.

    Parameters
    ----------
    run : xarray.Dataset, Result or path
        The run.
    path : str or Path
        ``.gif`` or ``.mp4``; its folder is created.
    fps, duration, max_frames, size, trail, until, on_frame, warp
        As in :func:`render_animation`.

    Returns
    -------
    AnimationInfo
        The path, frame count, frame rate and length.

    Raises
    ------
    AnimationError
        One line, for an unknown suffix, a bad option or an unwritable folder.
    """
    path = Path(path)
    fmt = _check_output(path)
    ds, idx, fps, length, size = _prepare(
        run, fps=fps, duration=duration, max_frames=max_frames, size=size, trail=trail,
        until=until, warp=warp,
    )
    r = _renderer(ds, idx, fps, size, trail)
    try:
        if fmt == "mp4":  # ffmpeg writes the file itself, frames streamed to it
            _write_mp4(_frames(r, idx, on_frame), path, fps, size)
        else:
            path.write_bytes(_gif_bytes(_frames(r, idx, on_frame), fps))
    finally:
        r.close()
    return AnimationInfo(path, len(idx), fps, length, size, ds["time"].values[idx])


def show(
    run,
    *,
    fps: float = 10.0,
    duration: float | None = None,
    max_frames: int = 60,
    size: int = 400,
    trail: float | None = None,
    until: float | None = None,
    warp: str = "motion",
):
    """An animation of a run for a notebook: a GIF shown inline.

    IPython is not a dependency of phalanx: with IPython installed the answer is an
    ``IPython.display.HTML`` (an ``<img>`` holding the GIF), which a notebook shows where
    it is the cell's last value; without IPython it is the GIF's bytes.

    Parameters
    ----------
    run : xarray.Dataset, Result or path
        The run.
    fps, duration, max_frames, size, trail, until, warp
        As in :func:`render_animation` (smaller defaults: a notebook's preview).

    Returns
    -------
    IPython.display.HTML or bytes

    Raises
    ------
    AnimationError
        One line, for a bad option.
    """
    import base64

    data, _ = render_animation(
        run, "gif", fps=fps, duration=duration, max_frames=max_frames, size=size,
        trail=trail, until=until, warp=warp,
    )
    try:
        from IPython.display import HTML
    except ImportError:
        return data
    src = "data:image/gif;base64," + base64.b64encode(data).decode("ascii")
    return HTML(f'<img src="{src}" alt="animation of the run" style="max-width:{size}px">')
