"""Behavior-policy training: online SAC whose snapshots become the random / medium / expert policies.

`train_behavior` (MJX, the vmapped env on an accelerator) and `train_behavior_gym` (Gymnasium's C
MuJoCo, for machines without a GPU) run the library's own `cac_jax.agents.sac` updates (preset
"sac-online"), `num_envs` environments stepping together, with a replay buffer that keeps every
transition ever collected (it *is* the medium-replay dataset, see `replay_until`) and actor
snapshots every `snapshot_every` env steps, each evaluated. `choose_levels` then picks expert = the
final policy, medium = the snapshot whose evaluated return is nearest one third of expert's,
random = the untrained initial policy. Snapshots are written as they are made, so a killed run
loses nothing it evaluated, and `load_snapshot_run` reads a run back from them. Each snapshot also
checkpoints the whole training state (`cac_jax.generation.checkpoint`), and `resume=True`
continues a stopped run from its latest checkpoint, bit for bit as if it had never stopped.
"""
from __future__ import annotations

import dataclasses
import os
import time
from typing import NamedTuple, Optional

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from cac_jax.agents import sac
from cac_jax.generation.blobs import params_blob
from cac_jax.generation.rollout import MAX_EPISODE_STEPS
from cac_jax.io import atomic_write_bytes, atomic_write_text
from cac_jax.types import Transition


@dataclasses.dataclass(frozen=True)
class BehaviorConfig:
    """env: hopper / halfcheetah / walker2d. num_envs: parallel MJX envs. env_steps: transitions
    collected in total (all envs). start_steps: initial transitions with uniform random actions.
    updates_per_step: SAC updates per vector step (num_envs transitions). snapshot_every: env steps
    between actor snapshots (each evaluated on `eval_episodes` episodes)."""

    env: str = "hopper"
    num_envs: int = 16
    env_steps: int = 1_000_000
    start_steps: int = 10_000
    updates_per_step: int = 16
    batch_size: int = 256
    snapshot_every: int = 20_000
    eval_episodes: int = 10
    # Snapshot evaluation, and so the stop rule, with tanh(mean) actions; False: sampled actions, as
    # the policies act in the datasets (the expert level is asked of the stochastic return).
    eval_deterministic: bool = True
    seed: int = 0
    hidden: tuple = (256, 256)
    max_seconds: Optional[float] = None  # stop early (at a snapshot) once training took this long
    stop_at_return: Optional[float] = None  # stop at the first snapshot whose evaluated return reaches this

    def validate(self):
        for name in ("num_envs", "env_steps", "updates_per_step", "batch_size", "snapshot_every"):
            if getattr(self, name) <= 0:
                raise ValueError(f"behavior config field {name!r} must be positive")
        if self.snapshot_every % self.num_envs or self.start_steps % self.num_envs:
            raise ValueError("behavior config: 'snapshot_every' and 'start_steps' must be multiples of 'num_envs'")
        if self.env_steps % self.snapshot_every:
            raise ValueError("behavior config: 'env_steps' must be a multiple of 'snapshot_every'")
        if self.start_steps % self.snapshot_every:
            raise ValueError("behavior config: 'start_steps' must be a multiple of 'snapshot_every'")
        return self


class Buffer(NamedTuple):
    """Every transition collected, as [T, E, ...] (vector step t, env e)."""

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    next_observations: jax.Array
    terminals: jax.Array
    timeouts: jax.Array
    qpos: jax.Array
    qvel: jax.Array


class Collector(NamedTuple):
    env_state: object  # batched brax State
    episode_step: jax.Array  # [E] int32


def _select_reset(done, reset_state, state):
    def pick(r, s):
        return jnp.where(done.reshape(done.shape + (1,) * (s.ndim - 1)), r, s)
    return jax.tree.map(pick, reset_state, state)


