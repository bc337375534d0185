"""What adaptation buys: the adaptive controller against feedback linearization (28) given the
same wrong m and J, from the same start (issue: Example II's setting).

:func:`adaptation_study` runs a scenario that uses the adaptive fuzzy H-infinity controller,
and the same scenario with feedback linearization whose model is the adaptive controller's
guess; it writes ``adaptation.png`` (shape error and potential against time, both controllers)
and ``adaptation.md`` / ``adaptation.json`` (a table of the metrics).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

KEYS = ("final_potential", "shape_error", "settling_time_s", "min_distance", "peak_force",
        "peak_torque", "control_effort", "diverged")


def fl_with_same_guess(scenario):
    """The scenario with feedback linearization (28) given the adaptive controller's model guess."""
    from phalanx.config.scenario import scenario_from_dict

    d = scenario.model_dump()
    c = scenario.controller_config()
    d["controller"] = {
        "kind": "feedback_linearization", "k1": c.k1, "k2": c.k2, "error_start": c.error_start,
        "model": c.model.model_dump(),
    }
    d["name"] = f"{scenario.name}_fl_same_guess"
    return scenario_from_dict(d, f"{scenario.name} (feedback linearization)")


def adaptation_study(scenario, out: str | Path) -> dict:
    """Run both controllers; write the figure and the table into out. Returns the table rows."""
    import matplotlib.pyplot as plt

    from phalanx.io.plotting import STYLE, save_figure
    from phalanx.io.results import _clean
    from phalanx.runner import run

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = {
        "adaptive fuzzy H-inf (31)": run(scenario),
        "feedback linearization (28), same guess": run(fl_with_same_guess(scenario)),
    }
    guess = scenario.controller_config().model
    rows = {name: {k: r.metrics.get(k) for k in KEYS} for name, r in runs.items()}
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
        for (name, r), col in zip(runs.items(), ("C0", "C3"), strict=True):
            ds = r.dataset
            ax[0].semilogy(ds["time"], np.maximum(ds["shape_error"], 1e-12), color=col, label=name)
            ax[1].semilogy(ds["time"], np.maximum(ds["potential"], 1e-300), color=col, label=name)
        ax[0].set_ylabel("RMS shape error [m]")
        ax[1].set_ylabel("potential F [m$^4$]")
        for a in ax:
            a.set_xlabel("time [s]")
            a.legend(fontsize=8)
        fig.suptitle(f"{scenario.name}: same wrong model (m_error = {guess.m_error:+.0%}, "
                     f"J_error = {guess.J_error:+.0%})")
        fig.tight_layout()
        save_figure(fig, out / "adaptation.png")
    (out / "adaptation.json").write_text(json.dumps(_clean(rows), indent=2) + "\n")
    lines = ["| controller | " + " | ".join(KEYS) + " |", "|---" * (len(KEYS) + 1) + "|"]
    for name, r in rows.items():
        cells = [f"{v:.3g}" if isinstance(v, float) else ("" if v is None else str(v))
                 for v in r.values()]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    (out / "adaptation.md").write_text("\n".join(lines) + "\n")
    return rows
