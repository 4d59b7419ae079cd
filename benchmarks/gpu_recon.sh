#!/usr/bin/env bash
# Issue 3's reconstruction target on one GPU: the `panda-ee` recipe (batch 256, cosine lr over
# STEPS, the checkpoint picked by the validation reconstruction error) at embed_dim WIDTH (default 64,
# the shipped width), with the beta-NLL's gradient weighting (TrainConfig.nll_beta = BETA, default
# 0.5), PASSES rollout passes (TrainConfig.rollout_passes, parallel scheduled sampling; default 0)
# and EPISODES simulated Panda episodes (default 24,576: 20,000 for training; more join the training
# split, the validation and test splits staying the same), stopped after MINUTES at the latest:
#   bash benchmarks/gpu_recon.sh OUTDIR MINUTES STEPS [BETA] [WIDTH] [PASSES] [EPISODES]
# Then, on any machine: python benchmarks/recon_breakdown.py --model
# OUTDIR/panda-ee-beta<BETA>-w<WIDTH>[-r<PASSES>][-e<EPISODES>].gjm --count 2048. Simulates the dataset
# first if it is missing (MuJoCo C: 100 s for 135,168 episodes on 16 cores); two runs may share a GPU
# once it exists. An existing run folder is resumed from its last checkpoint, so a schedule longer than
# one device call runs as the same command twice. The shipped `panda-ee` (session 27: 0.89 cm on the
# test set) is `OUT MINUTES 64000 0.5 64 0 135168`, run twice beside a width-128 run.
set -euo pipefail
out=${1:?usage: gpu_recon.sh OUTDIR MINUTES STEPS [BETA] [WIDTH] [PASSES] [EPISODES]}
minutes=${2:?MINUTES}
steps=${3:?STEPS}
beta=${4:-0.5}
width=${5:-64}
passes=${6:-0}
episodes=${7:-24576}
name=beta$beta-w$width
if [ "$passes" != 0 ]; then name=$name-r$passes; fi
if [ "$episodes" != 24576 ]; then name=$name-e$episodes; fi
mkdir -p "$out"
export PYTHONUNBUFFERED=1
# two runs may share one GPU (each would preallocate 75 % of it: the second failed to, with errors), and a
# resumed run in a later call on the same machine finds its programs compiled (169 -> 24 s to the
# first 500 steps, session 26)
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.4}
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/runs_gpu/jax_cache}
python3 experiments/pretrained.py data panda-ee --backend mujoco --set episodes="$episodes" --quiet 2>&1 | tail -1
python3 experiments/pretrained.py train panda-ee --suffix "$name" --set nll_beta="$beta" --set embed_dim="$width" \
  --set rollout_passes="$passes" --set episodes="$episodes" \
  --set checkpoint_metric='"recon_err_mean"' --steps "$steps" --eval-every 500 --max-minutes "$minutes" \
  --quiet --runs runs_gpu
cp "runs_gpu/panda-ee-$name/log.jsonl" "$out/recon_${name}_log.jsonl"
cp "runs_gpu/panda-ee-$name/best.gjm" "$out/panda-ee-$name.gjm"
