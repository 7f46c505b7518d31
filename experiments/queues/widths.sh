#!/usr/bin/env bash
# The conformal agent's width ablation on a GPU host, in calls of under 10 minutes that resume:
#   bash experiments/queues/widths.sh ablation-hopper     # 4 sweeps at once, each stopped by --time-limit
#   bash experiments/queues/widths.sh ablation-hopper     # again on the same warm machine: resumes them
# Cells (csac-rebrac, hopper-medium, SEEDS seeds x STEPS updates, batch 1024, 100 MJX episodes at
# STEPS/2 and STEPS, --certify): conformal=false (the ensemble without its term), and the conformal
# term with width = ensemble / behavior / rnd. The four sweeps run as four processes on the one GPU
# (each alone leaves it mostly idle at 2 seeds), each with --time-limit LIMIT: a sweep that does not
# finish stops with a checkpoint and exit 75, and the next call of the same stage resumes it
# (`--resume`, bit-identical); a finished sweep is skipped. Nothing but runs/ persists between calls,
# and only on a warm machine: everything worth keeping goes to $OUT after every call (the sweep
# directories without their checkpoints, and the logs).
set -uo pipefail
stage=${1:?stage}
OUT=${OUT:-results/sweeps}
SEEDS=${SEEDS:-2}
STEPS=${STEPS:-100000}
LIMIT=${LIMIT:-420}
mkdir -p "$OUT" runs/sweeps
export PYTHONUNBUFFERED=1 CAC_DATA=${CAC_DATA:-$PWD/runs/cache} JAX_COMPILATION_CACHE_DIR=$PWD/runs/jax-cache
# four processes share the GPU: none may take the default 75% of its memory
export XLA_PYTHON_CLIENT_PREALLOCATE=false
log="$OUT/log-$stage.txt"
start=$(date +%s)

data() {  # the card's recipe, checked against the card's content hash (skipped when already made)
  python3 -m experiments.make_dataset "$1" --streams 32 --seed 0 2>&1 | tail -5 | tee -a "$log"
}

# one sweep, new or resumed: sweep TAG FLAGS...
sweep() {
  local tag=$1; shift
  local dir=runs/sweeps/$tag resume=""
  if [ -f "$dir/summary.json" ]; then echo "[$tag] finished earlier" | tee -a "$log"; return 0; fi
  [ -d "$dir/checkpoints" ] && resume=--resume
  local left=$(( LIMIT - ($(date +%s) - start) ))
  python3 -m experiments.sweep --out runs/sweeps --tag "$tag" --eval-episodes 100 --time-limit "$left" \
    $resume "$@" > "runs/log-$tag.txt" 2>&1
  local rc=$?
  echo "[$tag] exit $rc after $(( $(date +%s) - start )) s" | tee -a "$log"
  grep -v "it/s\]$" "runs/log-$tag.txt" | tail -4 >> "$log"
}

pack() {  # the sweep directories without checkpoints (too big to carry), and every log
  tar czf "$OUT/sweeps-$stage.tgz" --exclude=checkpoints -C runs sweeps $(cd runs && ls log-*.txt 2>/dev/null)
}

case $stage in
  ablation-hopper)
    data hopper-medium
    common=(--env hopper-medium --algo csac-rebrac --seeds "$SEEDS" --steps "$STEPS" --eval-every $((STEPS / 2))
            --checkpoint-every $((STEPS / 10)) --batch-size 1024 --certify)
    label=$((STEPS / 1000))k
    sweep "hopper-medium-csac-rebrac-noconf-$label" "${common[@]}" --set conformal=false &
    sweep "hopper-medium-csac-rebrac-ensemble-$label" "${common[@]}" &
    sweep "hopper-medium-csac-rebrac-behavior-$label" "${common[@]}" --set width=behavior &
    sweep "hopper-medium-csac-rebrac-rnd-$label" "${common[@]}" --set width=rnd &
    wait
    ;;
  *) echo "unknown stage $stage"; exit 2 ;;
esac
pack
echo "widths.sh $stage: done after $(( $(date +%s) - start )) s" | tee -a "$log"
