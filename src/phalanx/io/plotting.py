"""Figures of a run, like the paper's Figs 3-5, drawn from its saved result.

Every function takes a run's :class:`xarray.Dataset` (``result.dataset``) or
:class:`~phalanx.io.records.Records` (``result.records``), a
:class:`phalanx.io.results.Result`, or the path of a ``result.nc``, so any figure can be
redrawn from a file without rerunning. The figures share one style (:data:`STYLE`,
:func:`style`): SI units on every axis label, a legend outside the axes (it covers no
data), one colour per robot in every figure (:func:`robot_color`; a failed robot keeps it
and gets a red cross), sizes that read in print and on screen.

Signals with a transient orders of magnitude above their tail (inputs, speeds) are drawn on
symmetric log axes with ticks at 0 and whole decades only (:func:`symlog_axis`). When the
action is over within :data:`ZOOM_WHEN_WITHIN` of the run (:func:`action_end`: every
signal within :data:`ACTION_FRACTION` of its largest deviation from its final value),
``inputs``, ``speeds`` and ``distances`` get two time axes, the first 1.5 times that time
(rounded up, :func:`time_zoom`) beside the whole run.

=================  ===========================================================  ==============
name               what                                                          paper
=================  ===========================================================  ==============
``trajectory``     paths of the robot centres, start (hollow) and end (filled)  Figs 3a-5a
                   poses as differential-drive bodies, fitted target polygon;
                   body discs (footprints) at start and end, obstacles, arena
``potential``      formation potential F(z(t)) (51) on a log axis                Figs 3b-5b
``shape_error``    RMS shape error [m] with the settling threshold and time
``distances``      every pair's distance |z_i - z_j| [m] with its target
``inputs``         force F [N] and torque tau [N m] reaching each robot
``speeds``         forward speed v [m/s] and turn rate omega [rad/s]
``controller``     norms of the controller's recorded diagnostics (``ctrl_*``)
=================  ===========================================================  ==============

The run's scene (its dataset's attribute ``scene``, :mod:`phalanx.model.scene`) is drawn
where there is one: obstacles (discs and convex polygons) filled grey, the arena as a
rectangle, and each robot's body as a disc of its radius about its wheel-axle centre.
Result files without a scene (earlier versions) are drawn without them.

matplotlib's Agg backend is used (no screen needed).
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.layout_engine import TightLayoutEngine
from matplotlib.patches import Polygon

from phalanx.io.numbers import format_number
from phalanx.model.geometry import fit_similarity

STYLE = {
    "figure.dpi": 110,
    "savefig.dpi": 150,
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "legend.fontsize": 8,
    "lines.linewidth": 1.4,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "legend.frameon": False,
    "svg.hashsalt": "phalanx",  # reproducible SVG ids
    "svg.fonttype": "path",
    "pdf.fonttype": 42,  # TrueType in PDF: editable text
}
COLORS = plt.get_cmap("tab10").colors
#: colour of the cross on failed robots (a failed robot keeps its own colour)
FAILED_MARK = "crimson"
FAILED_COLOR = "0.55"  # no longer used for robots; kept for callers
#: fill and edge of obstacles, and the arena's walls
OBSTACLE_COLOR, OBSTACLE_EDGE, ARENA_COLOR = "0.62", "0.35", "0.2"
#: robots beyond this count are summarised (median and range) instead of one line each
MAX_ROBOT_LINES = 12


@contextlib.contextmanager
def style():
    """Context manager applying phalanx's figure style (:data:`STYLE`)."""
    with plt.rc_context(STYLE):
        yield


