"""Alternating bench runs of another tree and this one, and the median ratio per figure.

``python bench/keep_pairs.py OLD_ROOT [--pairs 6] [--only example1,cold,...] [--out DIR]``

OLD_ROOT is a tree with ``src/`` and ``bench/run.py`` (e.g. ``git archive 5027e08 | tar -x
-C OLD_ROOT``). Each pair runs ``bench/run.py --quick --json`` once per tree, in the order
old-new, new-old, old-new, ... (so a drift of the host's speed cancels in the median), with
the same benchmark options. Every run's JSON is kept in ``DIR``; the summary prints, for each
figure both trees report, the ratio new / old of every pair, the median, and whether a
higher value is better (figures in runs or steps per second, speedups) or a lower one
(seconds, bytes). The host's speed drifts between runs minutes apart, so single pairs are
noisy; figures that are ratios within one run (``example1_vs_c_ratio_per_pair``,
``lanes_speedup_vs_vmap``) are the steadier ones. ``--summary`` summarises the runs
already in DIR.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
OPTIONS = ["--quick", "--batch-sizes", "1,64,1024", "--example2-max-batch", "64"]


def higher_is_better(name: str, unit: str) -> bool:
    u = (unit or "").lower()
    return name.endswith("_per_s") or "speedup" in name or "/s" in u or name.endswith("_over_vmas")


def run_tree(root: Path, only: str, out: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(root / "src")}
    cmd = [sys.executable, str(root / "bench" / "run.py"), *OPTIONS, "--only", only,
           "--out", str(out)]
    t = time.perf_counter()
    subprocess.run(cmd, env=env, cwd=root, check=True, stdout=subprocess.DEVNULL)
    took = time.perf_counter() - t
    print(f"  {root.name}: {took:.0f} s, load {os.getloadavg()[0]:.1f}", flush=True)
    return json.loads(out.read_text())


def summarise(runs: dict[str, list[dict]], out: Path) -> None:
    units = {**runs["old"][0].get("units", {}), **runs["new"][0].get("units", {})}
    names = sorted(
        k for k, v in runs["new"][0].items()
        if isinstance(v, (int, float)) and isinstance(runs["old"][0].get(k), (int, float))
    )
    summary = {}
    print(f"\n{'figure':<48} {'better':<7} median  ratios (new / old)")
    for k in names:
        pairs = zip(runs["new"], runs["old"], strict=True)
        ratios = [n[k] / o[k] for n, o in pairs if o.get(k) and k in n]
        if not ratios:
            continue
        better = "higher" if higher_is_better(k, units.get(k, "")) else "lower"
        med = statistics.median(ratios)
        summary[k] = {"better": better, "median": med, "ratios": ratios}
        print(f"{k:<48} {better:<7} {med:6.3f}  " + " ".join(f"{r:.3f}" for r in ratios))
    (out / "summary.json").write_text(json.dumps(summary, indent=1))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old_root", type=Path)
    ap.add_argument("--pairs", type=int, default=6)
    ap.add_argument("--only", default="example1,cold,example2,batch,scaling,numpy,float32")
    ap.add_argument("--out", type=Path, default=Path("keep_pairs"))
    ap.add_argument("--summary", action="store_true", help="only summarise the runs in --out")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    runs: dict[str, list[dict]] = {"old": [], "new": []}
    if args.summary:
        for i in range(1, args.pairs + 1):
            if (args.out / f"new_{i}.json").exists() and (args.out / f"old_{i}.json").exists():
                for tag in runs:
                    runs[tag].append(json.loads((args.out / f"{tag}_{i}.json").read_text()))
        summarise(runs, args.out)
        return
    trees = {"old": args.old_root.resolve(), "new": HERE}
    for i in range(args.pairs):
        order = ("old", "new") if i % 2 == 0 else ("new", "old")
        print(f"pair {i + 1}", flush=True)
        for tag in order:
            runs[tag].append(run_tree(trees[tag], args.only, args.out / f"{tag}_{i + 1}.json"))
    summarise(runs, args.out)


if __name__ == "__main__":
    main()
