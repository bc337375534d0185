"""The figure of the communication study (README, *Imperfect communication*): final shape
error [m] of every run against the message delay [s], one panel per radio range, one
colour per controller, one marker per loss probability; a diverged run is drawn as a
cross at the top of its panel.

    python examples/studies/communication_figure.py runs/communication study.png

It reads the sweep's Parquet tables (the ``sweep`` extra).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

NAMES = {"feedback_linearization": "feedback linearization",
         "adaptive_fuzzy_hinf": "adaptive fuzzy H∞", "kinematic": "kinematic"}
MARKERS = {0.0: "o", 0.3: "s", 0.6: "^"}


def draw(sweep: Path, out: Path) -> Path:
    parts = sorted((sweep / "metrics").glob("*.parquet"))
    if not parts:
        raise SystemExit(f"error: {sweep}: no metrics/*.parquet there: give the folder of "
                         "phalanx sweep examples/studies/communication.toml --out FOLDER")
    df = pd.concat([pd.read_parquet(p) for p in parts])
    df["kind"] = df["controller"].map(lambda s: json.loads(s)[0] if s.startswith("[") else s)
    ranges = sorted(df["communication.range_m"].astype(str).unique(), key=lambda r: r != "none")
    fig, axes = plt.subplots(1, len(ranges), figsize=(5.2 * len(ranges) + 2.2, 3.8),
                             sharey=True, squeeze=False)
    top = 3.0
    for ax, rng in zip(axes[0], ranges, strict=True):
        sel = df[df["communication.range_m"].astype(str) == rng]
        for c, (kind, name) in enumerate(NAMES.items()):
            for dp, mk in MARKERS.items():
                x = sel[(sel["kind"] == kind) & (sel["communication.dropout"] == dp)]
                ok = x["status"] == "ok"
                jitter = (c - 1) * 0.006 + (dp - 0.3) * 0.01
                ax.scatter(x.loc[ok, "communication.delay_s"] + jitter, x.loc[ok, "shape_error"],
                           marker=mk, color=f"C{c}", s=22, alpha=0.8,
                           label=f"{name}, loss {dp:.0%}")
                ax.scatter(x.loc[~ok, "communication.delay_s"] + jitter,
                           np.full(int((~ok).sum()), top), marker="x", color=f"C{c}", s=30)
        ax.axhline(0.04, color="0.4", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_ylim(1e-4, top * 1.6)
        ax.set_xlabel("message delay [s]")
        ax.set_title("everyone in range" if rng == "none" else f"range {rng} m", fontsize=10)
        ax.grid(True, alpha=0.3)
    axes[0, 0].set_ylabel("final shape error [m]")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    axes[0, -1].legend(handles, labels, fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                       borderaxespad=0.0, title="× at the top: diverged\n-- settling threshold",
                       title_fontsize=7)
    fig.suptitle("12 robots from messages only: final shape error after 10 s", fontsize=11)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: communication_figure.py SWEEP_FOLDER OUT.png")
    print(draw(Path(sys.argv[1]), Path(sys.argv[2])))