def warm_up() -> None:
    """Draw a small figure nobody sees, so that the first real figure of the process does
    not load the fonts and build the mathtext parser. Meant for a thread while a run
    compiles (it touches no pyplot state and no rcParams)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2, 2), dpi=50)
    ax = fig.add_subplot()
    ax.semilogy([0.0, 1.0], [1e-3, 1e2])
    ax.set_xlabel(r"$\tau$ [N m]")
    ax.set_title("warm-up", fontsize=STYLE["axes.titlesize"])
    FigureCanvasAgg(fig).draw()


def as_dataset(run):
    """The records of a run given as a Dataset, a Result, or a result.nc path: an
    :class:`xarray.Dataset`, or a Result's :class:`~phalanx.io.records.Records` (which
    answer what the figures read)."""
    if hasattr(run, "records") and hasattr(run, "metrics"):
        return run.records
    if hasattr(run, "dataset") and hasattr(run, "metrics"):
        return run.dataset
    if isinstance(run, (str, Path)):
        from phalanx.io.resultfile import read_result_file

        return read_result_file(run)[0]
    return run


def robot_color(i: int):
    """Colour of robot i (0-based): tab10, cycled."""
    return COLORS[i % len(COLORS)]


# --- robot bodies -------------------------------------------------------------


def _pose_transform(points: np.ndarray, x: float, y: float, theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return points @ np.array([[c, s], [-s, c]]) + np.array([x, y])


_BODY = np.array([[1.0, 0.0], [0.35, 0.6], [-0.7, 0.6], [-0.7, -0.6], [0.35, -0.6]])
_WHEEL = np.array([[0.4, 0.0], [-0.4, 0.0], [-0.4, 0.25], [0.4, 0.25]])


def robot_outline(x: float, y: float, theta: float, size: float) -> np.ndarray:
    """Vertices (5, 2) [m] of a differential-drive body (a house shape pointing along theta).

    x, y: centre of the wheel axle [m]; theta: heading [rad]; size: half-width [m].
    """
    return _pose_transform(_BODY * size, x, y, theta)


def robot_wheels(x: float, y: float, theta: float, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (4, 2) [m] of the left and right wheels of the body of :func:`robot_outline`."""
    left = _WHEEL + np.array([0.0, 0.62])
    right = _WHEEL * np.array([1.0, -1.0]) + np.array([0.0, -0.62])
    return (_pose_transform(left * size, x, y, theta), _pose_transform(right * size, x, y, theta))


def draw_robot(ax, x, y, theta, size, color, *, filled=True, alpha=1.0, failed=False, zorder=3,
               wheels=True):
    """Draw one robot as an oriented body with its two wheels; failed robots get a red cross
    (and keep their colour, so that a robot has one colour in every figure)."""
    face = color if filled else "none"
    poly = Polygon(
        robot_outline(x, y, theta, size), closed=True, facecolor=face,
        edgecolor="k" if filled else color, lw=0.8, alpha=alpha, zorder=zorder,
    )
    ax.add_patch(poly)
    if wheels:
        for w in robot_wheels(x, y, theta, size):
            ax.add_patch(Polygon(w, closed=True, facecolor="k" if filled else "none",
                                 edgecolor="k" if filled else color, lw=0.6, alpha=alpha,
                                 zorder=zorder))
    if failed:
        ax.plot([x], [y], marker="x", color=FAILED_MARK, ms=9, mew=2, zorder=zorder + 1)


def robot_size(ds) -> float:
    """Half-width [m] to draw robots at: 2.5 % of the arena (at least 3 cm)."""
    span = float(np.ptp(np.concatenate([ds["x"].values.ravel(), ds["y"].values.ravel()])))
    return max(0.03, 0.025 * max(span, 1.0))


_robot_size = robot_size  # older name


def failed_by(ds, t: float) -> np.ndarray:
    """(N,) bool: robots failed (held stationary, eq. of Example III) at time t [s]."""
    n = ds.sizes["robot"]
    fail = ds["fail_time"].values if "fail_time" in ds else np.full(n, np.inf)
    return fail <= t


def polygon_order(points: np.ndarray) -> np.ndarray:
    """Order target points by angle about their centroid (to draw the outline)."""
    p = np.asarray(points) - np.mean(points, axis=0)
    return np.argsort(np.arctan2(p[:, 1], p[:, 0]))


_polygon_order = polygon_order  # older name


def fitted_target_ring(ds, z: np.ndarray) -> np.ndarray:
    """Closed outline (N + 1, 2) [m] of the target shape fitted (rotation, translation) to
    z (N, 2) [m]."""
    tp = ds["target_points"].values
    target = fit_similarity(z, tp)
    order = polygon_order(tp)
    return target[np.r_[order, order[:1]]]


def _tight(fig) -> None:
    """Lay the figure out as ``fig.tight_layout()`` does, but when it is drawn, at the
    resolution it is drawn at: saving it then draws it once, not three times (a layout at
    the screen's dpi, then a draw to measure and one to write at the file's)."""
    fig.set_layout_engine("tight")


def legend_outside(ax, handles=None, **kw):
    """A legend to the right of the axes, outside them, so that it covers no data (tight
    layout makes room for it)."""
    kw = {"loc": "upper left", "bbox_to_anchor": (1.02, 1.0), "borderaxespad": 0.0,
          "fontsize": 8} | kw
    return ax.legend(handles=handles, **kw) if handles is not None else ax.legend(**kw)


def relative_luminance(rgb) -> float:
    """WCAG relative luminance of an sRGB colour (r, g, b[, a]) in [0, 1]."""
    c = np.asarray(rgb, float)[:3]
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return float(lin @ np.array([0.2126, 0.7152, 0.0722]))


