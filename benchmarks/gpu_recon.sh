#!/usr/bin/env bash
# Issue 3's reconstruction target on one GPU: the shipped `panda-ee` recipe (width 64, batch 256,
# cosine lr over STEPS) with the beta-NLL's gradient weighting (TrainConfig.nll_beta = BETA; the
# CPU probe in benchmarks/RESULTS.md, session 12, used 0.5), the checkpoint picked by the
# validation reconstruction error, stopped after MINUTES at the latest:
#   bash benchmarks/gpu_recon.sh OUTDIR MINUTES STEPS [BETA]
# Then, on any machine: python benchmarks/recon_breakdown.py --model runs_gpu/panda-ee-beta/best.gjm
# --count 2048 (the shipped model: 2.99 cm). Simulates the dataset first (MuJoCo C, ~10 s), alone.
# An existing runs_gpu/panda-ee-beta is resumed from its last checkpoint.
set -euo pipefail
out=${1:?usage: gpu_recon.sh OUTDIR MINUTES STEPS [BETA]}
minutes=${2:?MINUTES}
steps=${3:?STEPS}
beta=${4:-0.5}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
python3 experiments/pretrained.py data panda-ee --backend mujoco --quiet 2>&1 | tail -1
python3 experiments/pretrained.py train panda-ee --suffix beta --set nll_beta="$beta" \
  --set checkpoint_metric='"recon_err_mean"' --steps "$steps" --eval-every 500 --max-minutes "$minutes" \
  --quiet --runs runs_gpu
cp runs_gpu/panda-ee-beta/log.jsonl "$out/recon_log.jsonl"
cp runs_gpu/panda-ee-beta/best.gjm "$out/panda-ee-beta.gjm"
