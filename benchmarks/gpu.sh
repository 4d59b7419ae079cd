#!/usr/bin/env bash
# The GPU benchmark set in one device call (about 6 minutes on an H100/H200, compiles included):
#   bash benchmarks/gpu.sh OUTDIR
# Training throughput of ours against the eqx.nn.MultiheadAttention reference in both attention
# forms (the GPU default, and the CPU form: hand-written backward + causal blocks of 16), then
# vmapped beam-25 decoding over 1,024 goals with one part removed at a time. Run nothing else on
# the machine meanwhile (simulating a dataset on its cores slowed both models ~1.8x in session 5).
set -euo pipefail
out=${1:?usage: benchmarks/gpu.sh OUTDIR}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
(nvidia-smi --query-gpu=name --format=csv,noheader; python3 -c "import jax; print('jax', jax.__version__)") | tee "$out/log.txt"
python3 benchmarks/train.py --steps 20 --json "$out/train_gpu_form.json" 2>&1 | tail -3 | tee -a "$out/log.txt"
python3 benchmarks/train.py --steps 20 --manual-backward on --causal-block 16 --json "$out/train_cpu_form.json" 2>&1 \
  | tail -3 | tee -a "$out/log.txt"
for variant in base no-gather no-decode no-score; do
  python3 benchmarks/decode_breakdown.py --variant "$variant" --batch 1024 --repeat 5 2>&1 | tail -1 | tee -a "$out/log.txt"
done
