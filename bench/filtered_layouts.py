"""Filtered batches on lanes against vmap (``python bench/filtered_layouts.py [STARTS]``).

The safety study's twenty-GRITSbot groups (``examples/studies/safety_study.py``: the CBF
filter with its 6-neighbour search, slots assigned from the start, starts inside the safe
set) run with ``studies.batch.run_batch`` in both layouts in one process, three calls each,
alternately, CPU time; then the same with every pair constrained (``max_neighbors = 19``,
no search). Lanes are forced here: such batches otherwise run with vmap
(``SafeController.lanes_for``). STARTS: members per batch (default 64).
"""

import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "examples", "studies"))
STARTS = int(sys.argv[1]) if len(sys.argv) > 1 else 64
sys.argv = sys.argv[:1]
import numpy as np  # noqa: E402
import run as bench  # noqa: E402, F401  (configures XLA:CPU as the other benchmarks do)
import safety_study  # noqa: E402

from phalanx.config.scenario import build, scenario_from_dict  # noqa: E402
from phalanx.controllers.safe import SafeController  # noqa: E402
from phalanx.studies.batch import run_batch  # noqa: E402


def group(controller, starts, neighbors=None, lanes=True):
    runs = []
    for seed in range(starts):
        d = safety_study.scenario("gritsbot", 20, controller, True, seed, assign="start",
                                  clearance="auto")
        if neighbors is not None:
            d["safety"]["max_neighbors"] = neighbors
        b = build(scenario_from_dict(d))
        b.cfg = b.cfg._replace(lanes=lanes)
        runs.append(b)
    return runs


def compare(controller, starts, neighbors=None):
    SafeController.lanes_for = lambda self, n: True  # force lanes where lanes=True
    batches = {lanes: group(controller, starts, neighbors, lanes) for lanes in (True, False)}
    for b in batches.values():
        run_batch(b)  # compile
    times = {True: [], False: []}
    for rep in range(3):
        for lanes in ((True, False) if rep % 2 == 0 else (False, True)):
            t0 = time.process_time()
            run_batch(batches[lanes])
            times[lanes].append(time.process_time() - t0)
    what = "every pair" if neighbors else "6 neighbours"
    print(f"N = 20, {controller}, {what}, {starts} starts: lanes "
          f"{np.round(times[True], 2)} s, vmap {np.round(times[False], 2)} s, "
          f"vmap / lanes (medians) {np.median(times[False]) / np.median(times[True]):.2f}",
          flush=True)


if __name__ == "__main__":
    compare("kinematic", STARTS)
    compare("kinematic", STARTS, neighbors=19)