def contrast_ratio(a, b) -> float:
    """WCAG contrast ratio (1 to 21) of two colours."""
    la, lb = sorted((relative_luminance(a), relative_luminance(b)), reverse=True)
    return (la + 0.05) / (lb + 0.05)


def text_color_on(background) -> str:
    """Black or white, whichever contrasts more with the background colour."""
    return "k" if contrast_ratio(background, (0, 0, 0)) >= contrast_ratio(background,
                                                                           (1, 1, 1)) else "w"


def symlog_axis(ax, peak: float, axis: str = "y") -> None:
    """A symmetric log axis for signals with transients orders of magnitude above their
    tail: linear within ``linthresh``, the decade two below ``peak``, logarithmic beyond.

    Ticks sit at 0 and at the decades ±10^k from ``linthresh`` up: with the linear part
    one decade high (``linscale = 1``) no two tick labels are closer than a decade, so
    none overprints another (the default locator puts ticks inside the linear part)."""
    from matplotlib.ticker import FixedLocator, NullLocator

    if not (peak > 0 and np.isfinite(peak)):
        return
    k0 = int(np.floor(np.log10(peak))) - 2
    lin = 10.0**k0
    k1 = int(np.ceil(np.log10(peak)))
    decades = [10.0**k for k in range(k0, k1 + 1)]
    if axis == "y":
        ax.set_yscale("symlog", linthresh=lin, linscale=1.0)
        target = ax.yaxis
    else:
        ax.set_xscale("symlog", linthresh=lin, linscale=1.0)
        target = ax.xaxis
    target.set_major_locator(FixedLocator([-d for d in decades[::-1]] + [0.0] + decades))
    target.set_minor_locator(NullLocator())


#: share of a signal's largest deviation from its final value below which it is at rest
ACTION_FRACTION = 0.02
#: a time zoom is drawn when the action ends within this share of the run
ZOOM_WHEN_WITHIN = 0.15


def action_end(t: np.ndarray, *signals) -> float | None:
    """Time [s] after which every signal (arrays with time first) stays within
    :data:`ACTION_FRACTION` of its largest deviation from its final value: where the
    transient is over. None when a signal never changes or does not come to rest."""
    t = np.asarray(t, float)
    if len(t) < 3:
        return None
    last = 0
    for a in signals:
        a = np.asarray(a, float).reshape(len(t), -1)
        dev = np.nanmax(np.abs(a - a[-1]), axis=1)
        peak = float(np.nanmax(dev)) if dev.size else 0.0
        if not peak > 0:
            continue
        moving = np.nonzero(dev > ACTION_FRACTION * peak)[0]
        if len(moving):
            last = max(last, int(moving[-1]) + 1)
    if last == 0:
        return None
    return float(t[min(last, len(t) - 1)])


def _nice_ceil(v: float) -> float:
    """Smallest of 1, 2, 2.5, 5 times a power of ten that is at least v (> 0)."""
    e = 10.0 ** np.floor(np.log10(v))
    return float(next(m * e for m in (1, 2, 2.5, 5, 10) if m * e >= v * (1 - 1e-12)))


def time_zoom(t: np.ndarray, *signals) -> float | None:
    """End [s] of a zoomed time axis over the transient, or None when the action fills
    enough of the run to be seen on a plain one: 1.5 times :func:`action_end`, rounded up
    to a round number, when the action ends within :data:`ZOOM_WHEN_WITHIN` of the run."""
    t = np.asarray(t, float)
    end = action_end(t, *signals)
    if end is None:
        return None
    span = float(t[-1] - t[0])
    if not span > 0 or end - t[0] > ZOOM_WHEN_WITHIN * span:
        return None
    return float(t[0] + _nice_ceil(max(1.5 * (end - t[0]), 1e-9)))


def _time_panels(rows: int, zoom: float | None, height: float):
    """A figure of ``rows`` rows: one column, or with a zoom two, the first over
    [t0, zoom] (wide) and the second over the whole run with the zoom shaded, the y axes
    shared along each row. Returns (fig, axes (rows, 1 or 2))."""
    if zoom is None:
        fig, axes = plt.subplots(rows, 1, figsize=(7.6, height), sharex=True, squeeze=False)
        return fig, axes
    fig, axes = plt.subplots(
        rows, 2, figsize=(9.2, height), sharex="col", sharey="row", squeeze=False,
        gridspec_kw={"width_ratios": [3, 2]},
    )
    return fig, axes


