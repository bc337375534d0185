"""A sweep's report: a summary table per combination of axis values, and plots.

The library behind ``phalanx sweep-report`` (and the end of ``phalanx sweep``); it reads
the output folder through :mod:`phalanx.studies.sweep.store`.

Written into ``DIR/report/``:

- ``summary.csv``, ``summary.md``: one row per combination of axis values (pooled over
  seeds): runs, success rate, diverged and error counts, the shape error's median and 10th /
  90th percentiles, median final potential and settling time, median wall time per run;
  with another ``metric``, ``summary_<metric>.csv`` and ``.md`` with that metric's
  percentiles instead (``summary.md`` is left as it is, written when missing);
- ``<metric>_vs_<axis>.png`` for every numeric axis: the metric's median over the runs that
  did not diverge with 25-75 % and 10-90 % bands, one curve per value of a second axis when
  there is one with few values;
- ``success_by_<axis>.png`` for every axis: success rate (settled, not diverged) and
  divergence rate per value, pooled over the other axes;
- ``success_<axis1>_x_<axis2>.png``: the success rate over the first two axes as a table
  of coloured cells.

A run *succeeds* when its status is ``ok`` and its shape error settled (``settling_time_s``
is not empty: the error stayed below 2 % of the largest target distance until the end).
"""

from __future__ import annotations

import itertools
import json
import re
from pathlib import Path

import numpy as np

from phalanx.config.sweep import SweepError
from phalanx.studies.sweep.store import (
    DIVERGED,
    atomic_write,
    load_sweep,
    read_manifest,
    write_text,
)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.+-]+", "_", name)


def success_mask(df):
    """Which runs succeeded.

    Parameters
    ----------
    df
        A sweep's table (:func:`~phalanx.studies.sweep.store.load_sweep`).

    Returns
    -------
    pandas.Series of bool
        True for runs whose status is ``ok`` and whose shape error settled.
    """
    settled = df["settling_time_s"].notna() if "settling_time_s" in df else False
    return (df["status"] == "ok") & settled


def _is_numeric(series) -> bool:
    import pandas as pd

    return pd.api.types.is_numeric_dtype(series) and not pd.api.types.is_bool_dtype(series)


def _order(values):
    """Axis values in a natural order: numbers ascending; 'none' first, then numbers, then text."""

    def key(v):
        s = str(v)
        if s == "none":
            return (0, 0.0, s)
        try:
            return (1, float(s), s)
        except ValueError:
            return (2, 0.0, s)

    return sorted(_unique(values), key=key)


def _unique(values):
    """The distinct values, in their first order."""
    seen, out = set(), []
    for v in values:
        if v not in seen:
            seen.add(v)
            out.append(v)
    return out


def summary_table(df, axes: list[str], metric: str = "shape_error"):
    """The summary table: one row per combination of axis values, pooled over seeds.

    Parameters
    ----------
    df
        A sweep's table (:func:`~phalanx.studies.sweep.store.load_sweep`).
    axes
        The axis columns to group by (none: one row for all runs).
    metric
        The metric whose median and 10th / 90th percentiles are given.

    Returns
    -------
    pandas.DataFrame
        The axis values, ``runs``, ``success_rate``, ``diverged``, ``errors``, the metric's
        ``_median``, ``_p10``, ``_p90`` over runs that did not diverge, and the medians of
        shape error, final potential, settling time and wall time (those that are not the
        metric).
    """
    import pandas as pd

    ok = success_mask(df)
    d = df.assign(_success=ok, _diverged=df["status"].isin(DIVERGED),
                  _error=df["status"] == "error")
    good = d["status"] == "ok"

    def agg(g):
        if metric in g:
            vals = g.loc[good.loc[g.index], metric].astype(float)
        else:
            vals = pd.Series(dtype=float)
        vals = vals[np.isfinite(vals)]
        row = {
            "runs": len(g),
            "success_rate": float(g["_success"].mean()) if len(g) else np.nan,
            "diverged": int(g["_diverged"].sum()),
            "errors": int(g["_error"].sum()),
            f"{metric}_median": float(np.median(vals)) if len(vals) else np.nan,
            f"{metric}_p10": float(np.percentile(vals, 10)) if len(vals) else np.nan,
            f"{metric}_p90": float(np.percentile(vals, 90)) if len(vals) else np.nan,
        }
        for col in ("shape_error", "final_potential", "settling_time_s", "wall_time_s"):
            if col in g and col != metric:
                v = g.loc[good.loc[g.index], col].astype(float)
                v = v[np.isfinite(v)]
                row[f"{col}_median"] = float(np.median(v)) if len(v) else np.nan
        return pd.Series(row)

    if axes:
        rows = []
        keys = [_order(df[a]) for a in axes]
        for combo in itertools.product(*keys):
            sel = np.ones(len(d), bool)
            for a, v in zip(axes, combo, strict=True):
                sel &= (d[a] == v).to_numpy()
            if sel.any():
                rows.append({**dict(zip(axes, combo, strict=True)), **agg(d[sel]).to_dict()})
        return pd.DataFrame(rows)
    return pd.DataFrame([agg(d).to_dict()])


