"""Instructions per run of Example I or II in another tree and this one (valgrind), and
their ratio: a comparison the host's speed does not move.

``python bench/instructions.py OLD_ROOT [--example 1] [--runs 200]``

OLD_ROOT is a tree with ``src/`` and ``bench/run.py`` (e.g. ``git archive 5027e08 | tar -x
-C OLD_ROOT``). For each tree, two processes under ``valgrind --tool=cachegrind
--cache-sim=no`` build the example with that tree's ``bench/run.py`` and call its
``simulate_jit`` 2 and 2 + RUNS times (``PYTHONHASHSEED=0``); the difference of their
instruction counts over RUNS is the instructions of one run (compiling, importing and the
first calls cancel). Valgrind hides AVX-512 from the program, so XLA compiles for AVX2 at
most: the counts compare the trees' programs, not this CPU's fastest code. Each process
takes a few minutes (Example II: about 5); two run at a time. Needs valgrind.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]

SCRIPT = """
import sys
tree, example, k = sys.argv[1], sys.argv[2], int(sys.argv[3])
sys.path.insert(0, tree + "/bench")
sys.argv = ["run.py"]
import run as B
if example == "1":
    import jax
    system, plant0 = B.build_example1()
    cfg = B.sim.SimConfig(dt=B.DT, n_records=B.STEPS)
    key = jax.random.PRNGKey(0)
else:
    system, plant0, key, cfg = B.build_example2()
for _ in range(k):
    B.block(B.sim.simulate_jit(system, plant0, key, cfg))
"""


def instructions(root: Path, example: str, k: int, script: Path) -> int:
    """Instructions of a process that makes k runs of the example with the tree at root."""
    env = {**os.environ, "PYTHONPATH": str(root / "src"), "PYTHONHASHSEED": "0"}
    r = subprocess.run(
        ["valgrind", "--tool=cachegrind", "--cache-sim=no", "--cachegrind-out-file=/dev/null",
         sys.executable, str(script), str(root), example, str(k)],
        env=env, cwd=root, capture_output=True, text=True, check=False)
    m = re.search(r"I\s+refs:\s+([\d,]+)", r.stderr)
    if r.returncode != 0 or m is None:
        raise SystemExit(f"error: {root}: the run under valgrind failed: {r.stderr[-500:]}")
    return int(m.group(1).replace(",", ""))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old_root", type=Path)
    ap.add_argument("--example", choices=["1", "2"], default="1")
    ap.add_argument("--runs", type=int, default=None,
                    help="extra runs (default 200 for Example I, 20 for Example II)")
    args = ap.parse_args(argv)
    if args.runs is not None and args.runs < 1:
        ap.error(f"--runs {args.runs}: use at least 1")
    if shutil.which("valgrind") is None:
        ap.error("valgrind is not installed: install it (apt-get install valgrind) to count "
                 "instructions")
    if not (args.old_root / "bench" / "run.py").is_file():
        ap.error(f"{args.old_root}: no bench/run.py there: give the root of a phalanx tree")
    runs = args.runs or (200 if args.example == "1" else 20)
    trees = {"old": args.old_root.resolve(), "new": HERE}
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "runs.py"
        script.write_text(SCRIPT)
        jobs = [(tag, k) for tag in trees for k in (2, 2 + runs)]
        with ThreadPoolExecutor(2) as pool:
            counts = dict(zip(jobs, pool.map(
                lambda j: instructions(trees[j[0]], args.example, j[1], script), jobs),
                strict=True))
    per = {tag: (counts[(tag, 2 + runs)] - counts[(tag, 2)]) / runs for tag in trees}
    for tag in trees:
        print(f"{tag}: {per[tag] / 1e6:.2f} M instructions per run of Example {args.example}")
    print(f"new / old: {per['new'] / per['old']:.3f}")


if __name__ == "__main__":
    main()
