"""Figures like the paper's Figs 3-5: paths with oriented robots, the final polygon, the potential.

All figures are drawn from a saved :class:`phalanx.results.Result` dataset, so nothing needs
rerunning. matplotlib's Agg backend is used (no screen needed).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from .formations import fit_similarity  # noqa: E402

STYLE = {
    "figure.dpi": 110,
    "savefig.dpi": 150,
    "font.size": 10,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "legend.frameon": False,
}
COLORS = plt.get_cmap("tab10").colors


def robot_outline(x: float, y: float, theta: float, size: float) -> np.ndarray:
    """Vertices (5, 2) of a differential-drive body (a house shape pointing along theta)."""
    body = np.array([[1.0, 0.0], [0.35, 0.6], [-0.7, 0.6], [-0.7, -0.6], [0.35, -0.6]]) * size
    c, s = np.cos(theta), np.sin(theta)
    return body @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def draw_robot(ax, x, y, theta, size, color, *, filled=True, alpha=1.0, failed=False, zorder=3):
    poly = Polygon(
        robot_outline(x, y, theta, size), closed=True, facecolor=color if filled else "none",
        edgecolor="k" if filled else color, lw=0.8, alpha=alpha, zorder=zorder,
    )
    ax.add_patch(poly)
    if failed:
        ax.plot([x], [y], marker="x", color="k", ms=9, mew=2, zorder=zorder + 1)


def _robot_size(ds) -> float:
    span = float(np.ptp(np.concatenate([ds["x"].values.ravel(), ds["y"].values.ravel()])))
    return max(0.03, 0.025 * max(span, 1.0))


def plot_trajectory(ds, ax=None, title: str | None = None):
    """Fig. 3a-style plot: paths of the robot centres, start poses (hollow) and end poses (filled),
    and the target polygon fitted to the final look-ahead points."""
    with plt.rc_context(STYLE):
        if ax is None:
            fig, ax = plt.subplots(figsize=(5.8, 5.2))
        else:
            fig = ax.figure
        x, y, th = ds["x"].values, ds["y"].values, ds["theta"].values
        n = x.shape[1]
        size = _robot_size(ds)
        fail = ds["fail_time"].values if "fail_time" in ds else np.full(n, np.inf)
        t_end = float(ds["time"].values[-1])
        for i in range(n):
            col = COLORS[i % 10]
            ax.plot(x[:, i], y[:, i], color=col, lw=1.2, label=f"robot {i + 1}" if n <= 12 else None)
            draw_robot(ax, x[0, i], y[0, i], th[0, i], size, col, filled=False)
            draw_robot(ax, x[-1, i], y[-1, i], th[-1, i], size, col, failed=fail[i] <= t_end)
        z_end = ds["z"].values[-1]
        target = fit_similarity(z_end, ds["target_points"].values)
        order = _polygon_order(ds["target_points"].values)
        ring = target[np.r_[order, order[:1]]]
        ax.plot(ring[:, 0], ring[:, 1], "k--", lw=1.0, label="target shape (fitted)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(title or f"{ds.attrs.get('title', 'run')}: paths (start hollow, end filled)")
        if n <= 12:
            ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        return fig


def _polygon_order(points: np.ndarray) -> np.ndarray:
    """Order target points by angle about their centroid (to draw the outline)."""
    p = np.asarray(points) - np.mean(points, axis=0)
    return np.argsort(np.arctan2(p[:, 1], p[:, 0]))


def plot_potential(ds, ax=None, title: str | None = None):
    """Fig. 3b-style plot: the formation potential F(t) on a log axis."""
    with plt.rc_context(STYLE):
        if ax is None:
            fig, ax = plt.subplots(figsize=(5.8, 3.6))
        else:
            fig = ax.figure
        t = ds["time"].values
        p = np.maximum(ds["potential"].values, 1e-300)
        ax.semilogy(t, p, color="C0", lw=1.5, label="F(z)")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("potential F")
        ax.set_title(title or f"{ds.attrs.get('title', 'run')}: formation potential")
        ax.legend(loc="best")
        fig.tight_layout()
        return fig


def save_figure(fig, path: str | Path) -> Path:
    path = Path(path)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def write_run_figures(ds, out: str | Path, fmt: str = "png") -> list[Path]:
    """trajectory.<fmt> and potential.<fmt> of a run into folder out."""
    out = Path(out)
    return [
        save_figure(plot_trajectory(ds), out / f"trajectory.{fmt}"),
        save_figure(plot_potential(ds), out / f"potential.{fmt}"),
    ]
