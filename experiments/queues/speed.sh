#!/usr/bin/env bash
# The speed bench (issue 34 items 2-4) in ONE GPU job, today's code and each lever measured in it:
#   bash experiments/queues/speed.sh bench     # whole stage <= SPEED_BUDGET_S (default 465 s)
#   SPEED_QUICK=1 bash experiments/queues/speed.sh bench   # tiny sizes, every code path (CPU test)
# Parts, in order of importance, each a python process under its own `timeout` (one hang loses only
# itself) and each skipped when the stage's budget left is too small:
#   1 base:   rebrac, csac-rebrac (10 critics) at batch 1024, iql, td3bc at 256; 4 and 16 seeds;
#             then the MJX eval of 100 episodes x 1000 steps (first call = compile + run, warm median)
#             and, in the same process, a jax.profiler trace of one more call (one timed chunk) of the
#             rebrac and csac-rebrac x4 programs: kernels/update, device busy vs gap time, top kernels
#   2 cmdbuf-while: XLA_FLAGS set before jax starts (a separate process): command buffers with
#             WHILE,CONDITIONAL added; rebrac, csac-rebrac x4
#   3 levers: unroll 10, bf16, unroll 4, tf32, float32 (compiled 4 programs at a time, in that order:
#             a wave past the budget is recorded as skipped), rebrac and csac-rebrac at 4 seeds,
#             entries "rebrac [unroll=10]", ... beside base's baseline "rebrac"
#   4 cmdbuf-off: command buffers off (--xla_gpu_enable_command_buffer=)
# After each part the parts are merged into $OUT/bench_gpu.json + .md (so a cut job keeps what it
# measured); at the end the parts are removed, the smallest trace (< 15 MiB) is kept, and the
# summary table is printed. $OUT gets: bench_gpu.json, bench_gpu.md, log-speed.txt, trace-*.json.gz
# (and parts/*.json only while running or when the final merge failed). Synthetic data: no dataset step.
set -uo pipefail
stage=${1:?stage (bench)}
OUT=${OUT:-results/speed}
mkdir -p "$OUT/parts"
export PYTHONUNBUFFERED=1
unset JAX_COMPILATION_CACHE_DIR   # compile times must be real compiles
PY=${PYTHON:-python3}
BUDGET=${SPEED_BUDGET_S:-465}
log="$OUT/log-speed.txt"
commit=$(git rev-parse HEAD 2>/dev/null || echo "${CAC_GIT_COMMIT:-unknown}")
export CAC_GIT_COMMIT=$commit
start=$SECONDS
scaled() { echo $(( $1 * ${SPEED_CAP_SCALE:-1} )); }   # SPEED_CAP_SCALE: slower machines (the CPU test)
left() { echo $((BUDGET - (SECONDS - start))); }
say() { echo "[speed $((SECONDS - start))s] $*" | tee -a "$log"; }
# part NAME CAP MIN cmd...: run cmd under timeout min(CAP, budget left - 15 s), skipped below MIN s
part() {
  local name=$1 cap=$2 min=$3; shift 3
  cap=$(scaled "$cap")
  local t=$(( $(left) - 15 )); (( t > cap )) && t=$cap
  if (( t < min )); then say "$name: skipped ($(left) s of the budget left)"; return; fi
  say "$name: start (timeout ${t}s)"
  timeout -k 5 "$t" "$@" 2>&1 | tee -a "$log"
  say "$name: exit ${PIPESTATUS[0]}"
  merge
}
merge() {
  local files=()
  for f in base levers cmdbuf-while cmdbuf-off profile; do
    [[ -s $OUT/parts/$f.json ]] && files+=("$OUT/parts/$f.json")
  done
  [[ -s $OUT/parts/base.json || -s $OUT/parts/levers.json || -s $OUT/parts/cmdbuf-while.json ]] || return 1
  [[ ${files[0]} == *profile.json ]] && return 1
  local list; list=$(IFS=,; echo "${files[*]}")
  env -u XLA_FLAGS JAX_PLATFORMS=cpu timeout 60 "$PY" -m experiments.bench --render "$list" --out "$OUT/bench_gpu.json" \
    --md "$OUT/bench_gpu.md" > /dev/null 2>>"$log"
}

if [[ -n ${SPEED_QUICK:-} ]]; then   # CPU smoke sizes: every path, seconds per call
  ROWS=5000; SEEDS=1,2; LSEEDS=1; STEPS="rebrac=50,csac-rebrac=50,iql=50,td3bc=50"; REP=2
  EVAL="--eval-episodes 2 --eval-max-steps 20 --eval-repeats 1"; LEVERS=unroll=2,precision=bfloat16
  WORKERS=2; LWORKERS=2; BATCH=rebrac=64,csac-rebrac=64,iql=64,td3bc=64  # the CPU cannot do 1024
