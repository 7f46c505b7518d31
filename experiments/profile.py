"""Profile one compiled training program: where does an update's time go?

    python -m experiments.profile --algo csac --seeds 1 --steps 2000 --out results/profile_gpu.json
    python -m experiments.profile --algo rebrac,csac-rebrac --seeds 4 --steps 1000 --batch recommended \
        --out profile.json        # several: {"profiles": [summary, ...]}, one process

Runs the bench's synthetic program (same data, batch 256, calibration every 50 updates) once to
compile and warm up, then once more under `jax.profiler.trace` with a Perfetto trace, and reads that
trace back: device kernels per update, the union of their busy time per update, the wall time per
update, and the kernels that take most of it. A GPU that is busy for a small fraction of the wall
time is bound by kernel launches and loop overhead, not by arithmetic; a busy one is bound by its kernels.
The raw trace stays in --trace-dir (open it in ui.perfetto.dev or TensorBoard).
"""
from __future__ import annotations

import argparse
import collections
import datetime
import glob
import gzip
import json
import os
import sys
import time

import jax

from cac_jax.training import sharding
from cac_jax.agents import make_agent
from cac_jax.lab.benchmarks import (ACT_DIM, OBS_DIM, precision_scope, recommended_batch_size, synthetic_data,
                                    train_config)
from cac_jax.lab.timing import device_info
from cac_jax.training.train import make_train


def read_trace(path: str) -> list:
    with gzip.open(path) as f:
        trace = json.load(f)
    return trace["traceEvents"] if isinstance(trace, dict) else trace


def busy_union(intervals) -> float:
    """Total length of the union of [start, end) intervals (overlapping streams count once)."""
    total, cur_start, cur_end = 0.0, None, None
    for start, end in sorted(intervals):
        if cur_end is None or start > cur_end:
            if cur_end is not None:
                total += cur_end - cur_start
            cur_start, cur_end = start, end
        else:
            cur_end = max(cur_end, end)
    if cur_end is not None:
        total += cur_end - cur_start
    return total


