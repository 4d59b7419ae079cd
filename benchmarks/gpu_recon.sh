#!/usr/bin/env bash
# Issue 3's reconstruction target on one GPU: the shipped `panda-ee` recipe (batch 256, cosine lr
# over STEPS) at embed_dim WIDTH (default 64, the shipped width) with the beta-NLL's gradient
# weighting (TrainConfig.nll_beta = BETA; the CPU probe in benchmarks/RESULTS.md, session 12, used
# 0.5) and PASSES rollout passes (TrainConfig.rollout_passes, parallel scheduled sampling; default 0),
# the checkpoint picked by the validation reconstruction error, stopped after MINUTES at the latest:
#   bash benchmarks/gpu_recon.sh OUTDIR MINUTES STEPS [BETA] [WIDTH] [PASSES]
# Then, on any machine: python benchmarks/recon_breakdown.py --model OUTDIR/panda-ee-beta<BETA>-w<WIDTH>[-r<PASSES>].gjm
# --count 2048 (the shipped model: 2.99 cm). Simulates the dataset first if it is missing (MuJoCo C,
# ~10 s); two runs may share a GPU once it exists. An existing run folder is resumed from its last checkpoint.
set -euo pipefail
out=${1:?usage: gpu_recon.sh OUTDIR MINUTES STEPS [BETA] [WIDTH] [PASSES]}
minutes=${2:?MINUTES}
steps=${3:?STEPS}
beta=${4:-0.5}
width=${5:-64}
passes=${6:-0}
name=beta$beta-w$width
if [ "$passes" != 0 ]; then name=$name-r$passes; fi
mkdir -p "$out"
export PYTHONUNBUFFERED=1
python3 experiments/pretrained.py data panda-ee --backend mujoco --quiet 2>&1 | tail -1
python3 experiments/pretrained.py train panda-ee --suffix "$name" --set nll_beta="$beta" --set embed_dim="$width" \
  --set rollout_passes="$passes" \
  --set checkpoint_metric='"recon_err_mean"' --steps "$steps" --eval-every 500 --max-minutes "$minutes" \
  --quiet --runs runs_gpu
cp "runs_gpu/panda-ee-$name/log.jsonl" "$out/recon_${name}_log.jsonl"
cp "runs_gpu/panda-ee-$name/best.gjm" "$out/panda-ee-$name.gjm"