def _finish_time_panels(axes, t, zoom: float | None) -> None:
    """Time labels and limits of :func:`_time_panels`' axes."""
    t0, t1 = float(t[0]), float(t[-1])
    if zoom is None:
        axes[-1, 0].set_xlabel("time [s]")
        return
    for ax in axes[:, 0]:
        ax.set_xlim(t0, zoom)
    for ax in axes[:, 1]:
        ax.set_xlim(t0, t1)
        ax.axvspan(t0, zoom, color="0.85", alpha=0.5, lw=0, zorder=0)
        ax.tick_params(labelleft=False)
    axes[-1, 0].set_xlabel(f"time [s] (first {format_number(zoom - t0, 3)} s)")
    axes[-1, 1].set_xlabel("time [s] (whole run; shaded: left)")


def _title(ds, what: str, title: str | None) -> str:
    return title or f"{ds.attrs.get('title', 'run')}: {what}"


def _new_axes(ax, figsize):
    if ax is None:
        return plt.subplots(figsize=figsize)
    return ax.figure, ax


# --- the scene: obstacles, arena, body discs -----------------------------------


def scene_of(ds):
    """The run's :class:`~phalanx.model.scene.Scene` (its attribute ``scene``), or None for a
    result without one."""
    from phalanx.model.scene import scene_from_attrs

    return scene_from_attrs(ds.attrs)


def scene_points(scene) -> np.ndarray:
    """Points (P, 2) [m] that bound the scene's obstacles and arena (for axis limits)."""
    pts = [np.zeros((0, 2))]
    for cx, cy, r in np.asarray(scene.circles, float).reshape(-1, 3):
        pts.append(np.array([[cx - r, cy - r], [cx + r, cy + r]]))
    pts += [np.asarray(v, float).reshape(-1, 2) for v in scene.polygons]
    if scene.arena is not None:
        x0, x1, y0, y1 = np.asarray(scene.arena, float)
        pts.append(np.array([[x0, y0], [x1, y1]]))
    return np.concatenate(pts)


