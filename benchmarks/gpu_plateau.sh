#!/usr/bin/env bash
# Issue 3's plateau run on one GPU: the `paper` config on the 20,000 Panda end-effector training
# trajectories, lr 5e-4 on a cosine schedule over STEPS (planned so that the schedule ends inside
# the time limit) or constant (the paper's), stopped after MINUTES at the latest, evaluated every
# 1,000 steps:
#   bash benchmarks/gpu_plateau.sh OUTDIR MINUTES STEPS [fused|plain] [cosine|constant]
# Session 14 ran `... 5 100000 fused constant` on an H200: 43,000 steps in 5 minutes.
# "fused" (the default on GPUs) trains with the Pallas attention kernel (TrainConfig.fused_attention),
# "plain" with XLA's attention. Simulates the dataset first (MuJoCo C on the host's cores, ~10 s), alone:
# never at the same time as a timed run. Writes OUTDIR/plateau_log.jsonl (one line per evaluation);
# an existing runs_gpu/panda-ee-paper-plateau is resumed from its last checkpoint.
set -euo pipefail
out=${1:?usage: gpu_plateau.sh OUTDIR MINUTES STEPS [fused|plain] [cosine|constant]}
minutes=${2:?MINUTES}
steps=${3:?STEPS}
form=${4:-fused}
schedule=${5:-cosine}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
python3 experiments/pretrained.py data panda-ee --backend mujoco --quiet 2>&1 | tail -1
fused=--fused-attention=$([ "$form" = fused ] && echo on || echo off)
python3 experiments/pretrained.py train panda-ee --suffix paper-plateau --set config='"paper"' --set embed_dim=16 \
  --set learning_rate=5e-4 --set lr_schedule="\"$schedule\"" --set input_noise=0 --steps "$steps" --eval-every 1000 \
  --max-minutes "$minutes" --quiet --runs runs_gpu $fused
cp runs_gpu/panda-ee-paper-plateau/log.jsonl "$out/plateau_log.jsonl"