def make_env_stepper(env, num_envs: int):
    """step(collector, actions [E, A], key) -> (collector, record dict of [E, ...]): one vector step
    with 1000-step time limits and auto-reset; the record holds the pre-reset next observation."""
    v_step, v_reset = jax.vmap(env.step), jax.vmap(env.reset)

    def reset(key):
        return Collector(v_reset(jax.random.split(key, num_envs)), jnp.zeros((num_envs,), jnp.int32))

    def step(collector: Collector, actions, key):
        before = collector.env_state
        after = v_step(before, actions)
        ep_step = collector.episode_step + 1
        terminal = after.done > 0.5
        timeout = jnp.logical_and(ep_step >= MAX_EPISODE_STEPS, ~terminal)
        record = dict(observations=before.obs, actions=actions, rewards=after.reward,
                      next_observations=after.obs, terminals=terminal, timeouts=timeout,
                      qpos=before.pipeline_state.qpos, qvel=before.pipeline_state.qvel)
        done = jnp.logical_or(terminal, timeout)
        fresh = reset(key)
        env_state = _select_reset(done, fresh.env_state, after)
        return Collector(env_state, jnp.where(done, 0, ep_step)), record

    return reset, step


def _buffer_like(env, steps: int, num_envs: int) -> Buffer:
    nq, nv = env.sys.nq, env.sys.nv
    o, a = env.observation_size, env.action_size
    z = lambda *shape, dtype=jnp.float32: jnp.zeros((steps, num_envs) + shape, dtype)
    return Buffer(z(o), z(a), z(), z(o), z(dtype=bool), z(dtype=bool), z(nq), z(nv))


def _sample_from_buffer(buffer: Buffer, filled, key, batch_size: int) -> Transition:
    t_key, e_key = jax.random.split(key)
    t = jax.random.randint(t_key, (batch_size,), 0, filled)
    e = jax.random.randint(e_key, (batch_size,), 0, buffer.rewards.shape[1])
    return Transition(buffer.observations[t, e], buffer.actions[t, e], buffer.rewards[t, e],
                      buffer.next_observations[t, e], buffer.terminals[t, e].astype(jnp.float32))


class BehaviorRun(NamedTuple):
    snapshots: list  # [(env_steps, actor params, eval return mean)]
    buffer: Buffer  # every transition, [T, E, ...] numpy
    config: BehaviorConfig
    seconds: float


