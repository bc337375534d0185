"""Alternating processes of another tree and this one: the CPU time of one paper example's
compiled batch, and whether both trees give the same final states bit for bit.

``python bench/batch_pairs.py OLD_ROOT [--example example1] [--batch 1024] [--pairs 3]``

OLD_ROOT is a tree with ``src/`` (e.g. ``git worktree add /tmp/old COMMIT``). Each process
builds ``examples/paper/EXAMPLE.toml``, makes a batch of B members (member i starts 1e-3 i m
and rad from the file's poses), runs ``phalanx.sim.simulate_batch`` once to compile (lanes
from 8 members on), then times 5 calls in CPU time and prints the median and a digest of
the final states. The processes alternate old, new, old, new, ... so that a drift of the
host's speed cancels in the ratios; the summary prints each pair's new / old ratio and
whether the digests agree.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def child(example: str, batch: int) -> None:
    """One process's measurement, printed as one JSON line."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from phalanx.config.scenario import build, load_scenario
    from phalanx.sim import simulate_batch

    built = build(load_scenario(HERE / "examples" / "paper" / f"{example}.toml"))
    systems = jax.tree.map(lambda a: jnp.stack([a] * batch), built.system)
    plant0 = jnp.stack([built.plant0 + 1e-3 * i for i in range(batch)])
    keys = jnp.stack([built.key] * batch)
    traj = jax.block_until_ready(simulate_batch(systems, plant0, keys, built.cfg))
    times = []
    for _ in range(5):
        t0 = time.process_time()
        traj = jax.block_until_ready(simulate_batch(systems, plant0, keys, built.cfg))
        times.append(time.process_time() - t0)
    digest = hashlib.sha256(np.asarray(traj.plant)[:, -1].tobytes()).hexdigest()[:16]
    print(json.dumps({"cpu_s": statistics.median(times), "digest": digest}))


def measure(root: Path, example: str, batch: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(root / "src")}
    out = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--child", "--example", example,
         "--batch", str(batch), str(root)],
        env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path, help="the other tree (with src/)")
    ap.add_argument("--example", default="example1", help="example1, example2 or example3")
    ap.add_argument("--batch", type=int, default=1024, help="members B")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        child(a.example, a.batch)
        return 0
    if not (a.old / "src").is_dir():
        print(f"error: OLD_ROOT {a.old}: no src/ folder there: give a tree of phalanx",
              file=sys.stderr)
        return 2
    ratios, same = [], True
    for k in range(a.pairs):
        old = measure(a.old, a.example, a.batch)
        new = measure(HERE, a.example, a.batch)
        ratios.append(new["cpu_s"] / old["cpu_s"])
        same &= old["digest"] == new["digest"]
        print(f"pair {k + 1}: old {old['cpu_s']:.3f} s, new {new['cpu_s']:.3f} s, "
              f"new / old {ratios[-1]:.3f}, same states: {old['digest'] == new['digest']}",
              flush=True)
    print(f"{a.example}, B = {a.batch}: new / old median {statistics.median(ratios):.3f} "
          f"({', '.join(f'{r:.3f}' for r in ratios)}); final states bit for bit the same: {same}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
