#!/usr/bin/env bash
# The GPU benchmark set in one device call (about 8 minutes on an H100/H200, compiles included):
#   bash benchmarks/gpu.sh OUTDIR
# Training throughput of ours against the eqx.nn.MultiheadAttention reference: the GPU default
# (plain masked attention under autodiff) and the fused Pallas kernel (model/fused_attention.py,
# not yet measured on a GPU: if it wins, set attention.FUSED_KERNEL = None, "on GPUs"); an op
# profile of the fused step; then vmapped beam-25 decoding over 1,024 goals with one part removed
# at a time, and with the ancestry cache layout (decode/cache.py's ANCESTRY_CACHE, not yet measured
# on a GPU: if it wins, set it to None, "on GPUs"). Run nothing else on the machine meanwhile
# (simulating a dataset on its cores slowed both models ~1.8x in session 5). Each command has its
# own time limit so that one failure or hang leaves the rest measured. The paper-config plateau run is benchmarks/gpu_plateau.sh.
set -uo pipefail
out=${1:?usage: benchmarks/gpu.sh OUTDIR}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
log="$out/log.txt"
(nvidia-smi --query-gpu=name --format=csv,noheader; python3 -c "import jax; print('jax', jax.__version__)") | tee "$log"
timeout 150 python3 benchmarks/train.py --steps 20 --fused-kernel on --json "$out/train_fused.json" 2>&1 | tail -9 | tee -a "$log"
timeout 120 python3 benchmarks/train.py --steps 20 --json "$out/train_gpu_form.json" 2>&1 | tail -3 | tee -a "$log"
timeout 90 python3 benchmarks/profile_ops.py train --fused-kernel on --out "$out/profile_train_fused" --top 40 2>&1 \
  | tail -41 | tee -a "$log"
for variant in base ancestry no-gather no-decode no-score; do
  timeout 70 python3 benchmarks/decode_breakdown.py --variant "$variant" --batch 1024 --repeat 5 2>&1 | tail -1 | tee -a "$log"
done
