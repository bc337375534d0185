"""The sampled loop's plant sub-steps written out against one looped copy
(``python bench/substeps_loop.py [CASE ...]``).

For the e-puck and GRITSbot presets (single runs) and batches of 64 (the e-puck preset and
Example I's swarm at 20 Hz, 5 sub-steps; ``vmap`` batches of 8 of 100 paper robots on a
6-neighbour lattice, as the safety bench's N = 100 sampled case): the first call (tracing,
compiling and one run) and the median CPU time of four further runs of each form,
alternately, in one process,
and the largest difference of the final states. The written-out form is the one a caller's
single held step still uses (``phalanx.sim.field.finish_step(..., unroll_substeps=True)``);
each form gets its own compiled program (the two configurations differ in their record
period).
"""

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import jax  # noqa: E402
import numpy as np  # noqa: E402
import run as bench  # noqa: E402  (configures XLA:CPU as the other benchmarks do)

from phalanx.config.scenario import build, load_scenario, scenario_from_dict  # noqa: E402
from phalanx.sim import field, simulate_batch, simulate_jit  # noqa: E402

CASES = [("epuck", "examples/robots/epuck.toml", {}, 1),
         ("gritsbot", "examples/robots/gritsbot.toml", {}, 1),
         ("epuck", "examples/robots/epuck.toml", {}, 64),
         ("example1_sampled", "examples/paper/example1.toml",
          {"loop": "sampled", "dt": 0.05, "substeps": 5}, 64),
         ("lattice100_vmap", None, None, 8)]
ONLY = sys.argv[1:]
_finish = field.finish_step


def written_out(*args, **kwargs):
    """finish_step with its sub-steps written out."""
    return _finish(*args, **dict(kwargs, unroll_substeps=True))


def lattice100(record_every):
    """The safety bench's N = 100 case (bench/run.py), unfiltered, sampled at 20 Hz with 5
    sub-steps, 10 s: (args of simulate_batch, with vmap)."""
    pts = bench.lattice_points(100, 1.0)
    system = bench._system_for(bench.sparse_formation(pts, k=6), 100)
    plant0 = np.stack([np.asarray(bench._start(pts, s, 0.1)) for s in range(8)])
    cfg = bench.sim.SimConfig(dt=0.05, n_records=200 // record_every,
                              record_every=record_every, substeps=5, loop="sampled",
                              lanes=False)
    return bench._stack(system, 8), plant0, jax.random.split(jax.random.PRNGKey(1), 8), cfg


def main():
    for name, path, over, B in CASES:
        if ONLY and name not in ONLY:
            continue
        if path is None:
            runs = {}
            for form, rec in (("loop", 10), ("written out", 20)):
                args = lattice100(rec)
                field.finish_step = written_out if form == "written out" else _finish
                t0 = time.perf_counter()
                out = jax.block_until_ready(simulate_batch(*args))
                runs[form] = (simulate_batch, args, out, time.perf_counter() - t0)
                field.finish_step = _finish
            report(name, B, runs)
            continue
        d = load_scenario(bench.ROOT / path).model_dump(mode="json", exclude_none=True)
        d["simulation"].update(duration=20.0, **over)
        runs = {}
        for form, rec in (("loop", 10), ("written out", 20)):
            d["simulation"]["record_every"] = rec
            b = build(scenario_from_dict(d))
            if B == 1:
                args, fn = (b.system, b.plant0, b.key, b.cfg), simulate_jit
            else:
                rng = np.random.default_rng(0)
                plant0 = np.asarray(b.plant0)[None] + 0.01 * rng.normal(
                    size=(B,) + np.shape(b.plant0)) * np.array([1, 1, 1, 0, 0])
                systems = jax.tree.map(
                    lambda x, B=B: np.broadcast_to(np.asarray(x), (B,) + np.shape(x)).copy(),
                    b.system)
                args, fn = (systems, plant0, jax.random.split(b.key, B), b.cfg), simulate_batch
            field.finish_step = written_out if form == "written out" else _finish
            t0 = time.perf_counter()
            out = jax.block_until_ready(fn(*args))
            first = time.perf_counter() - t0
            field.finish_step = _finish
            runs[form] = (fn, args, out, first)
        report(name, B, runs)


def report(name, B, runs):
    """Time four more runs of each form, alternately, and print the line."""
    times = {k: [] for k in runs}
    for _ in range(4):
        for k, (fn, args, _, _) in runs.items():
            t0 = time.process_time()
            jax.block_until_ready(fn(*args))
            times[k].append(time.process_time() - t0)
    a, c = (np.asarray(runs[k][2].plant)[..., -1, :, :] for k in runs)
    print(f"{name:16s} B {B:3d}: first call " + ", ".join(
        f"{k} {runs[k][3]:.1f} s" for k in runs) + "; run " + ", ".join(
        f"{k} {np.median(v) * 1e3:.1f} ms" for k, v in times.items())
        + f"; final states differ by {np.max(np.abs(a - c)):.1e}", flush=True)

if __name__ == "__main__":
    main()
