"""Example II with another tree's adaptive controller and this tree's, in one process.

``python bench/controller_pairs.py OLD_ROOT [--reps 20] [--batch B]``

Runs on this machine's host vary by up to 1.6x between processes minutes apart, more than a
change to one controller's step moves a run, so this compares the two in one process.
OLD_ROOT is a tree with ``src/`` (e.g. ``git worktree add /tmp/old COMMIT``). Its
``controllers/adaptive_fuzzy.py`` and ``model/fuzzy.py`` are loaded as modules of their own
(the old controller's fuzzy bases from the old ``fuzzy.py``; everything else, the loop and
the plant, is this tree's), the old controller is built with the fields of this tree's
Example II controller (``examples/paper/example2.toml``), and the two runs (30 s at 0.01 s,
``simulate_jit``) and Example I's (the bench's) alternate ``--reps`` times. Prints the
median CPU time of each, the median of the per-round ratios new / old with its quartiles,
Example II over Example I for both (the bench's ``example2_vs_example1_ratio``, in CPU
time), the first call of each (trace and compile, old first) and the largest difference of
the two runs' states. With ``--batch B``: batches of B members instead (``simulate_batch``,
lanes from 8 members, as a sweep's tasks run; member i starts 1e-3 i m and rad from the
file's poses), Example I's batch likewise.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old_root", type=Path)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=0, help="members per batch (0: single runs)")
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp
    import numpy as np
    import run as bench  # configures XLA:CPU as the command line does, float64

    from phalanx.config.scenario import build, load_scenario

    src = args.old_root / "src" / "phalanx"
    old_fuzzy = _load("_old_fuzzy", src / "model" / "fuzzy.py")
    old_af = _load("_old_adaptive_fuzzy", src / "controllers" / "adaptive_fuzzy.py")
    old_af.basis_vector = old_fuzzy.basis_vector  # the old controller's bases as they were

    sim = bench.sim
    b = build(load_scenario(str(HERE.parent / "examples" / "paper" / "example2.toml")))
    ctrl = b.system.controller
    names = {f.name for f in dataclasses.fields(old_af.AdaptiveFuzzy)}
    fields = {f.name: getattr(ctrl, f.name) for f in dataclasses.fields(ctrl) if f.name in names}
    systems = {"old": b.system._replace(controller=old_af.AdaptiveFuzzy(**fields)),
               "new": b.system}
    s1, p1 = bench.build_example1()
    cfg1 = sim.SimConfig(dt=bench.DT, n_records=bench.STEPS)
    k1 = jax.random.PRNGKey(0)
    if args.batch:
        B = args.batch

        def stack(tree):
            return jax.tree.map(lambda a: jnp.stack([a] * B), tree)

        def starts(p):
            return jnp.stack([p + 1e-3 * i for i in range(B)])

        p2b, p1b, k2b, k1b = starts(b.plant0), starts(p1), stack(b.key), stack(k1)
        stacked = {k: stack(s) for k, s in systems.items()}
        runs = {k: (lambda s=s: sim.simulate_batch(s, p2b, k2b, b.cfg))
                for k, s in stacked.items()}
        s1b = stack(s1)
        runs["example1"] = lambda: sim.simulate_batch(s1b, p1b, k1b, cfg1)
    else:
        runs = {k: (lambda s=s: sim.simulate_jit(s, b.plant0, b.key, b.cfg))
                for k, s in systems.items()}
        runs["example1"] = lambda: sim.simulate_jit(s1, p1, k1, cfg1)
    out = {}
    for k, f in runs.items():
        t0 = time.perf_counter()
        out[k] = jax.block_until_ready(f())
        print(f"{k}: first call {time.perf_counter() - t0:.1f} s", flush=True)
    diff = float(jnp.max(jnp.abs(out["old"].plant - out["new"].plant)))
    ts = {k: [] for k in runs}
    for _ in range(args.reps):
        for k, f in runs.items():
            t0 = time.process_time()
            jax.block_until_ready(f())
            ts[k].append(time.process_time() - t0)
    o, n, e = (np.array(ts[k]) for k in ("old", "new", "example1"))
    r = n / o
    what = f"batch of {args.batch}" if args.batch else "run"
    print(f"Example II {what}: old {np.median(o) * 1e3:.1f} ms, new {np.median(n) * 1e3:.1f} ms "
          f"(CPU time, median of {args.reps}); Example I {np.median(e) * 1e3:.2f} ms")
    print(f"new / old: {np.median(r):.3f} (quartiles {np.percentile(r, 25):.3f}-"
          f"{np.percentile(r, 75):.3f})")
    print(f"Example II / Example I: old {np.median(o / e):.2f}, new {np.median(n / e):.2f}")
    print(f"largest |state difference| between the two runs: {diff:.1e}")


if __name__ == "__main__":
    main()
