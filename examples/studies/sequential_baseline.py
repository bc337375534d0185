"""The plain way to run a study, for comparison with ``phalanx sweep``: a sequential loop
over single runs in one process (build, ``simulate_jit``, metrics), no batching, no workers.
The metrics are those the sweep computes (the same ``[outputs] extra_metrics`` policy).

    python examples/studies/sequential_baseline.py examples/studies/example3_snr_failures.toml \
        --out /tmp/sequential.parquet [--limit N] [--compare runs/example3_snr_failures]

Prints the wall time (compilation included) and runs per second; with ``--compare`` it
checks that every run's final shape error and potential equal those in the sweep's table.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
import pandas as pd

from phalanx.config.scenario import build, scenario_from_dict
from phalanx.sim import simulate_jit
from phalanx.studies.batch import member_metrics
from phalanx.studies.sweep import load_sweep, load_sweep_file

jax.config.update("jax_enable_x64", True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep")
    ap.add_argument("--out", default=None, help="write the metrics table here (Parquet)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N runs")
    ap.add_argument("--compare", default=None, help="a sweep output folder to compare with")
    a = ap.parse_args()

    plan = load_sweep_file(a.sweep)
    runs = plan.runs[: a.limit] if a.limit else plan.runs
    rows = []
    t0 = time.perf_counter()
    for spec in runs:
        built = build(scenario_from_dict(spec.scenario))
        traj = jax.block_until_ready(simulate_jit(built.system, built.plant0, built.key, built.cfg))
        m = member_metrics(built, jax.device_get(traj), plan.sweep.outputs.extra_metrics)
        rows.append({"run_id": spec.run_id, **spec.coords, "seed": spec.seed,
                     "diverged": m["diverged"], "shape_error": m["shape_error"],
                     "final_potential": m["final_potential"]})
    wall = time.perf_counter() - t0
    print(f"sequential loop: {len(runs)} runs in {wall:.1f} s = {len(runs) / wall:.2f} runs/s "
          "(compilation included)")
    df = pd.DataFrame(rows)
    if a.out:
        df.to_parquet(a.out, index=False)
    if a.compare:
        sw = load_sweep(a.compare).set_index("run_id")
        both = df.merge(sw[["shape_error", "final_potential"]].add_suffix("_sweep"),
                        left_on="run_id", right_index=True, how="inner")
        for k in ("shape_error", "final_potential"):
            x, y = both[k].to_numpy(float), both[f"{k}_sweep"].to_numpy(float)
            ok = np.isclose(x, y, rtol=1e-6, atol=1e-12) | (np.isnan(x) & np.isnan(y))
            rel = np.abs(x - y) / np.maximum(np.abs(y), 1e-300)
            print(f"{k}: {ok.sum()} of {len(both)} runs equal to the sweep's (rtol 1e-6); "
                  f"largest relative difference {np.nanmax(rel):.2e}")
        if len(plan.axes):
            both["equal"] = np.isclose(both["shape_error"], both["shape_error_sweep"], rtol=1e-6)
            print(both.groupby(plan.axes)["equal"].mean().rename("fraction equal").to_string())


if __name__ == "__main__":
    main()