#: the metric of ``summary.md`` (other metrics get ``summary_<metric>.md``)
DEFAULT_METRIC = "shape_error"


def metric_label(metric: str) -> str:
    """An axis label for a run metric with its unit, e.g. ``final shape error [m]``
    (units from :data:`phalanx.io.report.METRIC_INFO`; ``[1]`` for a pure number)."""
    from phalanx.io.report import METRIC_INFO

    label, unit, _ = METRIC_INFO.get(metric, (metric, "", ""))
    label = label.removeprefix("final ")
    return f"final {label} [{unit or '1'}]"


#: units of sweep axes by the last part of their dotted field: the scenario's keys carry
#: their unit as a suffix (``delay_s``, ``range_m``, ``snr_db``), these do not
_AXIS_UNITS = {
    "dropout": "probability", "burst_length": "messages", "count": "robots",
    "m": "kg", "J": "kg m²", "m_error": "relative", "J_error": "relative",
    "seed": "index", "failed_robot": "robot, 1-based", "radius": "m", "spread": "m",
    "period": "s", "speed": "m/s", "gain": "1/s", "duration": "s", "dt": "s",
}
_AXIS_SUFFIXES = (("_db", "dB"), ("_hz", "Hz"), ("_mps", "m/s"), ("_rad", "rad"),
                  ("_deg", "°"), ("_kg", "kg"), ("_s", "s"), ("_m", "m"))


def axis_label(name: str) -> str:
    """A plot label for a sweep axis with its unit, e.g. ``communication.delay_s [s]``:
    the unit of the key's suffix or of :data:`_AXIS_UNITS`; a named axis over several
    fields (``controller``) is a category and keeps its name; other keys, such as a
    controller's gains, are ``[scenario units]`` (what the scenario file says)."""
    last = name.rsplit(".", 1)[-1]
    if "." not in name and name not in _AXIS_UNITS:
        return name
    unit = _AXIS_UNITS.get(last)
    for suffix, u in _AXIS_SUFFIXES:
        if unit is None and last.endswith(suffix):
            unit = u
    return f"{name} [{unit or 'scenario units'}]"


