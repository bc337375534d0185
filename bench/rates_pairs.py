"""Batches of the adaptive controller with its state rates computed once per stage, and not.

``python bench/rates_pairs.py [--reps 8] [--batch 16] [--stages looped]``

``AdaptiveFuzzy.share_rates`` (:func:`phalanx.sim.field.rates_shared`) makes a batch
compute the controller's state rates once per RK4 stage instead of letting XLA copy
their computation into each kernel that reads them. This compiles each case's batch
program twice in one process, with the hint off and on (the class attribute set while
tracing, the programs compiled ahead of time), then calls the two alternately and prints
the median CPU time of each, the median of the per-round ratios on / off with its
quartiles, and the largest difference of the two batches' plant states.

Cases, 30 s each, member i starting 1e-3 i m and rad off the file's poses:
``examples/paper/example2.toml`` on lanes (B members) and with vmap (4), and
``examples/paper/example3.toml`` (20 dB noise, robot 3 failed from t = 0: the sweep's
runs) on lanes. Example III's runs are sensitive to round-off (this batch on lanes and
with vmap differs by about 20 m by the end), so its difference is no measure of error.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _program(path: Path, B: int, share: bool, stages: str):
    """(the compiled batch as a function of nothing, its name) with the hint set to share."""
    import jax
    import jax.numpy as jnp

    from phalanx import sim
    from phalanx.config.scenario import build, load_scenario_dict, scenario_from_dict
    from phalanx.controllers.adaptive_fuzzy import AdaptiveFuzzy
    from phalanx.sim import batch

    d = load_scenario_dict(path)
    d["simulation"]["duration"] = 30.0
    b = build(scenario_from_dict(d))
    b.cfg = b.cfg._replace(stages=stages)
    s = jax.tree.map(lambda a: jnp.stack([a] * B), b.system)
    p = jnp.stack([b.plant0 + 1e-3 * i for i in range(B)])
    keys = jax.random.split(b.key, B)
    before = AdaptiveFuzzy.share_rates
    AdaptiveFuzzy.share_rates = share
    try:
        if B < batch.LANES_MIN_BATCH:
            feats = sim.system_features(b.system)
            exe = sim.simulate_batch.lower(s, p, keys, b.cfg, feats).compile()
            return (lambda: exe(s, p, keys)), "vmap"
        seen = {}
        jitted = batch._lanes_jit

        def spy(*a, **k):  # the lanes program's arguments, as simulate_batch passes them
            seen["a"], seen["k"] = a, k
            raise StopIteration

        batch._lanes_jit = spy
        try:
            sim.simulate_batch(s, p, keys, b.cfg)
        except StopIteration:
            pass
        finally:
            batch._lanes_jit = jitted
        exe = jitted.lower(*seen["a"], **seen["k"]).compile()
        dyn = (seen["a"][0],) + tuple(seen["a"][2:])  # without the static structure
        return (lambda: exe(*dyn)), "lanes"
    finally:
        AdaptiveFuzzy.share_rates = before
        jax.clear_caches()  # the other variant must be traced anew


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=8)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--stages", choices=("unrolled", "looped"), default="unrolled",
                    help="the RK4 stages written out (the files' setting) or looped (sweeps')")
    args = ap.parse_args()

    from phalanx import sim

    sim.configure_xla_cpu()
    import jax
    import jax.numpy as jnp
    import numpy as np

    paper = HERE.parent / "examples" / "paper"
    cases = [("Example II", paper / "example2.toml", args.batch),
             ("Example II", paper / "example2.toml", 4),
             ("Example III", paper / "example3.toml", args.batch)]
    for name, path, B in cases:
        t0 = time.perf_counter()
        off, layout = _program(path, B, False, args.stages)
        on, _ = _program(path, B, True, args.stages)
        compile_s = time.perf_counter() - t0
        a, b = jax.block_until_ready(off()), jax.block_until_ready(on())
        diff = float(jnp.max(jnp.abs(a.plant - b.plant)))
        t_off, t_on = [], []
        for _ in range(args.reps):
            for f, ts in ((off, t_off), (on, t_on)):
                t0 = time.process_time()
                jax.block_until_ready(f())
                ts.append(time.process_time() - t0)
        r = np.array(t_on) / np.array(t_off)
        print(f"{name}, batch of {B} ({layout}): off {np.median(t_off) * 1e3:.0f} ms, "
              f"on {np.median(t_on) * 1e3:.0f} ms (CPU time, median of {args.reps}); "
              f"on / off {np.median(r):.3f} (quartiles {np.percentile(r, 25):.3f}-"
              f"{np.percentile(r, 75):.3f}); largest |plant difference| {diff:.1e}; "
              f"both compiled in {compile_s:.0f} s", flush=True)


if __name__ == "__main__":
    main()