def device_kernels(events: list) -> list:
    """Complete ('X') events on accelerator processes ('/device:...'); on a CPU, XLA's own threads."""
    procs = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {(e["pid"], e["tid"]): e["args"]["name"] for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    on_device = [e for e in events if e.get("ph") == "X" and procs.get(e["pid"], "").startswith("/device:")]
    if on_device:
        return on_device
    return [e for e in events if e.get("ph") == "X" and "XLA" in threads.get((e["pid"], e.get("tid")), "")]


def summarize(kernels: list, updates: int, wall_s: float, top: int = 15) -> dict:
    intervals = [(e["ts"], e["ts"] + e.get("dur", 0.0)) for e in kernels]
    busy_us = busy_union(intervals)
    by_name = collections.defaultdict(lambda: [0, 0.0])
    for e in kernels:
        by_name[e["name"]][0] += 1
        by_name[e["name"]][1] += e.get("dur", 0.0)
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
    wall_us = wall_s * 1e6
    return {"updates": updates, "wall_us_per_update": wall_us / updates,
            "kernels_per_update": len(kernels) / updates, "busy_us_per_update": busy_us / updates,
            "gap_us_per_update": (wall_us - busy_us) / updates,
            "kernel_sum_us_per_update": sum(d for _, d in by_name.values()) / updates,
            "device_busy_fraction": busy_us / wall_us if wall_us else None,
            "mean_kernel_us": (sum(d for _, d in by_name.values()) / len(kernels)) if kernels else None,
            "top_kernels": [{"name": n[:120], "calls_per_update": c / updates, "us_per_update": d / updates}
                            for n, (c, d) in ranked]}


def profile_one(algo: str, args, data, rows: int) -> dict:
    """Compile, warm up, time one untraced call, then trace one more call and summarise it."""
    batch = recommended_batch_size(algo) if args.batch == "recommended" else int(args.batch)
    agent = make_agent(algo, OBS_DIM, ACT_DIM)
    sweep = sharding.make_sweep(make_train(agent, train_config(args.steps, args.unroll, batch)), args.seeds,
                                jax.local_devices()[:1])
    placed = sweep.place(sharding.seed_keys(range(args.seeds)), data)
    with precision_scope(args.precision):
        compiled = sweep.lower(*placed).compile()
    jax.block_until_ready(compiled(*placed))  # warm-up, outside the trace
    start = time.perf_counter()
    jax.block_until_ready(compiled(*placed))
    untraced_s = time.perf_counter() - start
    stamp = datetime.datetime.now().strftime("%Y%m%d_%H%M%S")
    trace_dir = os.path.join(args.trace_dir, f"{algo}_s{args.seeds}_u{args.unroll}_{stamp}")
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*placed))
        traced_s = time.perf_counter() - start
    files = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    if not files:
        raise RuntimeError(f"no perfetto trace was written under {trace_dir}")
    summary = summarize(device_kernels(read_trace(files[0])), args.steps, untraced_s)
    summary.update(algo=algo, seeds=args.seeds, unroll=args.unroll, batch_size=batch,
                   precision=args.precision or "default", rows=rows, untraced_s=untraced_s, traced_s=traced_s,
                   traced_wall_us_per_update=traced_s * 1e6 / args.steps,
                   updates_per_s=args.seeds * args.steps / untraced_s,
                   updates_per_s_per_seed=args.steps / untraced_s, trace=files[0],
                   trace_bytes=os.path.getsize(files[0]), device=device_info(),
                   date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
    print(f"{algo} x{args.seeds} (batch {batch}, unroll {args.unroll}) on {summary['device']['device_kind']}: "
          f"{summary['wall_us_per_update']:.1f} us/update wall, {summary['kernels_per_update']:.1f} kernels/update, "
          f"device busy {summary['busy_us_per_update']:.1f} us/update ({100 * summary['device_busy_fraction']:.0f}%), "
          f"gaps {summary['gap_us_per_update']:.1f} us/update", flush=True)
    for k in summary["top_kernels"][:8]:
        print(f"  {k['us_per_update']:7.2f} us/update  {k['calls_per_update']:6.2f} calls  {k['name']}")
    return summary


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", default="csac", help="one registry name, or several comma-separated")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--steps", type=int, default=2000, help="updates in the traced call (multiple of 1000 above 1000)")
    p.add_argument("--batch", default="256", help="batch size, or 'recommended' (the agent's RECOMMENDED_BATCH_SIZE)")
    p.add_argument("--precision", default=None, help="jax.default_matmul_precision (default: JAX's)")
    p.add_argument("--rows", type=int, default=None, help="synthetic rows (default 1M on GPU, 100k on CPU)")
    p.add_argument("--unroll", type=int, default=1)
    p.add_argument("--trace-dir", default="/tmp/cac_profile")
    p.add_argument("--out", default=None, help="write the summary JSON here (several algorithms: {'profiles': [...]})")
    args = p.parse_args(argv)
    rows = args.rows or (100_000 if jax.default_backend() == "cpu" else 1_000_000)
    data = synthetic_data(rows, jax.random.PRNGKey(0))
    algos = [a for a in args.algo.split(",") if a]
    summaries, status = [], 0
    for algo in algos:
        try:
            summaries.append(profile_one(algo, args, data, rows))
        except Exception as error:  # one failing algorithm must not lose the others
            print(f"error: {algo}: {type(error).__name__}: {error}", file=sys.stderr)
            summaries.append({"algo": algo, "seeds": args.seeds, "unroll": args.unroll,
                              "error": f"{type(error).__name__}: {error}"})
            status = 2
        if args.out:
            os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
            with open(args.out, "w") as f:
                json.dump(summaries[0] if len(algos) == 1 else {"profiles": summaries}, f, indent=1)
    return status


if __name__ == "__main__":
    sys.exit(main())
