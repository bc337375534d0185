"""Lanes against vmap per controller (``python bench/lanes_vs_vmap.py [CASE ...]``).

Robot-steps/s (robot-periods/s in the sampled loop) of batches of 64 and 256 members
(Examples II and III, Example I's swarm under fuzzy SMC and PD, and sampled-loop cases: the
robot presets and Example I at 20 Hz), 10 s runs, each layout twice, alternately, in one
process. Lanes
are forced here, also for the adaptive controller, whose batches otherwise run with vmap.
"""

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
ONLY = sys.argv[1:]  # case names to run (all without)
sys.argv = sys.argv[:1]
import jax  # noqa: E402
import numpy as np  # noqa: E402
import run as bench  # noqa: E402  (configures XLA:CPU as the other benchmarks do)

from phalanx.config.scenario import build, load_scenario, scenario_from_dict  # noqa: E402
from phalanx.sim import simulate_batch  # noqa: E402
from phalanx.sim.compiled import _with_features  # noqa: E402

CASES = [("example2", "examples/paper/example2.toml", None),
         ("example3", "examples/paper/example3.toml", None),
         ("fuzzy_smc", "examples/paper/example1.toml", "fuzzy_smc"),
         ("pd", "examples/paper/example1.toml", "pd_gradient"),
         # the sampled loop (a command held over the control period, RK4 sub-steps of the
         # plant under it): the robot presets, and Example I's swarm at 20 Hz
         ("example1_sampled", "examples/paper/example1.toml", "sampled"),
         ("epuck", "examples/robots/epuck.toml", None),
         ("epuck_fl", "examples/robots/epuck.toml", "feedback_linearization"),
         ("gritsbot", "examples/robots/gritsbot.toml", None),
         ("burger", "examples/robots/turtlebot3_burger.toml", None),
         ("burger_fl", "examples/robots/turtlebot3_burger.toml", "feedback_linearization")]


def case(path, kind=None):
    d = load_scenario(bench.ROOT / path).model_dump(mode="json", exclude_none=True)
    if kind == "sampled":
        d["simulation"].update(loop="sampled", dt=0.05, substeps=5)
    elif kind:
        d["controller"] = {"kind": kind}
    d["simulation"].update(duration=10.0, record_every=int(round(1.0 / d["simulation"]["dt"])))
    return build(scenario_from_dict(d))


def run_batch(systems, plant0, keys, cfg, lanes: bool):
    """The batch on lanes (forced, also for a controller that declines them) or with vmap."""
    if not lanes:
        return simulate_batch(systems, plant0, keys, cfg._replace(lanes=False))
    cfg = _with_features(cfg, systems, None, simulate_batch._last).check()
    out = simulate_batch._lanes(systems, plant0, keys, cfg)
    assert out is not None, "lanes cannot run this batch"
    return out


def main():
    start = np.concatenate([bench.PAPER_POSES, np.zeros((6, 2))], 1)[None]
    for name, path, kind in CASES:
        if ONLY and name not in ONLY:
            continue
        b = case(path, kind)
        for B in (64, 256):
            plant0 = np.asarray(b.plant0)[None] + (bench._batch_poses(B) - start)
            systems = jax.tree.map(
                lambda x, B=B: np.broadcast_to(np.asarray(x), (B,) + np.shape(x)).copy(),
                b.system)
            keys = jax.random.split(b.key, B)
            rates = {True: [], False: []}
            for lanes in (True, False, True, False):
                jax.block_until_ready(run_batch(systems, plant0, keys, b.cfg, lanes))  # compile
                t0 = time.perf_counter()
                jax.block_until_ready(run_batch(systems, plant0, keys, b.cfg, lanes))
                rates[lanes].append(B * 6 * b.cfg.n_steps / (time.perf_counter() - t0))
            ratio = ", ".join(f"{a / v:.2f}" for a, v in zip(rates[True], rates[False],
                                                              strict=True))
            print(f"{name:10s} B {B:4d}: lanes {np.median(rates[True]):.3e}, vmap "
                  f"{np.median(rates[False]):.3e} robot-steps/s; lanes / vmap {ratio}",
                  flush=True)


if __name__ == "__main__":
    main()