def train_behavior(cfg: BehaviorConfig, out_dir: Optional[str] = None, progress: bool = True,
                   resume: bool = False) -> BehaviorRun:
    """Online SAC in the MJX env; see the module docstring. Returns snapshots and the full buffer.
    With `out_dir`, every snapshot also checkpoints the carried state (agent, env states, the
    buffer rows since the last checkpoint); resume=True continues from the latest checkpoint, bit
    for bit on the same device and versions (the keys depend on the vector step only)."""
    from tqdm.auto import tqdm

    from cac_jax.envs import make_env
    from cac_jax.evaluate import evaluate
    from cac_jax.generation import checkpoint

    cfg.validate()
    env = make_env(cfg.env)
    agent_cfg = dataclasses.replace(sac.PRESETS["sac-online"], hidden=cfg.hidden)
    agent = sac.make(agent_cfg, env.observation_size, env.action_size)
    E = cfg.num_envs
    total_t = cfg.env_steps // E
    chunk_t = cfg.snapshot_every // E
    reset, env_step = make_env_stepper(env, E)

    key = jax.random.PRNGKey(cfg.seed)
    init_key, reset_key, run_key = jax.random.split(key, 3)
    agent_state = agent.init(init_key)
    collector = reset(reset_key)
    buffer = _buffer_like(env, total_t, E)

    def iteration(carry, t, learn: bool):
        agent_state, collector, buffer = carry
        it_key = jax.random.fold_in(run_key, t)
        act_key, env_key, upd_key = jax.random.split(it_key, 3)
        if learn:
            actions = agent.policy(agent_state.actor.params, collector.env_state.obs, act_key)
        else:
            actions = jax.random.uniform(act_key, (E, env.action_size), minval=-1.0, maxval=1.0)
        collector, record = env_step(collector, actions, env_key)
        buffer = Buffer(*(b.at[t].set(record[name]) for name, b in zip(Buffer._fields, buffer)))
        if learn:
            def one_update(state, k):
                batch_key, step_key = jax.random.split(k)
                batch = _sample_from_buffer(buffer, t + 1, batch_key, cfg.batch_size)
                return agent.update(state, batch, step_key)
            agent_state, metrics = jax.lax.scan(one_update, agent_state,
                                                jax.random.split(upd_key, cfg.updates_per_step))
            metrics = jax.tree.map(jnp.mean, metrics)
        else:
            metrics = {}
        return (agent_state, collector, buffer), (record["rewards"], metrics)

    def make_chunk(learn):
        def chunk(carry, t0):
            return jax.lax.scan(lambda c, t: iteration(c, t, learn), carry, t0 + jnp.arange(chunk_t))
        return jax.jit(chunk)

    chunks = {False: make_chunk(False), True: make_chunk(True)}
    c_begin, seconds_before = 0, 0.0
    if resume:
        meta, arrays, rows = _load_checkpoint(cfg, out_dir, total_t, "mjx")
        agent_state = checkpoint.restore_tree(agent_state, arrays, "agent")
        collector = checkpoint.restore_tree(collector, arrays, "collector")
        buffer = Buffer(*(b.at[:meta["buffer_rows"]].set(jnp.asarray(rows[name]))
                          for name, b in zip(Buffer._fields, buffer)))
        c_begin, seconds_before = meta["buffer_rows"] // chunk_t, meta["seconds"]
        snapshots = _snapshots_until(out_dir, meta["env_steps"])
    else:
        snapshots = [(0, jax.device_get(agent_state.actor.params), None)]
        if out_dir is not None:
            checkpoint.clear(out_dir)
        save_snapshot(out_dir, 0, snapshots[0][1], None)  # the random level, and curve.csv's run start
    carry = (agent_state, collector, buffer)
    eval_key = jax.random.PRNGKey(cfg.seed + 1)
    start = time.time() - seconds_before
    bar = _progress_bar(tqdm, cfg, f"SAC {cfg.env}", c_begin * cfg.snapshot_every, progress)
    done = resume and len(snapshots) > 1 and _stop_rule(cfg, seconds_before, snapshots[-1][0], snapshots[-1][2])
    for c in range(c_begin, 0 if done else total_t // chunk_t):
        learn = c * cfg.snapshot_every >= cfg.start_steps
        carry, (rewards, metrics) = chunks[learn](carry, jnp.int32(c * chunk_t))
        steps_done = (c + 1) * cfg.snapshot_every
        params = carry[0].actor.params
        result = evaluate(agent.policy, params, cfg.env, cfg.eval_episodes, eval_key, backend="mjx",
                          deterministic=cfg.eval_deterministic)
        snapshots.append((steps_done, jax.device_get(params), float(result.mean_return)))
        seconds = time.time() - start
        save_snapshot(out_dir, steps_done, snapshots[-1][1], float(result.mean_return), seconds)
        if out_dir is not None:
            rows = {name: np.asarray(jax.device_get(getattr(carry[2], name)[c * chunk_t:(c + 1) * chunk_t]))
                    for name in Buffer._fields}
            checkpoint.save(out_dir, steps_done, {"agent": carry[0], "collector": carry[1]}, {}, rows,
                            c * chunk_t, dataclasses.asdict(cfg), seconds)
        bar.update(cfg.snapshot_every)
        _report(bar, progress, cfg, steps_done, result.mean_return, metrics, seconds)
        if _stop_rule(cfg, seconds, steps_done, float(result.mean_return)):
            break
    bar.close()
    filled = len(snapshots) - 1  # chunks actually run (before and after a resume)
    buffer = jax.device_get(jax.tree.map(lambda x: x[:filled * chunk_t], carry[2]))
    snapshots[0] = (0, jax.device_get(snapshots[0][1]), None)
    return BehaviorRun(snapshots, Buffer(*(np.asarray(x) for x in buffer)), cfg, time.time() - start)


def choose_levels(run: BehaviorRun):
    """(random, medium, expert) snapshot indices: expert = last, medium = nearest expert/3 by the
    evaluated return (excluding the untrained one), random = the untrained policy."""
    returns = np.array([r if r is not None else np.nan for _, _, r in run.snapshots])
    expert = len(run.snapshots) - 1
    target = returns[expert] / 3.0
    candidates = np.arange(1, expert)
    medium = int(candidates[np.nanargmin(np.abs(returns[candidates] - target))])
    return 0, medium, expert


def replay_until(buffer: Buffer, env_steps: int, num_envs: int) -> dict:
    """The medium-replay transitions: every vector step before `env_steps`, env stream by env
    stream (so episodes are contiguous); each stream's cut-off tail is marked as a timeout."""
    t = env_steps // num_envs
    out = {}
    for name in Buffer._fields:
        x = np.asarray(getattr(buffer, name))[:t]  # [t, E, ...]
        out[name] = np.swapaxes(x, 0, 1).reshape((-1,) + x.shape[2:])
    tail = np.zeros((num_envs, t), bool)
    tail[:, -1] = True
    out["timeouts"] = np.logical_or(out["timeouts"], tail.reshape(-1) & ~out["terminals"])
    return out


# --- snapshots and the stop rule -----------------------------------------------------------------


def load_snapshot_run(cfg: BehaviorConfig, out_dir: str) -> BehaviorRun:
    """The BehaviorRun that `cfg` would have produced, read back from a (possibly longer, or killed)
    run's snapshot directory: snapshots in order until cfg's stop rule (stop_at_return, max_seconds
    on the recorded wall seconds, env_steps) fires, exactly where the training loop would have
    stopped. Valid because a seeded run's prefix does not depend on where it stops. No buffer."""
    rows = _curve_rows(out_dir)[1]  # the latest run in an appended curve
    snapshots, seconds = [], 0.0
    for r in rows:
        steps, ret = int(r[0]), (float(r[1]) if r[1] else None)
        if steps > cfg.env_steps:
            break
        seconds = float(r[2]) if len(r) > 2 else float("nan")
        with open(os.path.join(out_dir, f"snapshot_{steps:08d}.msgpack"), "rb") as f:
            params = flax.serialization.msgpack_restore(f.read())
        snapshots.append((steps, params, ret))
        if steps and _stop_rule(cfg, seconds, steps, ret):
            break
    if len(snapshots) < 3:
        raise ValueError(f"{out_dir}: {len(snapshots)} snapshot(s) before the stop rule; need at least 3")
    return BehaviorRun(snapshots, None, cfg, seconds)


def _stop_rule(cfg: BehaviorConfig, seconds: float, steps_done: int, eval_return: float) -> bool:
    if cfg.max_seconds is not None and seconds > cfg.max_seconds:
        print(f"stopping at {steps_done} env steps: max_seconds {cfg.max_seconds} reached")
        return True
    if cfg.stop_at_return is not None and eval_return >= cfg.stop_at_return:
        print(f"stopping at {steps_done} env steps: evaluated return {eval_return:.0f} >= {cfg.stop_at_return}")
        return True
    return False


def save_snapshot(out_dir: Optional[str], steps: int, params, eval_return, seconds: float = 0.0) -> None:
    """Persist a snapshot as soon as it exists, so a killed run loses nothing it evaluated.
    curve.csv rows: env steps, evaluated return, wall seconds since training started."""
    if out_dir is None:
        return
    os.makedirs(out_dir, exist_ok=True)
    atomic_write_bytes(os.path.join(out_dir, f"snapshot_{steps:08d}.msgpack"), params_blob(params))
    curve = os.path.join(out_dir, "curve.csv")
    try:
        with open(curve, "rb") as f:
            old = f.read()
    except FileNotFoundError:
        old = b""
    # the return at full precision: a resumed run reads its snapshots back from this file. The file
    # is rewritten whole (atomically), so a full disk or a kill never leaves a torn last row
    row = f"{steps},{'' if eval_return is None else repr(float(eval_return))},{seconds:.1f}\n"
    atomic_write_bytes(curve, old + row.encode())


# --- behavior training on the CPU (Gymnasium, C MuJoCo) ------------------------------------------


def partial_jit_donate(fn):
    """jit with the first argument (the replay buffer) donated: inserts happen in place."""
    return jax.jit(fn, donate_argnums=0)


def train_behavior_gym(cfg: BehaviorConfig, out_dir: Optional[str] = None, progress: bool = True,
                       resume: bool = False) -> BehaviorRun:
    """The same online SAC recipe with Gymnasium's C MuJoCo envs (for machines without a GPU).

    `num_envs` Gymnasium envs step side by side with actions from one jitted policy call; the
    replay buffer lives on the JAX device and takes each vector step with a jitted in-place insert;
    `updates_per_step` SAC updates per vector step run as one jitted scan. Snapshots are evaluated
    in Gymnasium (deterministic policy) and written to `out_dir` as they are made, each with a
    checkpoint of the whole training state (`cac_jax.generation.checkpoint`); resume=True
    continues from the latest checkpoint in `out_dir`, bit for bit as if never stopped.
    """
    from tqdm.auto import tqdm

    from cac_jax.envs import make_env
    from cac_jax.evaluate import evaluate
    from cac_jax.generation import checkpoint

    cfg.validate()
    E = cfg.num_envs
    envs = [make_env(cfg.env, backend="gym") for _ in range(E)]
    obs_dim = envs[0].observation_space.shape[0]
    act_dim = envs[0].action_space.shape[0]
    nq, nv = envs[0].unwrapped.model.nq, envs[0].unwrapped.model.nv
    agent_cfg = dataclasses.replace(sac.PRESETS["sac-online"], hidden=cfg.hidden)
    agent = sac.make(agent_cfg, obs_dim, act_dim)
    total_t = cfg.env_steps // E

    key = jax.random.PRNGKey(cfg.seed)
    init_key, run_key = jax.random.split(key)
    agent_state = agent.init(init_key)
    host_buffer = Buffer(*(np.zeros((total_t, E) + shape, dtype) for shape, dtype in
                           [((obs_dim,), np.float32), ((act_dim,), np.float32), ((), np.float32),
                            ((obs_dim,), np.float32), ((), bool), ((), bool), ((nq,), np.float32),
                            ((nv,), np.float32)]))

    act = jax.jit(agent.policy)

    @partial_jit_donate
    def insert(buffer, t, record):
        return Buffer(*(b.at[t].set(r) for b, r in zip(buffer, record)))

    @jax.jit
    def learn(agent_state, buffer, filled, key):
        def one(state, k):
            batch_key, step_key = jax.random.split(k)
            return agent.update(state, _sample_from_buffer(buffer, filled, batch_key, cfg.batch_size), step_key)
        state, metrics = jax.lax.scan(one, agent_state, jax.random.split(key, cfg.updates_per_step))
        return state, jax.tree.map(jnp.mean, metrics)

    obs = np.stack([e.reset(seed=cfg.seed * 100_003 + i)[0] for i, e in enumerate(envs)]).astype(np.float32)
    ep_step = np.zeros(E, np.int64)
    rng = np.random.default_rng(cfg.seed)
    t_begin, seconds_before = 0, 0.0
    if resume:
        meta, arrays, rows = _load_checkpoint(cfg, out_dir, total_t, "gym")
        agent_state = checkpoint.restore_tree(agent_state, arrays, "agent")
        t_begin, seconds_before = meta["buffer_rows"], meta["seconds"]
        for name in Buffer._fields:
            getattr(host_buffer, name)[:t_begin] = rows[name]
        obs, ep_step = arrays["host/obs"], arrays["host/ep_step"]
        rng.bit_generator.state = meta["host"]["rng"]
        for i, e in enumerate(envs):
            checkpoint.set_gym_env_state(e, arrays[f"host/env{i}"], meta["host"]["envs"][i])
        snapshots = _snapshots_until(out_dir, meta["env_steps"])
    else:
        snapshots = [(0, jax.device_get(agent_state.actor.params), None)]
        if out_dir is not None:
            checkpoint.clear(out_dir)
        save_snapshot(out_dir, 0, snapshots[0][1], None)
    buffer = Buffer(*(jnp.asarray(x) for x in host_buffer))
    del host_buffer
    eval_key = jax.random.PRNGKey(cfg.seed + 1)
    start = time.time() - seconds_before
    bar = _progress_bar(tqdm, cfg, f"SAC {cfg.env} (gym)", t_begin * E, progress)
    metrics = {}
    last_ckpt_t = t_begin
    done = resume and len(snapshots) > 1 and _stop_rule(cfg, seconds_before, snapshots[-1][0], snapshots[-1][2])
    for t in range(t_begin, 0 if done else total_t):
        step_key, learn_key = jax.random.split(jax.random.fold_in(run_key, t))
        if t * E < cfg.start_steps:
            actions = rng.uniform(-1.0, 1.0, size=(E, act_dim)).astype(np.float32)
        else:
            actions = np.asarray(act(agent_state.actor.params, jnp.asarray(obs), step_key))
        qpos = np.stack([e.unwrapped.data.qpos.copy() for e in envs]).astype(np.float32)
        qvel = np.stack([e.unwrapped.data.qvel.copy() for e in envs]).astype(np.float32)
        next_obs = np.empty_like(obs)
        rewards = np.empty(E, np.float32)
        terminals = np.zeros(E, bool)
        timeouts = np.zeros(E, bool)
        for i, e in enumerate(envs):
            o2, r, term, trunc, _ = e.step(actions[i])
            ep_step[i] += 1
            next_obs[i], rewards[i], terminals[i] = o2, r, term
            timeouts[i] = (ep_step[i] >= MAX_EPISODE_STEPS or trunc) and not term
        record = (obs, actions, rewards, next_obs, terminals, timeouts, qpos, qvel)
        buffer = insert(buffer, jnp.int32(t), tuple(jnp.asarray(x) for x in record))
        for i, e in enumerate(envs):
            if terminals[i] or timeouts[i]:
                next_obs[i] = e.reset()[0]
                ep_step[i] = 0
        obs = next_obs
        if (t + 1) * E > cfg.start_steps:
            agent_state, metrics = learn(agent_state, buffer, jnp.int32(t + 1), learn_key)
        bar.update(E)
        steps_done = (t + 1) * E
        if steps_done % cfg.snapshot_every == 0:
            params = jax.device_get(agent_state.actor.params)
            result = evaluate(agent.policy, params, cfg.env, cfg.eval_episodes, eval_key, backend="gym",
                              deterministic=cfg.eval_deterministic)
            snapshots.append((steps_done, params, float(result.mean_return)))
            seconds = time.time() - start
            save_snapshot(out_dir, steps_done, params, float(result.mean_return), seconds)
            if out_dir is not None:
                # Everything the next vector step reads: the agent, the buffer rows since the last
                # checkpoint, the observations, episode counters, the numpy RNG and the env states.
                env_states = [checkpoint.gym_env_state(e) for e in envs]
                host_arrays = {"obs": obs, "ep_step": ep_step, **{f"env{i}": s for i, (s, _) in enumerate(env_states)}}
                rows = {name: np.asarray(jax.device_get(getattr(buffer, name)[last_ckpt_t:t + 1]))
                        for name in Buffer._fields}
                checkpoint.save(out_dir, steps_done, {"agent": agent_state},
                                {"rng": rng.bit_generator.state, "envs": [r for _, r in env_states],
                                 "host_arrays": host_arrays}, rows, last_ckpt_t, dataclasses.asdict(cfg), seconds)
                last_ckpt_t = t + 1
            _report(bar, progress, cfg, steps_done, result.mean_return, metrics, seconds)
            if _stop_rule(cfg, seconds, steps_done, float(result.mean_return)):
                break
    bar.close()
    for e in envs:
        e.close()
    filled = (len(snapshots) - 1) * (cfg.snapshot_every // E)
    host = jax.device_get(jax.tree.map(lambda x: x[:filled], buffer))
    return BehaviorRun(snapshots, Buffer(*(np.asarray(x) for x in host)), cfg, time.time() - start)


# --- resuming --------------------------------------------------------------------------------------


def _load_checkpoint(cfg: BehaviorConfig, out_dir: Optional[str], total_t: int, backend: str):
    """The latest checkpoint of `out_dir`, checked to continue `cfg`'s run on `backend`."""
    from cac_jax.generation import checkpoint
    if out_dir is None:
        raise ValueError("resume needs the run's snapshot directory (out_dir)")
    meta, arrays, rows = checkpoint.load(out_dir)
    written_by = "gym" if "host/obs" in arrays else "mjx"
    if written_by != backend:
        raise ValueError(f"{checkpoint.state_dir(out_dir)}: the checkpoint was written by the {written_by} "
                         f"behavior trainer; resume it with --backend {written_by}")
    checkpoint.check_config(meta["config"], dataclasses.asdict(cfg), out_dir,
                            defaults=dataclasses.asdict(BehaviorConfig(env=cfg.env)))
    if meta["buffer_rows"] > total_t:
        raise ValueError(f"{checkpoint.state_dir(out_dir)}: the checkpoint is at {meta['env_steps']} env steps, "
                         f"beyond env_steps={cfg.env_steps}; pass a larger --env-steps to continue it")
    _truncate_curve(out_dir, meta["env_steps"])
    print(f"resuming {cfg.env} from {meta['env_steps']} env steps ({meta['seconds']:.0f} s trained)", flush=True)
    return meta, arrays, rows


def _curve_rows(out_dir: str):
    """(rows of earlier runs, rows of the latest run) of curve.csv, each row a list of strings."""
    path = os.path.join(out_dir, "curve.csv")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no snapshot curve (train with --train-behavior first)")
    with open(path) as f:
        rows = [line.strip().split(",") for line in f if line.strip()]
    starts = [i for i, r in enumerate(rows) if int(r[0]) == 0]
    cut = starts[-1] if starts else 0
    return rows[:cut], rows[cut:]


def _truncate_curve(out_dir: str, env_steps: int) -> None:
    """Drop the rows a stopped run wrote after its last checkpoint (the resumed run writes them again)."""
    earlier, rows = _curve_rows(out_dir)
    keep = earlier + [r for r in rows if int(r[0]) <= env_steps]
    atomic_write_text(os.path.join(out_dir, "curve.csv"), "".join(",".join(r) + "\n" for r in keep))


def _snapshots_until(out_dir: str, env_steps: int) -> list:
    """The latest run's snapshots [(env steps, actor params, eval return)] up to `env_steps`."""
    out = []
    for r in _curve_rows(out_dir)[1]:
        steps = int(r[0])
        if steps > env_steps:
            break
        with open(os.path.join(out_dir, f"snapshot_{steps:08d}.msgpack"), "rb") as f:
            out.append((steps, flax.serialization.msgpack_restore(f.read()), float(r[1]) if r[1] else None))
    return out


def _progress_bar(tqdm, cfg: BehaviorConfig, desc: str, initial: int, progress: bool):
    import sys
    # Under nohup (no terminal) a bar redrawn ten times a second would fill the log: once a minute.
    return tqdm(total=cfg.env_steps, initial=initial, unit="env-step", unit_scale=True, desc=desc,
                disable=not progress, mininterval=0.1 if sys.stderr.isatty() else 60.0)


def _report(bar, progress: bool, cfg: BehaviorConfig, steps_done: int, eval_return, metrics, seconds: float):
    from cac_jax.envs import normalized_score
    q = f"{float(np.mean(metrics['q_mean'])):.0f}" if metrics else "-"
    bar.set_postfix(ret=f"{eval_return:.0f}", q=q)
    if progress:
        print(f"snapshot {steps_done} env steps: eval return {eval_return:.1f} (normalized "
              f"{normalized_score(cfg.env, float(eval_return)):.1f}), q {q}, {seconds:.0f} s", flush=True)