def draw_scene(ax, scene, *, zorder: float = 0.5) -> list:
    """Draw a scene's obstacles (filled grey) and arena (a rectangle); returns legend
    handles for what was drawn."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Patch, Rectangle

    style_ = {"facecolor": OBSTACLE_COLOR, "edgecolor": OBSTACLE_EDGE, "lw": 0.8,
              "zorder": zorder}
    for cx, cy, r in np.asarray(scene.circles, float).reshape(-1, 3):
        ax.add_patch(Circle((cx, cy), r, **style_))
    for v in scene.polygons:
        ax.add_patch(Polygon(np.asarray(v, float), closed=True, **style_))
    handles = []
    if scene.n_obstacles:
        handles.append(Patch(facecolor=OBSTACLE_COLOR, edgecolor=OBSTACLE_EDGE, label="obstacle"))
    if scene.arena is not None:
        x0, x1, y0, y1 = np.asarray(scene.arena, float)
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor=ARENA_COLOR,
                               lw=1.6, zorder=zorder))
        handles.append(Line2D([], [], color=ARENA_COLOR, lw=1.6, label="arena"))
    return handles


def body_discs(ax, xy: np.ndarray, radius: np.ndarray, colors, *, filled: bool,
               zorder: float = 2.5):
    """Body discs of radii (N,) [m] about centres xy (N, 2) [m], edged in colors (N, 3|4):
    filled faintly, or dashed and hollow. One collection (cheap for large swarms); returns
    it (its offsets can be moved)."""
    from matplotlib.collections import EllipseCollection

    d = 2.0 * np.asarray(radius, float)
    rgb = np.asarray([matplotlib.colors.to_rgb(c) for c in colors], float)
    face = np.c_[rgb, np.full(len(rgb), 0.18)] if filled else "none"
    coll = EllipseCollection(
        d, d, np.zeros_like(d), units="xy", offsets=np.asarray(xy, float),
        offset_transform=ax.transData, facecolors=face, edgecolors=rgb, linewidths=0.8,
        linestyles="solid" if filled else (0, (3, 2)), zorder=zorder,
    )
    ax.add_collection(coll, autolim=False)
    return coll


# --- figures ------------------------------------------------------------------


def plot_trajectory(ds, ax=None, title: str | None = None):
    """Fig. 3a-style plot: paths of the robot centres [m], start poses (hollow) and end poses
    (filled), failed robots crossed, and the target polygon fitted to the final look-ahead points;
    with the run's scene, the body discs at the start (dashed) and end (filled), the obstacles
    and the arena.

    ds: a run (Dataset, Result or result.nc path). Returns the matplotlib Figure.
    """
    ds = as_dataset(ds)
    with style():
        fig, ax = _new_axes(ax, (7.6, 5.2))
        x, y, th = ds["x"].values, ds["y"].values, ds["theta"].values
        n = x.shape[1]
        size = robot_size(ds)
        t_end = float(ds["time"].values[-1])
        failed = failed_by(ds, t_end)
        fail = ds["fail_time"].values if "fail_time" in ds else np.full(n, np.inf)
        for i in range(n):
            col = robot_color(i)
            label = None
            if n <= MAX_ROBOT_LINES:
                label = f"robot {i + 1}"
                if failed[i]:
                    label += f" (fails at {format_number(float(fail[i]), 3)} s)"
            ax.plot(
                x[:, i],
                y[:, i],
                color=col,
                lw=1.2,
                label=label,
                # a failed robot's entry shows its cross, as it is drawn
                **({"marker": "x", "mec": FAILED_MARK, "mew": 1.6, "markevery": [-1]}
                   if failed[i] else {}),
            )
            draw_robot(ax, x[0, i], y[0, i], th[0, i], size, col, filled=False, wheels=n <= 50)
            draw_robot(
                ax, x[-1, i], y[-1, i], th[-1, i], size, col, failed=bool(failed[i]), wheels=n <= 50
            )
        ring = fitted_target_ring(ds, ds["z"].values[-1])
        ax.plot(ring[:, 0], ring[:, 1], "k--", lw=1.0, label="target shape (fitted)")
        if failed.any():
            ax.plot([], [], "x", color=FAILED_MARK, mew=2, label="failed (stationary)")
        extra = _draw_run_scene(ax, ds, x, y, failed)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(_title(ds, "paths (start hollow, end filled)", title))
        if n <= MAX_ROBOT_LINES or extra:
            handles, _ = ax.get_legend_handles_labels()
            legend_outside(ax, handles=handles + extra)
        _tight(fig)
        return fig


def _draw_run_scene(ax, ds, x, y, failed) -> list:
    """The scene of a run into its trajectory axes: obstacles, arena, body discs at the
    first and last records; legend handles (empty without a scene)."""
    from matplotlib.patches import Patch

    scene = scene_of(ds)
    if scene is None:
        return []
    handles = draw_scene(ax, scene)
    n = x.shape[1]
    rho = np.asarray(scene.radius, float)
    if len(rho) == n and n:
        cols = [robot_color(i) for i in range(n)]
        start, end = np.c_[x[0], y[0]], np.c_[x[-1], y[-1]]
        body_discs(ax, start, rho, cols, filled=False)
        body_discs(ax, end, rho, cols, filled=True)
        both = np.concatenate([start, end])
        r2 = np.r_[rho, rho][:, None]
        ax.update_datalim(np.concatenate([both - r2, both + r2]))
        handles.append(Patch(facecolor=(0.5, 0.5, 0.5, 0.18), edgecolor="0.4",
                             label="body (start dashed, end filled)"))
    if scene.n_obstacles or scene.arena is not None:
        ax.update_datalim(scene_points(scene))
    ax.autoscale_view()
    return handles


def _mark_failures(ax, ds):
    fail = ds["fail_time"].values if "fail_time" in ds else []
    t_end = float(ds["time"].values[-1])
    shown = False
    for i, tf in enumerate(fail):
        if 0 < tf <= t_end:
            ax.axvline(
                tf, color="crimson", ls=":", lw=1.0, label=None if shown else "robot failure"
            )
            ax.annotate(
                f"robot {i + 1} fails",
                (tf, 1),
                xycoords=("data", "axes fraction"),
                fontsize=7,
                color="crimson",
                rotation=90,
                va="top",
                ha="right",
            )
            shown = True


def _positive(a: np.ndarray) -> np.ndarray:
    """Values for a log axis: non-positive entries raised to a floor below the smallest positive."""
    a = np.asarray(a, float)
    pos = a[np.isfinite(a) & (a > 0)]
    floor = pos.min() * 0.5 if pos.size else 1e-300
    return np.where(np.isfinite(a) & (a > 0), a, floor)


def plot_potential(ds, ax=None, title: str | None = None):
    """Fig. 3b-style plot: the formation potential F(z(t)) of (3)/(51) on a log axis, time [s].

    The potential of a squared-distance formation is in m^4. Failures (Example III) are marked.
    """
    ds = as_dataset(ds)
    with style():
        fig, ax = _new_axes(ax, (7.6, 3.6))
        t = ds["time"].values
        ax.semilogy(t, _positive(ds["potential"].values), color="C0", lw=1.5, label="F(z)")
        _mark_failures(ax, ds)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("potential F [m$^4$]")
        ax.set_title(_title(ds, "formation potential", title))
        legend_outside(ax)
        _tight(fig)
        return fig


def plot_shape_error(ds, ax=None, title: str | None = None):
    """RMS shape error [m] over time [s], with the settling threshold and settling time
    (metrics ``settling_threshold_m`` and ``settling_time_s``)."""
    import json

    ds = as_dataset(ds)
    metrics = json.loads(ds.attrs.get("metrics", "{}"))
    with style():
        fig, ax = _new_axes(ax, (7.6, 3.6))
        t = ds["time"].values
        ax.semilogy(t, _positive(ds["shape_error"].values), color="C0", label="RMS shape error")
        thr = metrics.get("settling_threshold_m")
        if thr:
            ax.axhline(thr, color="0.3", ls="--", lw=1.0,
                       label=f"settling threshold {format_number(thr, 3)} m")
        ts = metrics.get("settling_time_s")
        if ts is not None:
            ax.axvline(ts, color="C2", ls=":", lw=1.2, label=f"settled at {format_number(ts, 3)} s")
        _mark_failures(ax, ds)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("shape error [m]")
        ax.set_title(_title(ds, "shape error", title))
        legend_outside(ax)
        _tight(fig)
        return fig


def plot_distances(ds, ax=None, title: str | None = None):
    """Distance |z_i - z_j| [m] of every pair of look-ahead points over time [s], coloured by its
    target distance (dashed lines). Converged when each curve sits on its target. A fast
    transient gets a zoomed time axis beside the whole run (:func:`time_zoom`)."""
    ds = as_dataset(ds)
    with style():
        t = ds["time"].values
        z = ds["z"].values
        n = z.shape[1]
        if n * (n - 1) // 2 <= 300:
            i, j = np.triu_indices(n, k=1)
        elif n <= 2000:  # many robots: a random sample of pairs keeps the figure readable
            i, j = np.triu_indices(n, k=1)
            pick = np.random.default_rng(0).choice(len(i), 300, replace=False)
            i, j = i[pick], j[pick]
        else:  # the sample drawn without listing the N^2 pairs
            rng = np.random.default_rng(0)
            a, b = rng.integers(0, n, 400), rng.integers(0, n - 1, 400)
            b = b + (b >= a)
            i, j = np.minimum(a, b)[:300], np.maximum(a, b)[:300]
        if "target_distance" in ds:
            td_pairs = ds["target_distance"].values[i, j]
        else:  # a large swarm's dataset has its target points only
            tp = ds["target_points"].values
            td_pairs = np.linalg.norm(tp[i] - tp[j], axis=-1)
        d_all = np.linalg.norm(z[:, i] - z[:, j], axis=-1)
        zoom = time_zoom(t, d_all) if ax is None else None
        if ax is None:
            fig, axes = _time_panels(1, zoom, 3.8)
        else:
            fig, axes = ax.figure, np.array([[ax]])
        targets = np.round(td_pairs, 9)
        levels = np.unique(targets)
        cmap = plt.get_cmap("viridis")
        for a in axes[0]:
            for k, lev in enumerate(levels):
                col = cmap(0.85 * k / max(len(levels) - 1, 1))
                sel = targets == lev
                a.plot(t, d_all[:, sel], color=col, lw=0.8, alpha=0.8)
                a.axhline(
                    lev,
                    color=col,
                    ls="--",
                    lw=1.2,
                    label=(f"target {format_number(float(lev), 3)} m ({sel.sum()} pairs)"
                           if len(levels) <= 8 and a is axes[0, -1] else None),
                )
        axes[0, 0].set_ylabel("distance $|z_i - z_j|$ [m]")
        axes[0, 0].set_title(_title(ds, "pair distances of the look-ahead points", title),
                             loc="left")
        _finish_time_panels(axes, t, zoom)
        if len(levels) <= 8:
            legend_outside(axes[0, -1])
        _tight(fig)
        return fig


def _per_robot_lines(ax, t, a, ylabel, *, dashed=None, symlog=False, label=True):
    """One line per robot (a: (R, N)); a median and range band when there are many robots."""
    n = a.shape[1]
    if n <= MAX_ROBOT_LINES:
        for i in range(n):
            ax.plot(t, a[:, i], color=robot_color(i), lw=1.0,
                    label=f"robot {i + 1}" if label else None)
            if dashed is not None and not np.allclose(dashed[:, i], a[:, i]):
                ax.plot(t, dashed[:, i], color=robot_color(i), lw=0.8, ls="--")
    else:
        ax.fill_between(
            t, a.min(1), a.max(1), color="C0", alpha=0.25, lw=0,
            label=f"range over {n} robots" if label else None,
        )
        ax.plot(t, np.median(a, 1), color="C0", label="median" if label else None)
    if ylabel:
        ax.set_ylabel(ylabel)
    peak = float(np.nanmax(np.abs(a))) if a.size else 0.0
    if dashed is not None and dashed.size:
        peak = max(peak, float(np.nanmax(np.abs(dashed))))
    if symlog and peak > 0:
        # Transients peak orders of magnitude above the tail: a symmetric log axis shows both.
        symlog_axis(ax, peak)


def _robot_panels(ds, series, what: str, title: str | None):
    """Rows of per-robot signals [(values (R, N), y label, dashed values or None)] over
    time, on symmetric log axes, with a zoomed time axis for a fast transient."""
    t = ds["time"].values
    zoom = time_zoom(t, *[a for a, _, _ in series])
    fig, axes = _time_panels(len(series), zoom, 2.5 * len(series))
    for r, (a, ylabel, dashed) in enumerate(series):
        for c, ax in enumerate(axes[r]):
            _per_robot_lines(ax, t, a, ylabel if c == 0 else None, dashed=dashed, symlog=True,
                             label=(r == 0 and c == len(axes[r]) - 1))
    _finish_time_panels(axes, t, zoom)
    axes[0, 0].set_title(_title(ds, what, title), loc="left")
    legend_outside(axes[0, -1], ncol=1)
    _tight(fig)
    return fig


def plot_inputs(ds, title: str | None = None):
    """Force F [N] and torque tau [N m] reaching each robot after the actuators (solid) and,
    where they differ, as commanded (dashed), eq. (9). Symmetric log axes
    (:func:`symlog_axis`), since the start transient is orders of magnitude above the rest,
    and a zoomed time axis beside the whole run when the transient is short
    (:func:`time_zoom`)."""
    ds = as_dataset(ds)
    with style():
        u, uc = ds["u"].values, ds["u_cmd"].values
        return _robot_panels(
            ds,
            [(u[..., 0], "force F [N]", uc[..., 0]), (u[..., 1], "torque τ [N m]", uc[..., 1])],
            "inputs (solid: applied, dashed: commanded)", title,
        )


def plot_speeds(ds, title: str | None = None):
    """Forward speed v [m/s] and turn rate omega [rad/s] of each robot, eq. (8), on symmetric
    log axes, with a zoomed time axis for a short transient."""
    ds = as_dataset(ds)
    with style():
        return _robot_panels(
            ds,
            [(ds["v"].values, "speed v [m/s]", None),
             (ds["omega"].values, "turn rate ω [rad/s]", None)],
            "robot speeds", title,
        )


def controller_variables(ds) -> list[str]:
    """Names of the controller diagnostics recorded in a run (``ctrl_*`` variables)."""
    return [str(k) for k in ds.data_vars if str(k).startswith("ctrl_")]


#: units of the controllers' recorded diagnostics (``ctrl_<name>``), by name: the error
#: e of (24) and its rate, the integral of f, Ĥ of (32) (an acceleration), Ĝ and its
#: determinant (of Γ's units, 1/kg and m/(kg m²) mixed), the fuzzy parameters' norms
#: and the adaptive input term (force and torque mixed); Bᵀ P E of (42)-(44), whose
#: parts mix m and m/s, is shown as ``[mixed]``
CONTROLLER_UNITS = {
    "e": "m", "edot": "m/s", "integral": "m", "Hhat": "m/s²",
    "Ghat": "1/kg, 1/(kg m)", "detG": "1/(kg² m)", "phi_G_norm": "1",
    "phi_H_norm": "1", "u_a": "N, N m", "s": "m/s",
}


def plot_controller(ds, title: str | None = None):
    """Euclidean norm per robot of each recorded controller diagnostic (``ctrl_*``, e.g. the
    formation error e of (24) and its integral, or the fuzzy parameters of (43)-(44)) over
    time [s], on log axes, with its unit (:data:`CONTROLLER_UNITS`; ``[mixed]`` for one not
    listed). Returns None when the run recorded none."""
    ds = as_dataset(ds)
    names = controller_variables(ds)[:6]
    if not names:
        return None
    with style():
        fig, axes = plt.subplots(
            len(names), 1, figsize=(7.6, 1.9 * len(names) + 0.6), sharex=True, squeeze=False
        )
        t = ds["time"].values
        for r, (ax, name) in enumerate(zip(axes[:, 0], names, strict=True)):
            a = ds[name].values.reshape(len(t), ds.sizes["robot"], -1)
            norm = np.linalg.norm(a, axis=-1)
            unit = CONTROLLER_UNITS.get(name[5:], "mixed")
            _per_robot_lines(ax, t, _positive(norm), f"|{name[5:]}| [{unit}]", label=r == 0)
            ax.set_yscale("log")
        axes[-1, 0].set_xlabel("time [s]")
        axes[0, 0].set_title(_title(ds, "controller diagnostics (norm per robot)", title))
        legend_outside(axes[0, 0])
        _tight(fig)
        return fig


#: name -> (function, caption). The order is the order in reports.
FIGURES = {
    "trajectory": (
        plot_trajectory,
        (
            "Paths of the robot centres, start (hollow) and end (filled) "
            "poses, and the target polygon fitted to the final look-ahead points "
            "(like Fig. 3a/4a/5a of the paper); the bodies' discs at the start (dashed) and "
            "end (filled), obstacles (grey) and the arena."
        ),
    ),
    "potential": (
        plot_potential,
        ("Formation potential F(z) of (51) on a log axis (like Fig. 3b/4b/5b of the paper)."),
    ),
    "shape_error": (
        plot_shape_error,
        (
            "RMS shape error with the settling threshold "
            "(2 % of the largest target distance) and the settling time."
        ),
    ),
    "distances": (plot_distances, "Distance of every pair of look-ahead points with its target."),
    "inputs": (plot_inputs, "Force and torque reaching each robot (after the actuators)."),
    "speeds": (plot_speeds, "Forward speed and turn rate of each robot."),
    "controller": (plot_controller, "Norms of the controller's recorded diagnostics."),
}
FORMATS = ("png", "svg", "pdf")


def save_figure(fig, path: str | Path) -> Path:
    """Save a figure (format from the suffix) without a timestamp, and close it.

    A figure of this module (tight layout, see :func:`_tight`) saved as PNG is laid out
    once at the file's resolution and then drawn once, the whole figure; other figures
    and formats are cropped to what they show (``bbox_inches="tight"``)."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    metadata = {"Date": None} if fmt in ("svg", "pdf") else None
    if fmt == "pdf":
        metadata["CreationDate"] = None
        del metadata["Date"]
    with style():
        if fmt == "png" and isinstance(fig.get_layout_engine(), TightLayoutEngine):
            dpi = plt.rcParams["savefig.dpi"]
            fig.set_dpi(fig.dpi if dpi == "figure" else dpi)
            fig.get_layout_engine().execute(fig)  # on the canvas the draw below reuses
            fig.set_layout_engine(None)  # (a "none" engine would make savefig draw twice)
            fig.savefig(path, bbox_inches=None, metadata=metadata)
        else:
            fig.savefig(path, bbox_inches="tight", metadata=metadata)
    plt.close(fig)
    return path


