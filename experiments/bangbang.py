"""Bang-bang control (paper section 4.2): the conformal corner Q-learner against the same agent
without the conformal bound, on the double integrator, CartPole-v1 and corner-restricted hopper /
halfcheetah.

    python -m experiments.bangbang --task double_integrator            # CPU, about a minute
    python -m experiments.bangbang --task cartpole                     # CPU, a few minutes
    python -m experiments.bangbang --task all                          # both, then results/bangbang.md
    python -m experiments.bangbang --task hopper --smoke               # CPU-tiny code-path check
    python -m experiments.bangbang --task hopper --dataset hopper-medium --steps 100000 --seeds 4

Agents and decision rules (rows of the result tables):
  dqn-bangbang / greedy        q = 0: argmax_a Q(s, a) (the agent without the conformal bound)
  dqn-bangbang / posthoc-*     the DQN's Q with per-action thresholds calibrated after the fact
                               (isolates the decision rule from the conformal training target)
  csac-bangbang / greedy       the conformal agent's Q, thresholds ignored at decision time
  csac-bangbang / lower        pi_L = argmax_a Q(s, a) - q(a) (Theorem 3; q per action, Mondrian)
  csac-bangbang / hysteresis   keep a_prev unless L(a*) > U(a_prev) (policy_with_memory)
Every agent is trained for several seeds in one compiled program (jax.vmap over cac_jax.train).
Outputs: results/bangbang/<task>_*.csv, *.png and results/bangbang.md (or --out).
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cac_jax import normalization
from cac_jax.agents import bangbang as bb
from cac_jax.bangbang import double_integrator as di
from cac_jax.bangbang import metrics as bm
from cac_jax.data import split_by_episode
from cac_jax.train import TrainConfig, make_train, validate_data
from cac_jax.types import Dataset, OfflineData

# (agent preset, decision rule) pairs evaluated for every task
VARIANTS = (("dqn-bangbang", "greedy"), ("dqn-bangbang", "posthoc-lower"),
            ("dqn-bangbang", "posthoc-hysteresis"), ("csac-bangbang", "greedy"),
            ("csac-bangbang", "lower"), ("csac-bangbang", "hysteresis"))
METRIC_KEYS = ("return", "length", "switches", "switch_rate", "chattering_index", "mean_dwell_time",
               "total_variation", "dimension_switches")


# --- training -----------------------------------------------------------------------------------


def to_device(data: OfflineData) -> OfflineData:
    return jax.tree.map(jnp.asarray, data)


def train_seeds(tools: bb.BangBangTools, train_cfg: TrainConfig, data: OfflineData, seeds: int,
                seed0: int = 0):
    """All seeds in one compiled program. Returns (agent state [S, ...], metrics [S, blocks], seconds)."""
    validate_data(tools.agent, train_cfg, data)
    train = jax.jit(jax.vmap(make_train(tools.agent, train_cfg), in_axes=(0, None)))
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(seed0, seed0 + seeds))
    start = time.perf_counter()
    run_state, metrics = jax.block_until_ready(train(keys, data))
    return run_state.agent, jax.device_get(metrics), time.perf_counter() - start


def decision_params(tools: bb.BangBangTools, state, rule: str) -> bb.PolicyParams:
    """Stacked [S, ...] policy params for a decision rule (greedy: zero thresholds; posthoc: the
    thresholds recomputed from the state's last calibration even when the agent did not use them)."""
    params = jax.vmap(tools.agent.policy_params)(state)
    if rule == "greedy":
        return params._replace(thresholds=jnp.zeros_like(params.thresholds))
    if rule.startswith("posthoc"):
        cfg, membership = tools.parts.cfg, jnp.asarray(tools.parts.membership)
        per_corner = jax.vmap(lambda g, m: bb.corner_thresholds(g, membership, m, cfg.sparse_groups))(
            state.group_thresholds, state.q_marginal)
        return params._replace(thresholds=per_corner)
    return params


def uses_memory(rule: str) -> bool:
    return rule.endswith("hysteresis")


def train_variants(task_cfgs: dict, obs_dim: int, act_dim: int, train_cfg: TrainConfig,
                   data: OfflineData, seeds: int):
    """Train each preset once; return {preset: (tools, state, metrics, seconds)}."""
    out = {}
    for preset, cfg in task_cfgs.items():
        tools = bb.make_tools(cfg, obs_dim, act_dim, preset)
        state, metrics, seconds = train_seeds(tools, train_cfg, data, seeds)
        print(f"  trained {preset}: {seeds} seeds x {train_cfg.steps} updates in {seconds:.1f} s "
              f"(incl. compile); final td_loss {np.mean(metrics['td_loss'][:, -1]):.4g}, "
              f"thresholds {np.round(np.asarray(state.group_thresholds).mean(0), 4)}")
        out[preset] = (tools, state, metrics, seconds)
    return out


# --- double integrator ------------------------------------------------------------------------


def di_controller(tools: bb.BangBangTools, params, rule: str):
    first = lambda obs: tools.agent.policy(params, obs)
    if uses_memory(rule):
        return di.with_memory(first, lambda obs, prev: tools.policy_with_memory(params, obs, prev)), di.memory_carry0()
    return di.memoryless(first), None


def di_rollouts(env, controller_fn, x0s, key):
    """controller_fn() -> (controller, carry0); rollouts from x0s [N, 2] -> Rollout [N, ...]."""
    controller, carry0 = controller_fn()
    return jax.vmap(lambda x0: di.rollout(env, controller, carry0, x0, key))(x0s)


def di_episode_metrics(env, rolls: di.Rollout, x0s, ref_len, near_radius: float):
    """Per-episode metrics dict of [..., N] arrays (vmapped over any leading axes)."""
    dt = env.config.dt
    near = jnp.linalg.norm(rolls.states, axis=-1) < near_radius
    lead = rolls.rewards.shape[:-1]
    flat = lambda x: x.reshape((-1,) + x.shape[len(lead):])
    m = bm.summarize_batch(flat(rolls.actions), flat(rolls.rewards), flat(rolls.valid), 20, flat(near))
    m = {k: v.reshape(lead) for k, v in m.items()}
    length = rolls.length.astype(jnp.float32)
    m["switch_rate"] = m["switches"] / jnp.maximum(length - 1, 1)
    m["success"] = rolls.terminal.astype(jnp.float32)
    m["time_to_target"] = jnp.where(rolls.terminal, length * dt, jnp.nan)
    m["final_error"] = jnp.linalg.norm(rolls.final_x, axis=-1)
    m["excess_time_vs_reference"] = (length - ref_len) * dt
    m["excess_time_vs_optimal"] = length * dt - jax.vmap(di.minimum_time)(x0s)
    return jax.device_get(m)


DI_EXTRA = ("success", "time_to_target", "final_error", "excess_time_vs_reference",
            "excess_time_vs_optimal", "near_target_switch_rate")


def run_double_integrator(args, out_dir: Path):
    env_cfg = di.DoubleIntegratorConfig()
    env = di.make_env(env_cfg)
    data_key, eval_key, split_seed = jax.random.PRNGKey(args.seed), jax.random.PRNGKey(10_000 + args.seed), args.seed
    dataset = di.generate_dataset(data_key, args.di_episodes, env_cfg)
    data = split_by_episode(dataset, calib_ratio=0.2, seed=split_seed)
    print(f"double integrator: {dataset.size} transitions, {int(dataset.episode_ids.max()) + 1} episodes "
          f"(train {data.train.size}, calib {data.calib.size})")
    steps = args.steps or 20_000
    train_cfg = TrainConfig(steps=steps, batch_size=256, calib_every=50, log_every=min(1000, steps))
    base = dict(hidden=(64, 64), lr=1e-3, gamma=0.99, miscoverage=args.alpha)
    presets = {p: dataclasses.replace(bb.PRESETS[p], **base) for p in ("dqn-bangbang", "csac-bangbang")}
    trained = train_variants(presets, 2, 1, train_cfg, to_device(data), args.seeds)

    x0s = jax.vmap(lambda k: env.reset(k)[1])(jax.random.split(eval_key, args.eval_episodes))
    ref = di_rollouts(env, lambda: (di.memoryless(lambda o: di.reference_control(o, env_cfg.dt)), None), x0s, eval_key)
    ref_len = ref.length
    rows, episode_sets, traces = [], {}, {}
    named_starts = jnp.array([[-0.8, 0.0], [0.5, 0.5], [0.9, -0.6]], jnp.float32)

    def record(agent, rule, seed, m):
        row = {"task": "double_integrator", "agent": agent, "rule": rule, "seed": seed}
        for k in METRIC_KEYS + DI_EXTRA:
            row[k] = float(np.nanmean(m[k])) if np.any(np.isfinite(m[k])) else float("nan")
        rows.append(row)

    # references: the sampled-data switching-curve law, the plain law, and the behaviour mixture
    refs = {"reference": lambda o: di.reference_control(o, env_cfg.dt), "plain-switching-law": di.analytic_control}
    for name, fn in refs.items():
        rolls = di_rollouts(env, lambda fn=fn: (di.memoryless(fn), None), x0s, eval_key)
        m = di_episode_metrics(env, rolls, x0s, ref_len, 4 * env_cfg.tol)
        record(name, "-", -1, m)
        episode_sets[(name, "-")] = m
        traces[(name, "-")] = jax.device_get(di_rollouts(env, lambda fn=fn: (di.memoryless(fn), None), named_starts, eval_key))
    for eps in (0.1, 0.3):
        ctrl = di.behaviour_controller(eps, 0.05, env_cfg.dt)
        rolls = jax.vmap(lambda x0, k: di.rollout(env, ctrl, None, x0, k))(
            x0s, jax.random.split(eval_key, len(x0s)))
        m = di_episode_metrics(env, rolls, x0s, ref_len, 4 * env_cfg.tol)
        record(f"behaviour-eps{eps}", "-", -1, m)

    for agent, rule in VARIANTS:
        tools, state, _, _ = trained[agent]
        params = decision_params(tools, state, rule)

        def one_seed(p, starts):
            return di_rollouts(env, lambda: di_controller(tools, p, rule), starts, eval_key)

        rolls = jax.jit(jax.vmap(one_seed, in_axes=(0, None)))(params, x0s)
        m = di_episode_metrics(env, rolls, jnp.broadcast_to(x0s, rolls.final_x.shape), ref_len[None], 4 * env_cfg.tol)
        for s in range(args.seeds):
            record(agent, rule, s, {k: v[s] for k, v in m.items()})
        episode_sets[(agent, rule)] = m
        traces[(agent, rule)] = jax.device_get(jax.tree.map(lambda x: x[0], jax.jit(jax.vmap(one_seed, in_axes=(0, None)))(params, named_starts)))

    thresholds = {p: np.asarray(trained[p][1].group_thresholds) for p in trained}
    write_rows(out_dir / "double_integrator_runs.csv", rows)
    write_training_curves(out_dir / "double_integrator_training.csv", trained)
    plot_di_traces(out_dir / "double_integrator_traces.png", traces, named_starts, env_cfg)
    plot_switch_counts(out_dir / "double_integrator_switches.png", rows, "double integrator")
    return {"task": "double_integrator", "rows": rows, "dataset_size": dataset.size,
            "episodes": int(dataset.episode_ids.max()) + 1, "calib_size": data.calib.size,
            "train_cfg": dataclasses.asdict(train_cfg), "agent_cfg": base,
            "seconds": {p: trained[p][3] for p in trained}, "thresholds": thresholds,
            "eval_episodes": args.eval_episodes}


# --- Gymnasium tasks (CartPole, corner-restricted MuJoCo) ---------------------------------------


def gym_act_fn(tools: bb.BangBangTools, params, rule: str, stats: normalization.ObsStats):
    """act(obs [S, N, O], prev [S, N, d], first) for gym_trace_rollout; params stacked [S, ...]."""
    mean, std = jnp.asarray(stats.mean), jnp.asarray(stats.std)
    memoryless = jax.jit(jax.vmap(lambda p, o: tools.agent.policy(p, (o - mean) / std)))
    memory = jax.jit(jax.vmap(lambda p, o, a: tools.policy_with_memory(p, (o - mean) / std, a)))

    def act(obs, prev, first):
        if first or not uses_memory(rule):
            return np.asarray(memoryless(params, obs))
        return np.asarray(memory(params, obs, prev))

    return act


def trace_metrics(traces, last_n: int = 20):
    s, n, t, d = traces.actions.shape
    m = bm.summarize_batch(traces.actions.reshape(s * n, t, d), traces.rewards.reshape(s * n, t),
                           traces.valid.reshape(s * n, t), last_n)
    m = {k: np.asarray(v).reshape(s, n) for k, v in m.items()}
    m["switch_rate"] = m["switches"] / np.maximum(m["length"] - 1, 1)
    return m


def run_cartpole(args, out_dir: Path):
    from cac_jax.bangbang import cartpole_data as cp
    from cac_jax.bangbang.corners import gym_trace_rollout

    dataset = cp.generate_dataset(args.cartpole_episodes, seed=args.seed)
    data = split_by_episode(dataset, calib_ratio=0.2, seed=args.seed)
    stats = normalization.fit(data.train)
    data = normalization.normalise(data, stats)
    print(f"cartpole: {dataset.size} transitions, {int(dataset.episode_ids.max()) + 1} episodes "
          f"(train {data.train.size}, calib {data.calib.size})")
    steps = args.steps or 20_000
    train_cfg = TrainConfig(steps=steps, batch_size=256, calib_every=50, log_every=min(1000, steps))
    base = dict(hidden=(64, 64), lr=1e-3, gamma=0.99, miscoverage=args.alpha, normalize_states=True)
    presets = {p: dataclasses.replace(bb.PRESETS[p], **base) for p in ("dqn-bangbang", "csac-bangbang")}
    trained = train_variants(presets, 4, 1, train_cfg, to_device(data), args.seeds)

    rows, trace_examples = [], {}

    def record(agent, rule, seed, m):
        row = {"task": "cartpole", "agent": agent, "rule": rule, "seed": seed}
        for k in METRIC_KEYS:
            row[k] = float(np.mean(m[k]))
        rows.append(row)

    heuristic = lambda obs, prev, first: np.vectorize(lambda a: 1.0 if a else -1.0)(
        (obs[..., 2] + 0.5 * obs[..., 3]) > 0)[..., None]
    t0 = time.perf_counter()
    tr = gym_trace_rollout(cp.make_env, heuristic, 1, args.eval_episodes, cp.MAX_STEPS, 1,
                           seed=50_000, to_env_action=cp.to_env_action)
    record("heuristic", "-", -1, {k: v[0] for k, v in trace_metrics(tr).items()})
    trace_examples[("heuristic", "-")] = tr.actions[0, 0, :, 0], tr.valid[0, 0]
    for agent, rule in VARIANTS:
        tools, state, _, _ = trained[agent]
        params = decision_params(tools, state, rule)
        tr = gym_trace_rollout(cp.make_env, gym_act_fn(tools, params, rule, stats), args.seeds,
                               args.eval_episodes, cp.MAX_STEPS, 1, seed=50_000,
                               to_env_action=cp.to_env_action)
        m = trace_metrics(tr)
        for s in range(args.seeds):
            record(agent, rule, s, {k: v[s] for k, v in m.items()})
        trace_examples[(agent, rule)] = tr.actions[0, 0, :, 0], tr.valid[0, 0]
    print(f"  evaluated in {time.perf_counter() - t0:.1f} s")
    thresholds = {p: np.asarray(trained[p][1].group_thresholds) for p in trained}
    write_rows(out_dir / "cartpole_runs.csv", rows)
    write_training_curves(out_dir / "cartpole_training.csv", trained)
    plot_action_traces(out_dir / "cartpole_traces.png", trace_examples, "CartPole-v1", window=120)
    plot_switch_counts(out_dir / "cartpole_switches.png", rows, "CartPole-v1")
    return {"task": "cartpole", "rows": rows, "dataset_size": dataset.size,
            "episodes": int(dataset.episode_ids.max()) + 1, "calib_size": data.calib.size,
            "train_cfg": dataclasses.asdict(train_cfg), "agent_cfg": base,
            "seconds": {p: trained[p][3] for p in trained}, "thresholds": thresholds,
            "eval_episodes": args.eval_episodes}


def run_mujoco_corners(args, out_dir: Path):
    """hopper / halfcheetah with actions restricted to the corners (see cac_jax.bangbang.corners)."""
    from cac_jax.bangbang import corners
    from cac_jax.envs import make_gym_env, normalized_score

    env_name = args.task
    act_dim = {"hopper": 3, "halfcheetah": 6}[env_name]
    if args.smoke:
        dataset = corners.random_corner_dataset(env_name, num_episodes=6, max_steps=100, seed=args.seed)
    else:
        from cac_jax.data import load_dataset
        dataset = load_dataset(args.dataset or f"{env_name}-medium")
    dataset = corners.snap_dataset(dataset)
    data = split_by_episode(dataset, calib_ratio=0.1 if not args.smoke else 0.34, seed=args.seed)
    stats = normalization.fit(data.train)
    data = normalization.normalise(data, stats)
    print(f"{env_name}: {dataset.size} transitions (train {data.train.size}, calib {data.calib.size}); "
          f"corner usage {np.round(corners.corner_fraction(dataset), 3)}")
    steps = args.steps or (200 if args.smoke else 100_000)
    train_cfg = TrainConfig(steps=steps, batch_size=32 if args.smoke else 256, calib_every=50,
                            log_every=min(1000, steps) if steps % 1000 == 0 else 50)
    decoupled = act_dim > 3
    base = dict(hidden=(32, 32) if args.smoke else (256, 256), miscoverage=args.alpha, normalize_states=True,
                q_form="decoupled" if decoupled else "joint",
                threshold_groups="dim_sign" if decoupled else "corner")
    presets = {p: dataclasses.replace(bb.PRESETS[p], **base) for p in ("dqn-bangbang", "csac-bangbang")}
    obs_dim = data.train.obs_dim
    trained = train_variants(presets, obs_dim, act_dim, train_cfg, to_device(data), args.seeds)

    episodes = 2 if args.smoke else args.eval_episodes
    max_steps = 50 if args.smoke else 1000
    rows, trace_examples = [], {}
    make_env = lambda: make_gym_env(env_name, max_episode_steps=max_steps)
    official = {}
    from cac_jax.evaluate import evaluate_seeds
    for agent, rule in VARIANTS:
        tools, state, _, _ = trained[agent]
        params = decision_params(tools, state, rule)
        tr = corners.gym_trace_rollout(make_env, gym_act_fn(tools, params, rule, stats), args.seeds,
                                       episodes, max_steps, act_dim, seed=50_000)
        m = trace_metrics(tr)
        for s in range(args.seeds):
            row = {"task": env_name, "agent": agent, "rule": rule, "seed": s}
            row.update({k: float(np.mean(m[k][s])) for k in METRIC_KEYS})
            row["normalized_score"] = float(np.mean(normalized_score(env_name, m["return"][s])))
            rows.append(row)
        trace_examples[(agent, rule)] = tr.actions[0, 0, :, 0], tr.valid[0, 0]
        if not uses_memory(rule):
            policy = normalization.wrap_policy(tools.agent.policy, stats)
            res = evaluate_seeds(policy, params, env_name, episodes, jax.random.PRNGKey(50_000),
                                 backend=args.backend, max_steps=max_steps)
            official[(agent, rule)] = np.asarray(res.normalized_mean)
            print(f"  cac_jax.evaluate {agent}/{rule}: normalized {np.round(official[(agent, rule)], 2)}")
    write_rows(out_dir / f"{env_name}_runs.csv", rows)
    write_training_curves(out_dir / f"{env_name}_training.csv", trained)
    plot_action_traces(out_dir / f"{env_name}_traces.png", trace_examples, f"{env_name} (dim 0)", window=100)
    plot_switch_counts(out_dir / f"{env_name}_switches.png", rows, env_name)
    return {"task": env_name, "rows": rows, "dataset_size": dataset.size, "calib_size": data.calib.size,
            "episodes": int(np.asarray(dataset.episode_ids).max()) + 1,
            "train_cfg": dataclasses.asdict(train_cfg), "agent_cfg": base,
            "seconds": {p: trained[p][3] for p in trained},
            "thresholds": {p: np.asarray(trained[p][1].group_thresholds) for p in trained},
            "eval_episodes": episodes}


# --- outputs ------------------------------------------------------------------------------------


def write_rows(path: Path, rows):
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def write_training_curves(path: Path, trained):
    rows = []
    for preset, (_, _, metrics, _) in trained.items():
        num_seeds, num_blocks = np.asarray(metrics["step"]).shape
        for s in range(num_seeds):
            for b in range(num_blocks):
                row = {"agent": preset, "seed": s}
                row.update({k: float(np.asarray(v)[s, b]) for k, v in metrics.items()})
                rows.append(row)
    write_rows(path, rows)


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def label(key):
    agent, rule = key
    return agent if rule == "-" else f"{agent} / {rule}"


def _fmt_x(x):
    return "(" + ", ".join(f"{float(v):.2f}" for v in np.asarray(x)) + ")"


def plot_di_traces(path: Path, traces, starts, env_cfg):
    """Two figures: u(t) per policy (rows) and start state (columns); phase portraits per start."""
    plt = _plt()
    keys = list(traces)
    fig, axes = plt.subplots(len(keys), len(starts), figsize=(4.2 * len(starts), 0.9 * len(keys) + 1),
                             sharex="col", squeeze=False)
    for j in range(len(starts)):
        for i, key in enumerate(keys):
            r, ax = traces[key], axes[i, j]
            n = int(r.length[j])
            ax.step(np.arange(n) * env_cfg.dt, np.asarray(r.actions[j, :n, 0]), where="post", lw=0.8)
            ax.set_ylim(-1.4, 1.4); ax.set_yticks([-1, 1])
            if j == 0:
                ax.set_ylabel(label(key), rotation=0, ha="right", fontsize=7)
        axes[0, j].set_title(f"u(t), x0 = {_fmt_x(starts[j])}", fontsize=9)
        axes[-1, j].set_xlabel("t [s]")
    fig.tight_layout(); fig.savefig(path, dpi=110); plt.close(fig)

    fig, axes = plt.subplots(1, len(starts), figsize=(4.5 * len(starts), 4.2), squeeze=False)
    grid = np.linspace(-1.5, 1.5, 200)
    for j in range(len(starts)):
        ax = axes[0, j]
        for key in keys:
            r = traces[key]
            n = int(r.length[j])
            xs = np.concatenate([np.asarray(r.states[j, :n]), np.asarray(r.final_x[j])[None]])
            ax.plot(xs[:, 0], xs[:, 1], lw=1, label=label(key))
        ax.plot(-0.5 * grid * np.abs(grid), grid, "k--", lw=0.8, label="switching curve")
        ax.set_xlim(-1.2, 1.2); ax.set_ylim(-1.5, 1.5)
        ax.set_title(f"x0 = {_fmt_x(starts[j])}", fontsize=9)
        ax.set_xlabel("position"); ax.set_ylabel("velocity")
    axes[0, -1].legend(fontsize=6, loc="upper right")
    fig.tight_layout(); fig.savefig(str(path).replace("_traces", "_phase"), dpi=110); plt.close(fig)


def plot_action_traces(path: Path, examples, title, window=120):
    plt = _plt()
    fig, axes = plt.subplots(len(examples), 1, figsize=(11, 1.1 * len(examples) + 1), sharex=True)
    for ax, (key, (actions, valid)) in zip(np.atleast_1d(axes), examples.items()):
        n = min(int(valid.sum()), window)
        ax.step(np.arange(n), actions[:n], where="post", lw=0.8)
        ax.set_ylim(-1.4, 1.4); ax.set_yticks([-1, 1])
        ax.set_ylabel(label(key), rotation=0, ha="right", fontsize=7)
    np.atleast_1d(axes)[0].set_title(f"{title}: first {window} actions of episode 0, seed 0")
    fig.tight_layout(); fig.savefig(path, dpi=110); plt.close(fig)


def plot_switch_counts(path: Path, rows, title):
    plt = _plt()
    keys = list(dict.fromkeys((r["agent"], r["rule"]) for r in rows))
    means = [np.mean([r["switches"] for r in rows if (r["agent"], r["rule"]) == k]) for k in keys]
    stds = [np.std([r["switches"] for r in rows if (r["agent"], r["rule"]) == k]) for k in keys]
    rets = [np.mean([r["return"] for r in rows if (r["agent"], r["rule"]) == k]) for k in keys]
    fig, axes = plt.subplots(1, 2, figsize=(12, 0.4 * len(keys) + 1.5))
    y = np.arange(len(keys))
    axes[0].barh(y, means, xerr=stds); axes[0].set_yticks(y, [label(k) for k in keys], fontsize=7)
    axes[0].set_xlabel("switches per episode (mean over episodes; bar = seeds' std)")
    axes[1].barh(y, rets); axes[1].set_yticks(y, []); axes[1].set_xlabel("return")
    fig.suptitle(title); fig.tight_layout(); fig.savefig(path, dpi=110); plt.close(fig)


def summarize_rows(rows, keys):
    """[(agent, rule, {metric: (mean, std over seeds, n_seeds)})] in first-seen order."""
    groups = list(dict.fromkeys((r["agent"], r["rule"]) for r in rows))
    out = []
    for g in groups:
        sel = [r for r in rows if (r["agent"], r["rule"]) == g]
        stats = {}
        for k in keys:
            vals = np.array([r.get(k, np.nan) for r in sel], float)
            stats[k] = (np.nanmean(vals) if np.any(np.isfinite(vals)) else np.nan,
                        np.nanstd(vals) if np.any(np.isfinite(vals)) else np.nan, len(sel))
        out.append((g[0], g[1], stats))
    return out


def markdown_table(rows, keys, fmt="{:.3g}"):
    lines = ["| agent | rule | " + " | ".join(keys) + " |", "|---|---|" + "---|" * len(keys)]
    for agent, rule, stats in summarize_rows(rows, keys):
        cells = []
        for k in keys:
            mean, std, n = stats[k]
            cells.append(fmt.format(mean) + (f" ± {fmt.format(std)}" if n > 1 else ""))
        lines.append(f"| {agent} | {rule} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


TASK_KEYS = {
    "double_integrator": ("return", "success", "time_to_target", "excess_time_vs_reference",
                          "final_error", "switches", "chattering_index", "near_target_switch_rate",
                          "mean_dwell_time", "total_variation"),
    "cartpole": ("return", "length", "switches", "switch_rate", "chattering_index", "mean_dwell_time",
                 "total_variation"),
    "hopper": ("return", "normalized_score", "length", "switches", "dimension_switches",
               "chattering_index", "mean_dwell_time", "total_variation"),
}
TASK_KEYS["halfcheetah"] = TASK_KEYS["hopper"]


TASK_ORDER = ("double_integrator", "cartpole", "hopper", "halfcheetah")


def save_summary(out_dir: Path, res: dict, args, wall: float):
    """<task>_summary.json: the rows and run facts that results/bangbang.md is rebuilt from."""
    res = dict(res)
    res["thresholds"] = {p: np.asarray(t).tolist() for p, t in res["thresholds"].items()}
    relevant = {"double_integrator": ("di_episodes",), "cartpole": ("cartpole_episodes",)}.get(
        res["task"], ("dataset", "backend", "smoke"))
    shared = ("task", "seeds", "seed", "steps", "alpha", "eval_episodes")
    res["command"] = "python -m experiments.bangbang " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()
        if k in shared + relevant and v not in (None, False)).replace(" True", "")
    res["wall_s"] = wall
    res["seeds"] = args.seeds
    res["alpha"] = args.alpha
    res["device"] = (f"CPU ({platform.machine()}, {os.cpu_count()} cores visible)"
                     if jax.default_backend() == "cpu" else jax.devices()[0].device_kind)
    res["jax"] = jax.__version__
    (out_dir / f"{res['task']}_summary.json").write_text(json.dumps(res, indent=1, default=float))


def _mean(rows, agent, rule, key):
    vals = [r[key] for r in rows if r["agent"] == agent and r["rule"] == rule]
    return float(np.mean(vals)) if vals else float("nan")


def findings(rows, task):
    """Automatic comparisons (so a rerun keeps the text true): switches and return of each rule
    against the agent without the conformal bound (dqn-bangbang / greedy)."""
    base_sw, base_ret = _mean(rows, "dqn-bangbang", "greedy", "switches"), _mean(rows, "dqn-bangbang", "greedy", "return")
    out = []
    for agent, rule in VARIANTS[1:]:
        sw, ret = _mean(rows, agent, rule, "switches"), _mean(rows, agent, rule, "return")
        extra = ""
        if task == "double_integrator":
            extra = (f", success {_mean(rows, agent, rule, 'success'):.2f} vs "
                     f"{_mean(rows, 'dqn-bangbang', 'greedy', 'success'):.2f}")
        out.append(f"- {agent} / {rule}: {sw:.3g} switches per episode vs {base_sw:.3g} "
                   f"({100 * (sw - base_sw) / max(base_sw, 1e-9):+.0f}%), return {ret:.3g} vs {base_ret:.3g}{extra}.")
    return out


def per_seed(rows, task):
    key = "success" if task == "double_integrator" else "return"
    out = []
    for agent, rule in VARIANTS:
        sel = sorted((r for r in rows if r["agent"] == agent and r["rule"] == rule), key=lambda r: r["seed"])
        if sel:
            out.append(f"- {agent} / {rule}: {key} [" + ", ".join(f"{r[key]:.3g}" for r in sel)
                       + "], switches [" + ", ".join(f"{r['switches']:.3g}" for r in sel) + "]")
    return out


def write_markdown(path: Path, out_dir: Path, smoke: bool = False):
    out_name = out_dir.name
    results = [json.loads((out_dir / f"{t}_summary.json").read_text())
               for t in TASK_ORDER if (out_dir / f"{t}_summary.json").is_file()]
    lines = ["# Bang-bang control (paper section 4.2)", "",
             "Generated by `experiments/bangbang.py` (rerun it to refresh; per-task facts below).", "",
             "Agents: `dqn-bangbang` is the corner Q-learner without the conformal bound (q = 0: "
             "argmax Q); `csac-bangbang` is the same learner with per-action (Mondrian, by data "
             "corner) split-conformal thresholds q(a), calibrated every 50 updates on a held-out "
             "episode split, used in the bootstrap target (a' = argmax Q - q) and in decisions. "
             "Rules: `greedy` = argmax Q; `lower` = pi_L = argmax Q - q(a); `hysteresis` = keep "
             "a_prev unless Q(a*) - q(a*) > Q(a_prev) + q(a_prev); `posthoc-*` = the DQN's Q with "
             "thresholds calibrated the same way but used only at decision time. A marginal q cannot "
             "change argmax decisions, which is why q depends on the action here. Numbers are mean "
             "± std over seeds of per-seed means over the evaluation episodes (every seed sees the "
             "same start states).", ""]
    for res in results:
        task = res["task"]
        cfg = res["train_cfg"]
        lines += [f"## {task}", "",
                  f"Device: **{res['device']}**, jax {res['jax']}. Command: `{res['command']}` "
                  f"({res['wall_s']:.0f} s wall).", "",
                  f"Dataset: {res['dataset_size']} transitions in {res['episodes']} episodes "
                  f"(calibration split {res['calib_size']}); {cfg['steps']} updates, batch "
                  f"{cfg['batch_size']}, alpha {res['alpha']}, agent overrides `{res['agent_cfg']}`; "
                  f"{res['seeds']} vmapped seeds; {res['eval_episodes']} evaluation episodes per seed. "
                  "Training wall time (incl. compile): "
                  + ", ".join(f"{p} {s:.1f} s" for p, s in res["seconds"].items()) + ".", "",
                  markdown_table(res["rows"], TASK_KEYS[task]), ""]
        for p, thr in res["thresholds"].items():
            lines.append(f"- final Mondrian thresholds ({p}, per group, mean over seeds): "
                         f"{np.round(np.asarray(thr, float).mean(0), 4).tolist()}")
        lines += ["", "Against dqn-bangbang / greedy:", ""] + findings(res["rows"], task)
        lines += ["", "Per seed (seed 0, 1, ...): " + ("success" if task == "double_integrator" else "return")
                  + " and switches per episode:", ""] + per_seed(res["rows"], task)
        lines += ["", f"Files: `{out_name}/{task}_runs.csv` (per seed), `{out_name}/{task}_training.csv` "
                      f"(training curves), `{out_name}/{task}_*.png`.", ""]
    path.write_text("\n".join(lines))


def build_parser():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="all", choices=["double_integrator", "cartpole", "hopper", "halfcheetah", "all"])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="dataset / split seed")
    p.add_argument("--steps", type=int, default=None, help="updates per run (task default if omitted)")
    p.add_argument("--alpha", type=float, default=0.1)
    p.add_argument("--eval-episodes", type=int, default=None,
                   help="evaluation episodes per seed (default: 100 double integrator, 20 otherwise)")
    p.add_argument("--di-episodes", type=int, default=400)
    p.add_argument("--cartpole-episodes", type=int, default=200)
    p.add_argument("--dataset", default=None, help="hopper/halfcheetah: project dataset name (default <env>-medium)")
    p.add_argument("--backend", default="auto", help="cac_jax.evaluate backend for hopper/halfcheetah")
    p.add_argument("--smoke", action="store_true", help="hopper/halfcheetah: tiny random-corner dataset, 200 updates")
    p.add_argument("--markdown-only", action="store_true", help="only rebuild the .md from the saved summaries")
    p.add_argument("--out", default="results", help="results root: writes <out>/bangbang/ and <out>/bangbang.md")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    eval_default = args.eval_episodes is None
    out_root = Path(args.out)
    out_dir = out_root / ("bangbang_smoke" if args.smoke else "bangbang")
    out_dir.mkdir(parents=True, exist_ok=True)
    md = out_root / ("bangbang.md" if not args.smoke else "bangbang_smoke.md")
    if args.markdown_only:
        write_markdown(md, out_dir, args.smoke)
        print(f"rebuilt {md} from {out_dir}/*_summary.json")
        return
    tasks = ["double_integrator", "cartpole"] if args.task == "all" else [args.task]
    for task in tasks:
        start = time.perf_counter()
        if eval_default:
            args.eval_episodes = 100 if task == "double_integrator" else 20
        if task == "double_integrator":
            res = run_double_integrator(args, out_dir)
        elif task == "cartpole":
            res = run_cartpole(args, out_dir)
        else:
            res = run_mujoco_corners(args, out_dir)
        save_summary(out_dir, res, argparse.Namespace(**{**vars(args), "task": task}), time.perf_counter() - start)
        for agent, rule, stats in summarize_rows(res["rows"], TASK_KEYS[task]):
            print(f"  {agent:20s} {rule:20s} " + "  ".join(f"{k}={stats[k][0]:.3g}" for k in TASK_KEYS[task][:6]))
    write_markdown(md, out_dir, args.smoke)
    print(f"wrote {md} and {out_dir}/")


if __name__ == "__main__":
    main()
