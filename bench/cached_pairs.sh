#!/usr/bin/env bash
# Alternating cached starts of `phalanx run examples/paper/example1.toml -q`: another tree
# (OLD_SRC, its src/ folder, e.g. from `git archive 5027e08`) and this one, each with its
# own warm compilation cache. Usage: bench/cached_pairs.sh OLD_SRC [PAIRS]
set -euo pipefail
old_src=$1; pairs=${2:-8}
here=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d)
# the command line's entry point (phalanx.cli.app since change 14, phalanx.cli before)
entry=$'try:\n from phalanx.cli.app import console\nexcept ImportError:\n from phalanx.cli import console\nconsole()'
trap 'rm -rf "$work"' EXIT
run() {  # run SRC CACHE
  PHALANX_CACHE_DIR=$2 PYTHONPATH=$1 python -c "$entry" run "$here/examples/paper/example1.toml" --out "$work/o_$RANDOM" -q
}
run "$old_src" "$work/c_old"; run "$here/src" "$work/c_new"  # fill the caches
for i in $(seq 1 "$pairs"); do
  s=$(date +%s.%N); run "$old_src" "$work/c_old"; m=$(date +%s.%N)
  run "$here/src" "$work/c_new"; e=$(date +%s.%N)
  python -c "print(f'pair $i old {$m - $s:.2f} s new {$e - $m:.2f} s')"
done