else
  # Sized from the H200 rates of 2026-12-21 (4 seeds, per seed: rebrac 1,104/s, csac-rebrac ~540,
  # iql 2,209, td3bc 2,809): about 1 s per timed call at 4 seeds, at most ~4 s at 16 seeds.
  ROWS=1000000; SEEDS=4,16; LSEEDS=4; STEPS="rebrac=1000,csac-rebrac=500,iql=2000,td3bc=2000"; REP=3
  EVAL="--eval-episodes 100 --eval-max-steps 1000 --eval-repeats 2"
  LEVERS=unroll=10,precision=bfloat16,unroll=4,precision=tensorfloat32,precision=float32
  WORKERS=8; LWORKERS=4; BATCH=recommended
fi
common=(--matrix --batch "$BATCH" --algo-steps "$STEPS" --steps 1000 --repeats "$REP" --rows "$ROWS"
        --max-call-s 10 --compile-workers "$WORKERS" --skip compile,loop,envs)

case $stage in
  bench)
    say "commit $commit; budget ${BUDGET}s; XLA_FLAGS='${XLA_FLAGS:-}'; $(date -u +%FT%TZ)"
    command -v nvidia-smi > /dev/null && nvidia-smi --query-gpu=name,driver_version,clocks.sm,power.limit \
      --format=csv 2>&1 | tee -a "$log"
    # the profile traces one more call of base's own compiled rebrac / csac-rebrac x4 programs
    part base 240 60 "$PY" -m experiments.bench "${common[@]}" --algos rebrac,csac-rebrac,iql,td3bc \
      --seeds "$SEEDS" $EVAL --budget-s $(scaled 180) --out "$OUT/parts/base.json" \
      --profile-algos rebrac,csac-rebrac --profile-seeds "$LSEEDS" --profile-out "$OUT/parts/profile.json" \
      --trace-dir /tmp/cac_speed_trace
    cb="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
    XLA_FLAGS="${XLA_FLAGS:-} $cb" part cmdbuf-while 75 40 "$PY" -m experiments.bench "${common[@]}" \
      --algos rebrac,csac-rebrac --seeds "$LSEEDS" --skip compile,loop,envs,eval --variant cmdbuf-while \
      --budget-s $(scaled 60) --out "$OUT/parts/cmdbuf-while.json"
    # levers in waves of LWORKERS programs (2 levers x 2 algorithms), the likeliest gains first; each
    # wave is saved once timed, and a wave past --budget-s is recorded as skipped
    part levers 150 60 "$PY" -m experiments.bench "${common[@]}" --algos rebrac,csac-rebrac --seeds "$LSEEDS" \
      --levers "$LEVERS" --levers-only --lever-algos rebrac,csac-rebrac --lever-seeds "$LSEEDS" \
      --skip compile,loop,envs,eval --compile-workers "$LWORKERS" --budget-s $(scaled 120) --out "$OUT/parts/levers.json"
    merge
    XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=" part cmdbuf-off 80 40 "$PY" -m experiments.bench \
      "${common[@]}" --algos rebrac,csac-rebrac --seeds "$LSEEDS" --skip compile,loop,envs,eval --variant cmdbuf-off \
      --budget-s $(scaled 65) --out "$OUT/parts/cmdbuf-off.json"
    if merge; then
      # keep one trace under 15 MiB (the smallest), then drop the parts: $OUT stays at <= 4 files
      "$PY" - "$OUT/parts/profile.json" "$OUT" <<'EOF' 2>&1 | tee -a "$log"
import json, os, shutil, sys
try:
    profs = json.load(open(sys.argv[1]))
except (OSError, ValueError):
    sys.exit(0)
profs = profs.get("profiles", [profs])
ok = [p for p in profs if p.get("trace") and os.path.exists(p["trace"]) and os.path.getsize(p["trace"]) < 15 * 2**20]
if ok:
    p = min(ok, key=lambda p: os.path.getsize(p["trace"]))
    dest = os.path.join(sys.argv[2], f"trace-{p['algo']}-x{p['seeds']}.json.gz")
    shutil.copy(p["trace"], dest)
    print(f"kept {dest} ({os.path.getsize(dest) / 2**20:.1f} MiB)")
EOF
      rm -rf "$OUT/parts"
      say "done in $((SECONDS - start))s: $OUT/bench_gpu.json, $OUT/bench_gpu.md"
      cat "$OUT/bench_gpu.md"
    else
      say "merge failed or nothing measured: the parts stay in $OUT/parts"
    fi
    ;;
  *) echo "unknown stage $stage (bench)" >&2; exit 2 ;;
esac
