#!/usr/bin/env bash
# Behavior policies and datasets for one env on a GPU host, in one call of under 10 minutes:
#   bash experiments/queues/behavior.sh halfcheetah
# SAC trains online in MJX (snapshots written as they are made, training capped at TRAIN_SECONDS),
# the levels are committed under datasets/policies/, their reference returns are measured in
# Gymnasium (100 episodes each), then the five datasets are written (medium-replay from the run's
# own buffer, the others rolled out in Gymnasium with the card's recipe: the same bytes on any
# machine). Everything finished is copied to $OUT when the command ends or is cut by LIMIT.
# BEHAVIOR_ARGS overrides the recipe (e.g. "--num-envs 64 --updates-per-step 32").
set -uo pipefail
env=${1:?env}
OUT=${OUT:-runs/behavior-out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 CAC_DATA=${CAC_DATA:-$PWD/runs/cache} JAX_COMPILATION_CACHE_DIR=$PWD/runs/jax-cache
recipe=${BEHAVIOR_ARGS:---num-envs 32 --updates-per-step 16 --snapshot-every 64000 --start-steps 64000 --env-steps 4096000}
timeout "${LIMIT:-520}" python3 -m experiments.make_dataset --train-behavior "$env" --write-datasets \
  --max-seconds "${TRAIN_SECONDS:-300}" $recipe 2>&1 | tr '\r' '\n' | grep -v "it/s\]$" | tail -200 > "$OUT/log-behavior-$env.txt"
mkdir -p "$OUT/policies" "$OUT/cards" "$OUT/snapshots" "$OUT/host"
cp datasets/policies/"$env"-* "$OUT/policies/" 2>/dev/null
cp datasets/cards/"$env"-* "$OUT/cards/" 2>/dev/null
cp "$CAC_DATA/behavior/$env"/* "$OUT/snapshots/" 2>/dev/null
cp "$CAC_DATA/datasets/$env"-*.host.json "$OUT/host/" 2>/dev/null
ls -R "$OUT" | head -80
