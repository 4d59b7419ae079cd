#!/usr/bin/env bash
# Train several pretrained models (or variants) at once on one GPU, one process each.
#   experiments/train_parallel.sh LOGDIR MINUTES "name[:suffix[:key=json,...]]" ...
# Datasets are simulated first (MuJoCo C on all cores), then every run starts in the background;
# each stops, checkpointed, after MINUTES (rerun to resume).
set -euo pipefail
logdir=$1; minutes=$2; shift 2
mkdir -p "$logdir"
names=(); for spec in "$@"; do names+=("${spec%%:*}"); done
python3 experiments/pretrained.py data "${names[@]}" --backend mujoco --quiet
export XLA_PYTHON_CLIENT_PREALLOCATE=false
pids=()
for spec in "$@"; do
  IFS=: read -r name suffix sets <<<"$spec"
  extra=(); [ -n "${suffix:-}" ] && extra+=(--suffix "$suffix")
  IFS=, read -ra pairs <<<"${sets:-}"; for p in "${pairs[@]}"; do extra+=(--set "$p"); done
  python3 experiments/pretrained.py train "$name" --max-minutes "$minutes" --eval-every 500 --quiet "${extra[@]}" \
    >"$logdir/${name}${suffix:+-$suffix}.log" 2>&1 &
  pids+=($!)
done
status=0; for pid in "${pids[@]}"; do wait "$pid" || status=1; done
exit $status