def write_run_figures(ds, out: str | Path, fmt: str = "png") -> list[Path]:
    """Write trajectory.<fmt> and potential.<fmt> of a run into a folder.

    Parameters
    ----------
    ds : xarray.Dataset, Result or path
        The run.
    out : str or Path
        The folder (it exists).
    fmt : str
        ``png``, ``svg`` or ``pdf``.

    Returns
    -------
    list of Path
    """
    ds = as_dataset(ds)
    out = Path(out)
    return [
        save_figure(plot_trajectory(ds), out / f"trajectory.{fmt}"),
        save_figure(plot_potential(ds), out / f"potential.{fmt}"),
    ]


def write_all_figures(ds, out: str | Path, fmt: str = "png", names=None) -> dict[str, Path]:
    """Write figures of a run into a folder as ``<name>.<fmt>``.

    Parameters
    ----------
    ds : xarray.Dataset, Result or path
        The run.
    out : str or Path
        The folder (it exists).
    fmt : str
        ``png``, ``svg`` or ``pdf``.
    names : iterable of str or None
        Which figures of :data:`FIGURES`; None: all, in order.

    Returns
    -------
    dict
        {name: path} of the figures written; figures a run has no data for
        (``controller`` without diagnostics) are skipped.
    """
    if fmt not in FORMATS:
        raise ValueError(f"figure format {fmt!r}: use one of {', '.join(FORMATS)}")
    ds = as_dataset(ds)
    out = Path(out)
    written = {}
    for name in names or FIGURES:
        fig = FIGURES[name][0](ds)
        if fig is not None:
            written[name] = save_figure(fig, out / f"{name}.{fmt}")
    return written
