"""Speed benchmark: updates/s per algorithm and seed count, compile time, MJX evaluation and env
throughput, and what compiling the whole run into one `lax.scan` buys over a Python loop.

    python -m experiments.bench                  # full (GPU): seeds 1,8,32,128, 1M-row dataset
    python -m experiments.bench --quick          # small and fast (CPU, smoke runs)
    python -m experiments.bench --out results/bench.json --md results/bench.md
    python -m experiments.bench --render a.json,b.json --out all.json --md all.md   # merge split runs

What is measured (every timing: warm-up call excluded, `jax.block_until_ready`, median of
`--repeats` calls):
* train: `make_train(agent, TrainConfig(steps=--steps))` vmapped over R seeds (R in --seeds) and
  sharded over the local devices with `cac_jax.sharding.make_sweep` (one device when R < devices),
  on a synthetic hopper-sized dataset (obs 11, act 3, --rows rows, the last 10% the calibration
  split) passed as an argument. updates/s total = R * steps / time; per seed = steps / time. The
  time includes everything the real run does per update: batch sampling, the update, calibration
  every 50 updates, the metric reductions.
  With --max-call-s, slow algorithms get fewer steps per call (predicted from the 1-seed rate),
  a single timed call when the warm-up took longer, and seed counts predicted to need more than
  4x that per call are skipped (CQL's 30 critic evaluations per state on a CPU).
* compile: `lower()` and `compile()` of the whole training program at the default 100k steps
  (1 seed). A scan's body compiles once, so this barely depends on the step count.
* python loop: the same agent as one jitted (sample batch + update) step called from Python per
  update, calibration every 50 updates as a second jitted call: the per-step dispatch a
  scan-less trainer pays. Reported with the ratio scan / loop at 1 seed.
* eval: `cac_jax.evaluate.evaluate(..., backend="mjx")` on hopper for 10 and 1,000 episodes of
  --eval-max-steps steps: the first call (compile + run) and the median warm call.
* env steps/s: `make_env("hopper")` stepped with random actions under vmap over --gen-envs envs in
  a `lax.scan` of --gen-steps steps, with auto-reset: the dataset generator's inner loop.

Results are written (after every measurement, so a run cut short keeps what it measured) to --out
as JSON, optionally to --md as a Markdown table, and printed with PASS/MISS against the GPU targets.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from cac_jax import sharding
from cac_jax.agents import available, make_agent
from cac_jax.agents.common import sample_batch
from cac_jax.train import TrainConfig, make_train
from cac_jax.types import Dataset, OfflineData, no_calibration

OBS_DIM, ACT_DIM = 11, 3  # hopper
CALIB_FRACTION = 0.1
FULL_STEPS = 100_000  # the default run length (TrainConfig.steps), for the compile measurement

# GPU targets. Each: (label, how to read the value from results, comparison, threshold).
TARGETS = [
    ("csac updates/s, 1 seed", ("train", "csac", 1, "updates_per_s_total"), ">=", 8_000),
    ("csac updates/s, 32 seeds total", ("train", "csac", 32, "updates_per_s_total"), ">=", 60_000),
    ("cql updates/s, 1 seed", ("train", "cql", 1, "updates_per_s_total"), ">=", 3_000),
    ("compile of the 100k-step program (s)", ("compile", "*", "total_s"), "<", 60),
    ("1,000-episode MJX hopper eval (s, warm)", ("eval", "1000", "warm_s"), "<", 30),
]

# Algorithms first in this order (those with targets), then the rest of the registry.
PRIORITY = ("csac", "cql-tuned", "cql-untuned", "sac")


# --- helpers ---------------------------------------------------------------------------------


class Clock:
    """Elapsed time since the start, for progress lines and the --budget-s cut-off."""

    def __init__(self, budget_s=None):
        self.start = time.perf_counter()
        self.budget_s = budget_s

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def over_budget(self) -> bool:
        return self.budget_s is not None and self.elapsed() > self.budget_s

    def log(self, message: str):
        print(f"[{self.elapsed():7.1f}s] {message}", flush=True)


def timed(fn, repeats: int):
    """Median wall time of `repeats` calls of fn() (each blocked until ready). -> (median, times)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return float(np.median(times)), times