def _markdown(table, title: str, info: str) -> str:
    from phalanx.io.numbers import format_number

    cols = list(table.columns)
    lines = [f"# {title}", "", info, "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in table.iterrows():
        cells = []
        for c in cols:
            v = r[c]
            if isinstance(v, float) and not np.isfinite(v):
                cells.append("")
            elif isinstance(v, float):
                cells.append(format_number(v, 3) if c != "success_rate"
                             else f"{100 * v:.0f} %")
            else:
                cells.append(str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _plot_metric_vs(df, axis: str, other: str | None, metric: str, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    good = df[df["status"] == "ok"]
    fig, ax = plt.subplots(figsize=(8.0, 4.2))
    if other is None:
        groups = [(None, good)]
    else:
        groups = [(v, good[good[other] == v]) for v in _order(df[other])]
    cmap = plt.get_cmap("viridis" if len(groups) > 10 else "tab10")
    for k, (label, g) in enumerate(groups):
        xs, med, q = [], [], []
        for x in sorted(_unique(df[axis])):
            v = g.loc[g[axis] == x, metric].astype(float).to_numpy()
            v = v[np.isfinite(v)]
            if len(v):
                xs.append(x)
                med.append(np.median(v))
                q.append(np.percentile(v, [10, 25, 75, 90]))
        if not xs:
            continue
        q = np.array(q)
        color = cmap(k / max(len(groups) - 1, 1)) if len(groups) > 10 else cmap(k % 10)
        name = "all runs" if label is None else f"{other} = {label}"
        ax.plot(xs, med, "o-", color=color, label=f"{name} (median)")
        ax.fill_between(xs, q[:, 1], q[:, 2], color=color,
                        alpha=0.25 if other is None else 0.12, lw=0)
        if other is None:
            ax.fill_between(xs, q[:, 0], q[:, 3], color=color, alpha=0.12, lw=0,
                            label="25-75 %, 10-90 %")
    vals = good[metric].astype(float).to_numpy()
    vals = vals[np.isfinite(vals)]
    if len(vals) and np.all(vals > 0) and vals.max() / max(vals.min(), 1e-300) > 50:
        ax.set_yscale("log")
    ax.set_xlabel(axis_label(axis))
    ax.set_ylabel(metric_label(metric))
    ax.set_title(f"final {metric} against {axis}\n(runs that did not diverge; median, bands "
                 + ("25-75 % and 10-90 %)" if other is None else "25-75 %)"), fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2 if len(groups) > 8 else 1, loc="upper left",
              bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)  # outside: over no data
    fig.tight_layout()
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)
    return path


def _plot_success_by(df, axis: str, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vals = _order(df[axis])
    ok = success_mask(df)
    div = df["status"].isin(DIVERGED)
    s = [ok[df[axis] == v].mean() for v in vals]
    dv = [div[df[axis] == v].mean() for v in vals]
    x = np.arange(len(vals))
    fig, ax = plt.subplots(figsize=(max(4.8, 0.6 * len(vals) + 2), 3.8))
    ax.bar(x - 0.2, 100 * np.asarray(s), 0.4, label="success (settled, not diverged)",
           color="tab:green")
    ax.bar(x + 0.2, 100 * np.asarray(dv), 0.4, label="diverged", color="tab:red")
    ax.set_xticks(x, [str(v) for v in vals], rotation=45 if len(vals) > 8 else 0)
    ax.set_ylim(0, 105)
    ax.set_xlabel(axis_label(axis))
    ax.set_ylabel("runs [%]")
    ax.set_title(f"success rate by {axis} ({len(df)} runs)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)
    return path


def _plot_success_grid(df, a: str, b: str, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from phalanx.io.plotting import text_color_on

    va, vb = _order(df[a]), _order(df[b])
    ok = success_mask(df)
    grid = np.full((len(va), len(vb)), np.nan)
    for i, x in enumerate(va):
        for j, y in enumerate(vb):
            sel = (df[a] == x) & (df[b] == y)
            if sel.any():
                grid[i, j] = ok[sel].mean()
    fig, ax = plt.subplots(figsize=(max(4.5, 0.7 * len(vb) + 2.5),
                                    max(3, 0.5 * len(va) + 1.8)))
    pct = 100 * grid
    im = ax.imshow(pct, vmin=0, vmax=100, cmap="RdYlGn", aspect="auto")
    for i in range(len(va)):
        for j in range(len(vb)):
            if np.isfinite(pct[i, j]):
                ax.text(j, i, f"{pct[i, j]:.0f}", ha="center", va="center", fontsize=8,
                        color=text_color_on(im.cmap(im.norm(pct[i, j]))))
    ax.set_xticks(range(len(vb)), [str(v) for v in vb])
    ax.set_yticks(range(len(va)), [str(v) for v in va])
    ax.set_xlabel(axis_label(b))
    ax.set_ylabel(axis_label(a))
    ax.set_title(f"success rate (settled, not diverged) by {a} and {b}")
    fig.colorbar(im, ax=ax, fraction=0.046, label="success rate [%]")
    fig.tight_layout()
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)
    return path


def write_report(out: str | Path, *, metric: str = "shape_error") -> list[Path]:
    """Write a sweep's summary table and plots into its ``report/`` folder.

    Parameters
    ----------
    out
        The sweep's output folder.
    metric
        The metric summarised and plotted against the axes.

    Returns
    -------
    list of Path
        The files written (``summary.csv``, ``summary.md``, the plots; for a metric other
        than :data:`DEFAULT_METRIC` ``summary_<metric>.csv`` and ``.md``, the default
        summary being kept, or written when missing); an unknown metric raises
        :class:`~phalanx.config.sweep.SweepError` naming the columns there are.
    """
    out = Path(out)
    man = read_manifest(out)
    df = load_sweep(out)
    if metric not in df.columns and len(df):
        metrics = [c for c in df.columns if c not in ("run_id", "status", "seed")]
        raise SweepError(
            f"--metric {metric}: not a column of {out}'s results: use one of {', '.join(metrics)}"
        )
    axes = [a["name"] for a in man.get("axes", []) if a["name"] in df.columns]
    rdir = out / "report"
    rdir.mkdir(exist_ok=True)
    files: list[Path] = []

    def table_of(m):
        if len(df):
            return summary_table(df, axes, m)
        return summary_table(df.assign(**{m: []}), [], m)

    wanted = [metric]
    if metric != DEFAULT_METRIC and not (rdir / "summary.md").exists():
        wanted.insert(0, DEFAULT_METRIC)  # the sweep's own summary, never replaced by --metric
    tables = {m: table_of(m) for m in wanted if m in df.columns or not len(df)}
    n_ok = int(success_mask(df).sum()) if len(df) else 0
    walls = df["batch_wall_s"].groupby(df["batch_id"]).first() if "batch_wall_s" in df else []
    info = (
        f"{len(df)} of {man.get('n_runs', '?')} runs; {n_ok} succeeded (settled, not diverged), "
        f"{int(df['status'].isin(DIVERGED).sum()) if len(df) else 0} diverged, "
        f"{int((df['status'] == 'error').sum()) if len(df) else 0} errors. "
        f"Axes: {', '.join(axes) or 'none'}; seeds: {len(man.get('seeds', []))}; "
        f"worker time {float(np.sum(walls)):.1f} s in {len(walls)} tasks."
    )
    for m, table in tables.items():
        stem = "summary" if m == DEFAULT_METRIC else f"summary_{_safe(m)}"
        atomic_write(rdir / f"{stem}.csv", lambda p, t=table: t.to_csv(p, index=False))
        files.append(rdir / f"{stem}.csv")
        title = f"Sweep {man.get('name', '')}" + ("" if m == DEFAULT_METRIC else f": {m}")
        write_text(rdir / f"{stem}.md", _markdown(table, title, info))
        files.append(rdir / f"{stem}.md")
    if len(df) == 0:
        return files
    numeric = [a for a in axes if _is_numeric(df[a]) and df[a].nunique() > 1]
    for a in numeric:
        others = [b for b in axes if b != a and 1 < df[b].nunique() <= 10]
        other = others[0] if others else None
        p = rdir / f"{_safe(metric)}_vs_{_safe(a)}.png"
        files.append(atomic_write(
            p, lambda tmp, a=a, o=other: _plot_metric_vs(df, a, o, metric, tmp)))
    for a in axes:
        p = rdir / f"success_by_{_safe(a)}.png"
        files.append(atomic_write(p, lambda tmp, a=a: _plot_success_by(df, a, tmp)))
    if len(axes) >= 2:
        p = rdir / f"success_{_safe(axes[0])}_x_{_safe(axes[1])}.png"
        files.append(atomic_write(p, lambda tmp: _plot_success_grid(df, axes[0], axes[1], tmp)))
    if not axes:
        p = rdir / f"{_safe(metric)}_hist.png"
        files.append(atomic_write(p, lambda tmp: _hist(df, metric, tmp)))
    index = _read_index(rdir)
    by_metric = index.get("metrics", {})
    by_metric[metric] = [f.name for f in files]
    every = sorted({f for names in by_metric.values() for f in names})
    write_text(rdir / "report.json",
               json.dumps({"files": every, "metric": metric, "metrics": by_metric}) + "\n")
    return files


def summary_path(out: str | Path, metric: str = DEFAULT_METRIC) -> Path:
    """The summary table (Markdown) that :func:`write_report` writes for a metric."""
    stem = "summary" if metric == DEFAULT_METRIC else f"summary_{_safe(metric)}"
    return Path(out) / "report" / f"{stem}.md"


def _read_index(rdir: Path) -> dict:
    try:
        index = json.loads((rdir / "report.json").read_text())
    except (OSError, ValueError):
        return {}
    return index if isinstance(index, dict) and isinstance(index.get("metrics"), dict) else {}


def _hist(df, metric: str, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v = df.loc[df["status"] == "ok", metric].astype(float).to_numpy()
    v = v[np.isfinite(v)]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    if len(v):
        ax.hist(v, bins=min(30, max(5, len(v) // 3)))
    ax.set_xlabel(metric_label(metric))
    ax.set_ylabel("runs [count]")
    ax.set_title(f"{metric} over {len(v)} runs that did not diverge")
    fig.tight_layout()
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)
    return path
