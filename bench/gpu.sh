#!/usr/bin/env bash
# Run phalanx's benchmarks on a GPU machine (an H100 or H200 with JAX for CUDA installed).
#
#   bash bench/gpu.sh [OUTDIR]        (OUTDIR defaults to $OUT, else bench/build/gpu)
#
# Writes OUTDIR/gpu_bench.json (every figure, as bench/run.py --json) and OUTDIR/gpu_bench.log.
# Sized for about 10 minutes of GPU time: larger batches and swarms than on the CPU, fewer
# repeats; the cold-start and NumPy benchmarks stay on the CPU figures.
set -euo pipefail
cd "$(dirname "$0")/.."
OUTDIR="${1:-${OUT:-bench/build/gpu}}"
mkdir -p "$OUTDIR"
{
  echo "== machine"; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
  python -c "import jax; print('jax', jax.__version__, jax.devices())"
} 2>&1 | tee "$OUTDIR/gpu_bench.log"
# phalanx itself, without touching the machine's JAX
python -c "import phalanx" 2>/dev/null || pip install --no-deps -e . >>"$OUTDIR/gpu_bench.log" 2>&1
export XLA_PYTHON_CLIENT_PREALLOCATE=false
timeout 560 python bench/run.py --only example1,example2,batch,scaling,float32 --quick \
  --batch-sizes 1,64,1024,4096,16384,65536 --example2-max-batch 16384 \
  --dense-sizes 6,64,256,1024,4096,8192 --sparse-sizes 1000,10000,100000,1000000 \
  --out "$OUTDIR/gpu_bench.json" 2>&1 | tee -a "$OUTDIR/gpu_bench.log"
echo "wrote $OUTDIR/gpu_bench.json"
