# Sourced by the queue scripts: one sweep that survives the 10-minute job limit.
#   resumable_sweep --env ... --algo ... --tag TAG [flags]
# runs `experiments.sweep` into runs/sweeps/TAG with --time-limit set to what is left of LIMIT
# seconds (counted from QUEUE_START, the stage's start): a sweep that does not finish stops with a
# checkpoint and exit 75, and the same stage called again on the same warm machine (runs/ is kept
# between calls there) passes --resume and continues it bit for bit; a finished sweep (its
# summary.json exists) is skipped. Output goes to runs/log-TAG.txt, the last lines to $log.
# A fresh machine starts from scratch: a csac-rebrac checkpoint of 4 seeds is 92 MiB, rebrac's 25 MiB,
# over what a call can carry beside the wheels (docs/speed.md, "Runs longer than one job").
QUEUE_START=${QUEUE_START:-$(date +%s)}
LIMIT=${LIMIT:-520}

resumable_sweep() {
  local tag="" prev=""
  for a in "$@"; do [ "$prev" = "--tag" ] && tag=$a; prev=$a; done
  [ -n "$tag" ] || { echo "resumable_sweep: --tag is required" >&2; return 2; }
  local dir=runs/sweeps/$tag resume=""
  if [ -f "$dir/summary.json" ]; then echo "[$tag] finished earlier" | tee -a "$log"; return 0; fi
  [ -d "$dir/checkpoints" ] && resume=--resume
  local left=$(( LIMIT - ($(date +%s) - QUEUE_START) ))
  if [ "$left" -le 30 ]; then echo "[$tag] not started: ${left} s left of LIMIT" | tee -a "$log"; return 75; fi
  python3 -m experiments.sweep --out runs/sweeps --eval-episodes 100 --time-limit "$left" $resume "$@" \
    > "runs/log-$tag.txt" 2>&1
  local rc=$?
  echo "[$tag] exit $rc after $(( $(date +%s) - QUEUE_START )) s" | tee -a "$log"
  grep -v "it/s\]$" "runs/log-$tag.txt" | tail -4 >> "$log"
  return $rc
}
