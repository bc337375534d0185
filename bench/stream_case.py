"""One long or large run in a process of its own, for ``python bench/run.py --only stream``.

``python bench/stream_case.py CASE N DURATION RECORD_EVERY MODE OUT [DT]`` runs N robots
(a lattice of 1 m spacing, jittered, each tied to its 6 nearest targets, feedback
linearization, a step of DT = 0.01 s unless given; from 1000 robots on the formation's
sparse form, ``formation.sparse``) for DURATION simulated seconds, recording every
RECORD_EVERY-th step, and prints one JSON line: wall seconds, records, the size of
result.nc and the process's peak resident memory (``ru_maxrss``). MODE ``stream``:
:func:`phalanx.run_streamed` into OUT; ``memory``: :func:`phalanx.run` and
``Result.save`` (every record held). CASE names the line.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time

import numpy as np


def scenario(n: int, duration: float, record_every: int, dt: float = 0.01):
    import phalanx
    from phalanx.model.formations import lattice_points

    rng = np.random.default_rng(0)
    # a lattice with its points moved a little: no ties among a point's nearest (with ties
    # some robots get many neighbours, a stiff potential, and RK4 at 0.01 s diverges)
    pts = lattice_points(n) + rng.uniform(-0.05, 0.05, (n, 2))
    poses = np.concatenate([pts + rng.uniform(-0.1, 0.1, (n, 2)),
                            rng.uniform(-np.pi, np.pi, (n, 1))], 1)
    return phalanx.scenario_from_dict({
        "name": f"stream_{n}",
        "robots": {"count": n, "m": 0.2, "J": 1.0, "L": 0.1, "radius": 0.05,
                   "poses": poses.tolist()},
        "formation": {"shape": "points", "points": pts.tolist(), "graph": "knn",
                      "neighbors": 6, "sparse": n >= 1000},
        "controller": {"kind": "feedback_linearization"},
        "simulation": {"dt": dt, "duration": duration, "record_every": record_every},
        "outputs": {"plots": False, "report": False},
    })


def main(argv):
    case, n, duration, every, mode, out = argv[:6]
    dt = float(argv[6]) if len(argv) > 6 else 0.01
    import jax

    import phalanx
    from phalanx.sim import configure_xla_cpu

    configure_xla_cpu()
    jax.config.update("jax_enable_x64", True)
    s = scenario(int(n), float(duration), int(every), dt)
    t0 = time.perf_counter()
    if mode == "stream":
        r = phalanx.run_streamed(s, out)
    else:
        r = phalanx.run(s)
        r.save(out)
    wall = time.perf_counter() - t0
    print(json.dumps({
        "case": case, "mode": mode, "n": int(n), "duration_s": float(duration),
        "records": int(s.simulation.n_steps // int(every)) + 1, "wall_s": wall, "dt": dt,
        "file_mb": os.path.getsize(out) / 2**20,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "settled": r.metrics["settling_time_s"] is not None,
        "diverged": bool(r.metrics["diverged"]),
    }))


if __name__ == "__main__":
    main(sys.argv[1:])