def synthetic_data(num_rows: int, key) -> OfflineData:
    """A hopper-sized dataset made on the device: obs 11, act 3, episodes of 1000 rows, ~1%
    terminals; the last 10% of the episodes is the calibration split."""
    obs_key, act_key, rew_key, noise_key, term_key = jax.random.split(key, 5)
    obs = jax.random.normal(obs_key, (num_rows, OBS_DIM))
    rows = Dataset(
        observations=obs,
        actions=jax.random.uniform(act_key, (num_rows, ACT_DIM), minval=-1.0, maxval=1.0),
        rewards=jax.random.normal(rew_key, (num_rows,)),
        next_observations=obs + 0.1 * jax.random.normal(noise_key, (num_rows, OBS_DIM)),
        terminals=(jax.random.uniform(term_key, (num_rows,)) < 0.01).astype(jnp.float32),
        timeouts=jnp.zeros((num_rows,), bool),
        episode_ids=jnp.arange(num_rows, dtype=jnp.int32) // 1000)
    num_train = num_rows - int(round(CALIB_FRACTION * num_rows))
    train = jax.tree.map(lambda x: x[:num_train], rows)
    calib = jax.tree.map(lambda x: x[num_train:], rows)
    return jax.block_until_ready(OfflineData(train, calib))


def train_config(steps: int, unroll: int = 1) -> TrainConfig:
    """Table 4's batch 256 and calibration every 50 updates; metric blocks of 1000 updates as in
    the default run (or one block for short runs); `unroll` updates per compiled loop iteration."""
    log_every = 1000 if steps % 1000 == 0 else steps
    return TrainConfig(steps=steps, batch_size=256, calib_every=50, log_every=log_every, unroll=unroll).validate()


def sweep_devices(num_runs: int):
    """All local devices when the runs fill them, else one (padding 1 run to 8 GPUs is waste)."""
    devices = jax.local_devices()
    return devices if num_runs >= len(devices) else devices[:1]


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip() + f" ({os.cpu_count()} cores visible)"
    except OSError:
        pass
    return platform.processor() or "unknown"


def device_info() -> dict:
    device = jax.devices()[0]
    import jaxlib

    return {"platform": device.platform, "device_kind": device.device_kind,
            "num_devices": jax.device_count(), "num_local_devices": jax.local_device_count(),
            "jax": jax.__version__, "jaxlib": jaxlib.__version__, "python": platform.python_version(),
            "host_cpu": _cpu_model(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "compilation_cache_dir": jax.config.jax_compilation_cache_dir}


# --- measurements ----------------------------------------------------------------------------


def fit_steps(requested: int, updates_per_s: float | None, num_runs: int, max_call_s: float | None) -> int:
    """The step count for one timed call: `requested`, cut so that a call predicted from a
    measured 1-seed rate (`num_runs * steps / updates_per_s`, linear in the runs: an
    over-estimate on a GPU) stays under `max_call_s`. A multiple of 50 (1000 above 1000), >= 50."""
    if max_call_s is None or not updates_per_s:
        return requested
    steps = min(requested, int(updates_per_s * max_call_s / num_runs))
    steps = steps // 1000 * 1000 if steps > 1000 else steps // 50 * 50
    return max(50, steps)


def bench_train(agent, data, num_runs: int, steps: int, repeats: int, max_call_s=None, unroll: int = 1) -> dict:
    """updates/s of the scanned, vmapped, sharded training program. When the warm-up call took
    longer than `max_call_s`, a single timed call is made (slow algorithms on a CPU)."""
    sweep = sharding.make_sweep(make_train(agent, train_config(steps, unroll)), num_runs, sweep_devices(num_runs))
    placed = sweep.place(sharding.seed_keys(range(num_runs)), data)
    start = time.perf_counter()
    compiled = sweep.lower(*placed).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(compiled(*placed))  # warm-up
    warmup_s = time.perf_counter() - start
    if max_call_s is not None and warmup_s > max_call_s:
        repeats = 1
    median, times = timed(lambda: compiled(*placed), repeats)
    return {"steps": steps, "num_runs": num_runs, "num_devices": sweep.num_devices,
            "num_padded": sweep.num_padded, "median_s": median, "times_s": times, "warmup_s": warmup_s,
            "compile_s": compile_s, "updates_per_s_total": num_runs * steps / median,
            "updates_per_s_per_seed": steps / median}


def bench_compile(agent, data, unroll: int = 1) -> dict:
    """lower + compile of the whole default-length (100k updates) training program, one seed."""
    sweep = sharding.make_sweep(make_train(agent, train_config(FULL_STEPS, unroll)), 1, jax.local_devices()[:1])
    placed = sweep.place(sharding.seed_keys([0]), data)
    start = time.perf_counter()
    lowered = sweep.lower(*placed)
    lower_s = time.perf_counter() - start
    lowered.compile()
    total_s = time.perf_counter() - start
    return {"steps": FULL_STEPS, "lower_s": lower_s, "compile_s": total_s - lower_s, "total_s": total_s}


def bench_python_loop(agent, data, steps: int, repeats: int, max_call_s=None, batch_size=256,
                      calib_every=50) -> dict:
    """updates/s with one jitted update step dispatched from Python per update (the baseline
    that the single scan removes). Same batch sampling, update and calibration schedule; the
    step count is cut to fit `max_call_s` from the rate of a first 50-step call."""

    @jax.jit
    def step(state, key, train_split):
        key, batch_key, update_key = jax.random.split(key, 3)
        batch = sample_batch(train_split, batch_key, batch_size)
        state, metrics = agent.update(state, batch, update_key)
        return state, key, metrics

    calibrate = None if agent.calibrate is no_calibration else jax.jit(agent.calibrate)
    key = jax.random.PRNGKey(0)
    init_state = jax.jit(agent.init)(key)
    calib_key = jax.random.PRNGKey(1)

    def run(num_steps):
        state, step_key = init_state, key
        for i in range(num_steps):
            state, step_key, _ = step(state, step_key, data.train)
            if calibrate is not None and (i + 1) % calib_every == 0:
                state, _ = calibrate(state, data.calib, calib_key)
        return state

    start = time.perf_counter()
    jax.block_until_ready(run(calib_every))  # compile both programs, warm up
    warmup_s = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(run(calib_every))  # a first rate, to fit the call into max_call_s
    steps = fit_steps(steps, calib_every / (time.perf_counter() - start), 1, max_call_s)
    median, times = timed(lambda: run(steps), repeats)
    return {"steps": steps, "median_s": median, "times_s": times, "warmup_s": warmup_s,
            "updates_per_s": steps / median}


def bench_eval(num_episodes: int, max_steps: int, repeats: int) -> dict:
    """MJX hopper evaluation of an (untrained) Conformal SAC policy: timing does not depend on
    the policy's quality because every episode runs `max_steps` steps under vmap."""
    from cac_jax.evaluate import evaluate  # ImportError -> skipped by the caller

    agent = make_agent("csac", OBS_DIM, ACT_DIM)
    params = agent.policy_params(jax.jit(agent.init)(jax.random.PRNGKey(0)))
    key = jax.random.PRNGKey(1)
    call = lambda: evaluate(agent.policy, params, "hopper", num_episodes, key, backend="mjx",
                            max_steps=max_steps).returns
    start = time.perf_counter()
    call()
    first_s = time.perf_counter() - start
    median, times = timed(call, repeats)
    return {"num_episodes": num_episodes, "max_steps": max_steps, "first_call_s": first_s,
            "warm_s": median, "times_s": times, "env_steps_per_s": num_episodes * max_steps / median}


def bench_env_steps(num_envs: int, num_steps: int, repeats: int) -> dict:
    """Vmapped MJX hopper steps/s with random actions and auto-reset (the generator's loop)."""
    from cac_jax.envs import make_env  # ImportError -> skipped by the caller

    env = make_env("hopper")
    reset, step = jax.vmap(env.reset), jax.vmap(env.step)

    @jax.jit
    def rollout(key):
        reset_key, action_key = jax.random.split(key)
        first = reset(jax.random.split(reset_key, num_envs))

        def body(state, step_key):
            action = jax.random.uniform(step_key, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            state = step(state, action)
            done = state.done > 0
            # Auto-reset as a select (no cond under vmap): finished envs restart from their first state.
            state = jax.tree.map(lambda f, s: jnp.where(done.reshape(done.shape + (1,) * (s.ndim - 1)), f, s),
                                 first, state)
            return state, state.reward

        _, rewards = jax.lax.scan(body, first, jax.random.split(action_key, num_steps))
        return jnp.sum(rewards)

    key = jax.random.PRNGKey(0)
    start = time.perf_counter()
    compiled = rollout.lower(key).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(key))
    median, times = timed(lambda: compiled(key), repeats)
    return {"num_envs": num_envs, "num_steps": num_steps, "compile_s": compile_s, "median_s": median,
            "times_s": times, "env_steps_per_s": num_envs * num_steps / median}


# --- report ----------------------------------------------------------------------------------


def _lookup(results, path):
    section, *rest = path
    node = results.get(section, {})
    if section == "train":
        algo, runs, field = rest
        names = [n for n in node if n == algo or n.startswith(algo + "-")]  # "cql" -> cql-tuned first
        names.sort(key=lambda n: (n != algo, n != algo + "-tuned", n))
        for name in names:
            value = node[name].get(str(runs), {}).get(field)
            if value is not None:
                return name, value
        return None, None
    if section == "compile":
        _, field = rest
        worst = [(v[field], n) for n, v in node.items() if isinstance(v, dict) and field in v]
        if not worst:
            return None, None
        value, name = max(worst)
        return f"slowest: {name}", value
    key, field = rest
    entry = node.get(key)
    if not isinstance(entry, dict) or entry.get("max_steps") != 1000:  # the target is for full episodes
        return None, None
    return None, entry.get(field)


def check_targets(results) -> list:
    rows = []
    for label, path, op, threshold in TARGETS:
        name, value = _lookup(results, path)
        if value is None:
            status = "n/a"
        else:
            ok = value >= threshold if op == ">=" else value < threshold
            status = "PASS" if ok else "MISS"
        rows.append({"target": label, "threshold": f"{op} {threshold:,}", "value": value, "status": status,
                     "which": name})
    return rows


def _fmt(value, digits=0):
    if value is None:
        return "-"
    return f"{value:,.{digits}f}"


def tables(results) -> str:
    """Markdown tables of everything measured."""
    seeds = results["settings"]["seeds"]
    lines = []
    info = results["device"]
    lines.append(f"# cac_jax benchmark: {info['platform'].upper()} ({info['device_kind']}), {results['date'][:10]}")
    lines.append("")
    lines.append(f"Device: **{info['device_kind']}** ({info['platform']}, {info['num_devices']} device(s)); "
                 f"jax {info['jax']}; {results['date']}; mode: {results['settings']['mode']}; "
                 f"dataset {results['settings']['rows']:,} rows (10% calibration); "
                 f"up to {results['settings']['steps']:,} updates per timed call (fewer for slow algorithms under "
                 f"--max-call-s; see the JSON); median of {results['settings']['repeats']} "
                 f"(1 for calls over --max-call-s).")
    if info["platform"] == "cpu":
        lines.append("")
        lines.append("CPU run: indicative only (shared cores); the targets are GPU targets.")
    lines.append("")
    header = ["algorithm"] + [f"{r} seed{'s' if r > 1 else ''} (total / per seed)" for r in seeds] + [
        "compile 100k (s)", "python loop (upd/s)", "scan / loop"]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "---|" * len(header))
    for name, per_runs in results.get("train", {}).items():
        cells = [name]
        for r in seeds:
            m = per_runs.get(str(r), {})
            if "error" in m:
                cells.append("error")
            elif "skipped" in m:
                cells.append("skipped")
            else:
                cells.append(f"{_fmt(m.get('updates_per_s_total'))} / {_fmt(m.get('updates_per_s_per_seed'))}")
        comp = results.get("compile", {}).get(name, {})
        loop = results.get("python_loop", {}).get(name, {})
        cells += [_fmt(comp.get("total_s"), 1), _fmt(loop.get("updates_per_s")), _fmt(loop.get("scan_over_loop"), 1)]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("| measurement | first call (s) | warm (s) | env steps/s |")
    lines.append("|---|---|---|---|")
    for key, m in results.get("eval", {}).items():
        if isinstance(m, dict) and "warm_s" in m:
            lines.append(f"| MJX hopper eval, {m['num_episodes']:,} episodes x {m['max_steps']} steps | "
                         f"{_fmt(m['first_call_s'], 1)} | {_fmt(m['warm_s'], 2)} | {_fmt(m['env_steps_per_s'])} |")
        elif isinstance(m, dict):
            lines.append(f"| MJX hopper eval, {key} episodes | {m.get('skipped') or m.get('error')} | | |")
    env = results.get("env_steps")
    if isinstance(env, dict) and "env_steps_per_s" in env:
        lines.append(f"| MJX hopper env steps ({env['num_envs']:,} envs x {env['num_steps']} steps, random "
                     f"actions, auto-reset) | {_fmt(env['compile_s'], 1)} (compile) | {_fmt(env['median_s'], 2)} | "
                     f"{_fmt(env['env_steps_per_s'])} |")
    elif isinstance(env, dict):
        lines.append(f"| MJX hopper env steps | {env.get('skipped') or env.get('error')} | | |")
    lines.append("")
    lines.append("| GPU target | threshold | measured | status |")
    lines.append("|---|---|---|---|")
    for row in results.get("targets", []):
        which = f" ({row['which']})" if row["which"] else ""
        lines.append(f"| {row['target']}{which} | {row['threshold']} | {_fmt(row['value'], 1)} | {row['status']} |")
    for note in results.get("notes", []):
        lines.append(f"\nNote: {note}")
    return "\n".join(lines) + "\n"


def merge_results(paths) -> dict:
    """One result dict from several bench JSONs (runs split to fit a time limit): per-algorithm
    sections are united (a later file wins for the same entry), seeds and notes are united, and
    the targets are recomputed. Files from different device kinds get a note saying so."""
    runs = []
    for path in paths:
        with open(path) as f:
            runs.append(json.load(f))
    merged = json.loads(json.dumps(runs[0]))
    merged["merged_from"] = list(paths)
    for other in runs[1:]:
        for section in ("train", "compile", "python_loop", "eval"):
            for name, value in other.get(section, {}).items():
                if section == "train":
                    merged[section].setdefault(name, {}).update(value)
                else:
                    merged[section][name] = value
        if other.get("env_steps"):
            merged["env_steps"] = other["env_steps"]
        merged["settings"]["seeds"] = sorted(set(merged["settings"]["seeds"]) | set(other["settings"]["seeds"]))
        merged["notes"] += [n for n in other.get("notes", []) if n not in merged["notes"]]
        if other["device"]["device_kind"] != merged["device"]["device_kind"]:
            merged["notes"].append(f"merged runs from different devices: {merged['device']['device_kind']} and "
                                   f"{other['device']['device_kind']}")
    merged["targets"] = check_targets(merged)
    return merged


# --- driver ----------------------------------------------------------------------------------


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="small settings for a fast (CPU) run: seeds 1,8, 100 steps, 3 repeats, --max-call-s 15, "
                        "10 eval episodes of 200 steps")
    p.add_argument("--algos", default=None, help="comma-separated registry names (default: all available)")
    p.add_argument("--seeds", default=None, help="comma-separated vmapped seed counts (default 1,8,32,128)")
    p.add_argument("--steps", type=int, default=None, help="updates per timed training call (default 5000; quick 100)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls per measurement, median reported (default 5; quick 3)")
    p.add_argument("--rows", type=int, default=None, help="synthetic dataset rows (default 1M on GPU, 100k on CPU)")
    p.add_argument("--loop-steps", type=int, default=None, help="updates per timed Python-loop call (default 2000; quick 100)")
    p.add_argument("--eval-episodes", default=None, help="comma-separated episode counts (default 10,1000; quick 10)")
    p.add_argument("--eval-max-steps", type=int, default=None, help="steps per eval episode (default 1000; quick 200)")
    p.add_argument("--eval-repeats", type=int, default=2, help="warm eval calls, median reported")
    p.add_argument("--gen-envs", type=int, default=None, help="vmapped envs for env steps/s (default 4096 GPU, 64 CPU)")
    p.add_argument("--gen-steps", type=int, default=None, help="steps per env-throughput call (default 100; quick 20)")
    p.add_argument("--skip", default="", help="comma-separated parts to skip: train,compile,loop,eval,envs")
    p.add_argument("--max-call-s", type=float, default=None,
                   help="cut the steps of a timed call predicted to take longer (from the 1-seed rate), and time "
                        "calls whose warm-up exceeded it once (default none; quick 15)")
    p.add_argument("--budget-s", type=float, default=None,
                   help="stop starting new measurements after this many seconds (the rest is marked skipped)")
    p.add_argument("--unroll", type=int, default=1, help="updates per compiled loop iteration (TrainConfig.unroll)")
    p.add_argument("--out", default=None, help="JSON output path (default results/bench.json)")
    p.add_argument("--md", default=None, help="also write the Markdown tables here")
    p.add_argument("--render", default=None, metavar="JSON[,JSON...]",
                   help="measure nothing: merge earlier bench JSONs (split runs on one device kind), print the "
                        "tables, write them to --md and the merged JSON to --out when given")
    args = p.parse_args(argv)
    if args.render:
        return args
    args.out = args.out or "results/bench.json"
    on_cpu = jax.default_backend() == "cpu"
    quick = args.quick

    def default(value, full, quick_value):
        return value if value is not None else (quick_value if quick else full)

    args.seeds = [int(s) for s in default(args.seeds, "1,8,32,128", "1,8").split(",")]
    args.steps = default(args.steps, 5000, 100)
    args.max_call_s = default(args.max_call_s, None, 15.0)
    args.repeats = default(args.repeats, 5, 3)
    args.rows = default(args.rows, 100_000 if on_cpu else 1_000_000, 100_000 if on_cpu else 1_000_000)
    args.loop_steps = default(args.loop_steps, 2000, 100)
    args.eval_episodes = [int(s) for s in default(args.eval_episodes, "10,1000", "10").split(",")]
    args.eval_max_steps = default(args.eval_max_steps, 1000, 200)
    args.gen_envs = default(args.gen_envs, 64 if on_cpu else 4096, 64 if on_cpu else 4096)
    args.gen_steps = default(args.gen_steps, 100, 20)
    args.skip = {s for s in args.skip.split(",") if s}
    unknown = args.skip - {"train", "compile", "loop", "eval", "envs"}
    if unknown:
        p.error(f"unknown --skip part(s) {sorted(unknown)}")
    if args.steps % 50 or (args.steps > 1000 and args.steps % 1000):
        p.error("--steps must be a multiple of 50 (and of 1000 above 1000)")
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.render:
        merged = merge_results(args.render.split(","))
        text = tables(merged)
        print(text)
        for path, content in ((args.md, text), (args.out, json.dumps(merged, indent=1))):
            if path:
                os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
                with open(path, "w") as f:
                    f.write(content)
        return merged
    clock = Clock(args.budget_s)
    names = available() if args.algos is None else args.algos.split(",")
    names = sorted(names, key=lambda n: (PRIORITY.index(n) if n in PRIORITY else len(PRIORITY), n))
    results = {
        "device": device_info(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "settings": {"mode": "quick" if args.quick else "full", "algos": names, "seeds": args.seeds,
                     "steps": args.steps, "repeats": args.repeats, "rows": args.rows,
                     "calib_fraction": CALIB_FRACTION, "batch_size": 256, "calib_every": 50,
                     "loop_steps": args.loop_steps, "eval_episodes": args.eval_episodes,
                     "eval_max_steps": args.eval_max_steps, "gen_envs": args.gen_envs,
                     "gen_steps": args.gen_steps, "max_call_s": args.max_call_s, "unroll": args.unroll,
                     "argv": sys.argv[1:]},
        "train": {}, "compile": {}, "python_loop": {}, "eval": {}, "env_steps": None, "notes": []}
    if results["device"]["platform"] == "cpu":
        results["notes"].append("CPU: numbers are indicative (2 shared cores); targets are for an H100-class GPU.")
    if results["device"]["compilation_cache_dir"]:
        results["notes"].append("a persistent compilation cache is set: compile times may be cache hits.")
    clock.log(f"{results['device']['device_kind']} x{results['device']['num_devices']}, jax {jax.__version__}; "
              f"algorithms {names}; seeds {args.seeds}; {args.steps} steps x {args.repeats} repeats; "
              f"{args.rows:,} rows")

    def save():
        results["targets"] = check_targets(results)
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)
        if args.md:
            os.makedirs(os.path.dirname(os.path.abspath(args.md)), exist_ok=True)
            with open(args.md, "w") as f:
                f.write(tables(results))

    def attempt(label, fn):
        """Run one measurement; errors and the time budget turn into a recorded reason."""
        if clock.over_budget():
            clock.log(f"{label}: skipped (time budget)")
            return {"skipped": "time budget"}
        try:
            return fn()
        except Exception as error:  # record and continue: one failing algorithm must not end the bench
            clock.log(f"{label}: ERROR {type(error).__name__}: {error}")
            return {"error": f"{type(error).__name__}: {error}"}

    data = synthetic_data(args.rows, jax.random.PRNGKey(0))
    clock.log(f"dataset: train {data.train.size:,} rows, calibration {data.calib.size:,} rows")

    def run_algorithm(name):
        try:
            agent = make_agent(name, OBS_DIM, ACT_DIM)
        except Exception as error:
            clock.log(f"{name}: cannot build ({type(error).__name__}: {error})")
            results["train"][name] = {"error": f"{type(error).__name__}: {error}"}
            return
        per_runs = results["train"].setdefault(name, {})
        if "train" not in args.skip:
            rate1 = None  # the 1-seed rate, to fit the larger runs into --max-call-s
            for num_runs in args.seeds:
                steps = fit_steps(args.steps, rate1, num_runs, args.max_call_s)
                predicted_s = num_runs * steps / rate1 if rate1 else 0.0
                if args.max_call_s is not None and predicted_s > 4 * args.max_call_s:
                    per_runs[str(num_runs)] = {"skipped": f"predicted {predicted_s:.0f}s per call at {steps} steps "
                                                          f"(over 4 x --max-call-s)"}
                    clock.log(f"{name} x{num_runs}: skipped (predicted {predicted_s:.0f}s per call)")
                    save()
                    continue
                m = attempt(f"{name} x{num_runs}",
                            lambda: bench_train(agent, data, num_runs, steps, args.repeats, args.max_call_s,
                                                args.unroll))
                if num_runs == 1 and "updates_per_s_total" in m:
                    rate1 = m["updates_per_s_total"]
                per_runs[str(num_runs)] = m
                if "updates_per_s_total" in m:
                    clock.log(f"{name} x{num_runs}: {m['updates_per_s_total']:,.0f} updates/s total, "
                              f"{m['updates_per_s_per_seed']:,.0f} per seed ({m['steps']} steps, "
                              f"compile {m['compile_s']:.1f}s)")
                save()
        if "compile" not in args.skip:
            m = attempt(f"{name} compile", lambda: bench_compile(agent, data, args.unroll))
            results["compile"][name] = m
            if "total_s" in m:
                clock.log(f"{name}: compile of the {FULL_STEPS:,}-step program {m['total_s']:.1f}s "
                          f"(lower {m['lower_s']:.1f}s)")
            save()
        if "loop" not in args.skip:
            m = attempt(f"{name} loop", lambda: bench_python_loop(agent, data, args.loop_steps, args.repeats,
                                                                 args.max_call_s))
            scan = per_runs.get("1", {}).get("updates_per_s_total")
            if "updates_per_s" in m and scan:
                m["scan_over_loop"] = scan / m["updates_per_s"]
            results["python_loop"][name] = m
            if "updates_per_s" in m:
                ratio = f", scan is {m['scan_over_loop']:.1f}x faster" if "scan_over_loop" in m else ""
                clock.log(f"{name}: python loop {m['updates_per_s']:,.0f} updates/s{ratio}")
            save()

    def run_eval():
        for episodes in args.eval_episodes:
            m = attempt(f"eval x{episodes}", lambda: bench_eval(episodes, args.eval_max_steps, args.eval_repeats))
            results["eval"][str(episodes)] = m
            if "warm_s" in m:
                clock.log(f"eval {episodes} episodes x {args.eval_max_steps} steps: first {m['first_call_s']:.1f}s, "
                          f"warm {m['warm_s']:.2f}s ({m['env_steps_per_s']:,.0f} env steps/s)")
            save()
        if args.eval_max_steps != 1000:
            results["notes"].append(f"eval episodes ran {args.eval_max_steps} steps, not 1000: the eval target "
                                    "(1,000 episodes x 1000 steps) is not measured by this run.")

    def run_env_steps():
        m = attempt("env steps", lambda: bench_env_steps(args.gen_envs, args.gen_steps, args.repeats))
        results["env_steps"] = m
        if "env_steps_per_s" in m:
            clock.log(f"env steps: {m['env_steps_per_s']:,.0f}/s ({args.gen_envs} envs, compile {m['compile_s']:.1f}s)")
        save()

    # The algorithms with targets first, then evaluation and env throughput, then the rest, so a
    # --budget-s cut-off drops the least important measurements.
    first = [n for n in names if n in PRIORITY[:2]]
    for name in first:
        run_algorithm(name)
    if "eval" not in args.skip:
        run_eval()
    if "envs" not in args.skip:
        run_env_steps()
    for name in names:
        if name not in first:
            run_algorithm(name)

    results["total_s"] = clock.elapsed()
    save()
    print()
    print(tables(results))
    clock.log(f"wrote {args.out}" + (f" and {args.md}" if args.md else ""))
    return results


if __name__ == "__main__":
    main()
