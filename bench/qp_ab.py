"""The filter's QP solver in whole filtered steps: the line-interval solver against the
active-set enumeration, one process per solver, alternating.

    python bench/qp_ab.py [--pairs 2] [--cases n6_sampled,n100_sampled]

Each process builds Example I's FL batch (64 members at N = 6, 8 at N = 100 with a
6-neighbour sparse formation, as ``bench/run.py --only safety``), times 3 x 2 s of the
filtered and the unfiltered batch, and prints one JSON line; the parent alternates the two
solvers (``--solver enumeration`` swaps ``model.safety.solve_qp2`` for
``solve_qp2_enumerated`` before anything is traced) and prints, per case, the filtered step
per member of each process and its ratio to the unfiltered step of the same process.
Separate processes keep one solver's compiled programs from serving the other.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

CASES = ("n6_sampled", "n100_sampled", "n6_continuous", "n100_continuous")


def child(solver: str, cases: list[str]) -> dict:
    import phalanx.model.safety as S

    if solver == "enumeration":
        S.solve_qp2 = S.solve_qp2_enumerated
    sys.path.insert(0, str(Path(__file__).parent))
    import jax
    import jax.numpy as jnp
    import numpy as np
    import run as B

    from phalanx import sim

    systems = {}
    if any(c.startswith("n6_") for c in cases):
        system6, _ = B.build_example1()
        systems["n6"] = (system6, jnp.asarray(B._batch_poses(64)), 64)
    if any(c.startswith("n100_") for c in cases):
        pts = B.lattice_points(100, 1.0)
        s100 = B._system_for(B.sparse_formation(pts, k=6), 100)
        systems["n100"] = (s100, jnp.stack([B._start(pts, s, 0.1) for s in range(8)]), 8)
    loops = {"sampled": (0.05, 5), "continuous": (B.DT, 1)}
    out = {"solver": solver}
    for case in cases:
        size, loop = case.split("_")
        system, plant_b, b = systems[size]
        dt, sub = loops[loop]
        keys = jax.random.split(jax.random.PRNGKey(1), b)
        cfg = sim.SimConfig(dt=dt, n_records=1, record_every=int(round(2.0 / dt)),
                            substeps=sub, loop=loop)
        nn = plant_b.shape[1]
        vs = {"plain": B._stack(system, b),
              "cbf": B._stack(B._safe_system(system, nn, dt=dt), b)}
        for sb in vs.values():
            B.block(sim.simulate_batch(sb, plant_b, keys, cfg))
        ts = {k: [] for k in vs}
        for _ in range(3):
            for k, sb in vs.items():
                t0 = time.perf_counter()
                B.block(sim.simulate_batch(sb, plant_b, keys, cfg))
                ts[k].append((time.perf_counter() - t0) / (b * cfg.n_steps))
        out[case] = {k: float(np.median(v)) for k, v in ts.items()}
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", type=int, default=2, help="alternating pairs of processes")
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated: {', '.join(CASES)}")
    ap.add_argument("--solver", choices=("line", "enumeration"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    bad = [c for c in cases if c not in CASES]
    if bad:
        ap.error(f"--cases {bad[0]}: not a case; use some of {', '.join(CASES)}")
    if args.solver:  # a child process
        print(json.dumps(child(args.solver, cases)))
        return
    rows = []
    for _ in range(args.pairs):
        for solver in ("line", "enumeration"):
            r = subprocess.run([sys.executable, __file__, "--solver", solver, "--cases",
                                ",".join(cases)], capture_output=True, text=True, check=False)
            if r.returncode != 0:
                sys.exit(f"the {solver} process failed: {r.stderr.strip().splitlines()[-1:]}")
            rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
    for case in cases:
        cells = [f"{r['solver']} {1e6 * r[case]['cbf']:.1f} us "
                 f"({r[case]['cbf'] / r[case]['plain']:.2f}x)" for r in rows]
        print(f"{case}: " + ", ".join(cells))


if __name__ == "__main__":
    main()
