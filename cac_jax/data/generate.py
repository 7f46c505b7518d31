"""D4RL-style datasets made by the project itself (DESIGN.md, "How the originals were made").

Two stages, both compiled programs on the accelerator:

1. `train_behavior`: online SAC (the library's own `cac_jax.agents.sac` updates, preset
   "sac-online") in the vmapped MJX env, `num_envs` environments stepping together, a replay buffer
   that keeps every transition ever collected (it *is* the medium-replay dataset), and actor
   snapshots every `snapshot_every` env steps, each evaluated. `expert` = the final policy,
   `medium` = the snapshot whose evaluated return is nearest one third of expert's, `random` =
   the untrained initial policy.
2. `rollout`: 1000-step episodes of a committed policy with actions *sampled* from the stochastic
   policy, independent streams, written as D4RL-layout hdf5 (`infos/qpos`, `infos/qvel`,
   `metadata/`) into the cache, with a content hash on the dataset's card. The Gymnasium rollout
   (`rollout_gym`, the backend of every committed card) gives the same bytes on every machine and
   for any number of processes (see `cac_jax.data.rollout`); `rollout_mjx` (GPU) is deterministic
   for a seed on one machine only and gives other bytes.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path
from typing import NamedTuple, Optional

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from cac_jax.agents import sac
from cac_jax.types import Transition

MAX_EPISODE_STEPS = 1000
POLICIES_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                            "datasets", "policies")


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


def train_behavior(cfg: BehaviorConfig, out_dir: Optional[str] = None, progress: bool = True) -> BehaviorRun:
    """Online SAC in the MJX env; see the module docstring. Returns snapshots and the full buffer."""
    from tqdm.auto import tqdm

    from cac_jax.envs import make_env
    from cac_jax.evaluate import evaluate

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
    snapshots = [(0, agent_state.actor.params, None)]
    carry = (agent_state, collector, buffer)
    eval_key = jax.random.PRNGKey(cfg.seed + 1)
    start = time.time()
    bar = tqdm(total=cfg.env_steps, unit="env-step", unit_scale=True, desc=f"SAC {cfg.env}", disable=not progress)
    for c in range(total_t // chunk_t):
        learn = c * cfg.snapshot_every >= cfg.start_steps
        carry, (rewards, metrics) = chunks[learn](carry, jnp.int32(c * chunk_t))
        steps_done = (c + 1) * cfg.snapshot_every
        params = carry[0].actor.params
        result = evaluate(agent.policy, params, cfg.env, cfg.eval_episodes, eval_key, backend="mjx")
        snapshots.append((steps_done, jax.device_get(params), float(result.mean_return)))
        save_snapshot(out_dir, steps_done, snapshots[-1][1], float(result.mean_return), time.time() - start)
        bar.update(cfg.snapshot_every)
        bar.set_postfix(ret=f"{result.mean_return:.0f}",
                        q=f"{float(np.mean(metrics['q_mean'])):.0f}" if metrics else "-")
        if _should_stop(cfg, start, steps_done, float(result.mean_return)):
            break
    bar.close()
    filled = len(snapshots) - 1  # chunks actually run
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


# --- committed behavior policies -----------------------------------------------------------------


def policy_path(env: str, level: str) -> str:
    return os.path.join(POLICIES_DIR, f"{env}-{level}.msgpack")


def _params_blob(params) -> bytes:
    return flax.serialization.msgpack_serialize(jax.tree.map(np.asarray, params))


def params_sha256(params) -> str:
    """The sha256 a committed policy file of these parameters has."""
    return hashlib.sha256(_params_blob(params)).hexdigest()


def save_policy(path: str, params, info: dict) -> str:
    """Write actor params (msgpack) and a JSON side-car; returns the params' sha256."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    blob = _params_blob(params)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(blob)
    os.replace(tmp, path)
    digest = hashlib.sha256(blob).hexdigest()
    with open(path.replace(".msgpack", ".json"), "w") as f:
        json.dump({**info, "sha256": digest}, f, indent=2)
    return digest


def load_policy(env: str, level: str):
    """(actor params, sha256, info) of a committed behavior policy."""
    path = policy_path(env, level)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no behavior policy {path}; train the {env} behavior policies first with "
                                f"`make behavior ENV_NAME={env}` (MJX on a GPU, Gymnasium on a CPU)")
    with open(path, "rb") as f:
        blob = f.read()
    with open(path.replace(".msgpack", ".json")) as f:
        info = json.load(f)
    return flax.serialization.msgpack_restore(blob), hashlib.sha256(blob).hexdigest(), info


def behavior_policy_fn(env_name: str, hidden=(256, 256)):
    """The policy function matching committed actor params (a SAC tanh-Gaussian actor)."""
    from cac_jax.data.validate import ENV_DIMS
    obs_dim, act_dim = ENV_DIMS[env_name]
    nets = sac.make_networks(dataclasses.replace(sac.PRESETS["sac-online"], hidden=hidden), obs_dim, act_dim)
    return lambda params, obs, key=None: sac.policy(nets, params, obs, key)


# --- rollouts ----------------------------------------------------------------------------------


def rollout_mjx(env_name: str, policy, params, num_transitions: int, num_envs: int, seed: int) -> dict:
    """`num_envs` streams of num_transitions / num_envs steps each, actions sampled from the policy
    (key=seed), auto-reset at termination or 1000 steps; returns D4RL arrays, stream by stream."""
    from cac_jax.envs import make_env

    if num_transitions % num_envs:
        raise ValueError("num_transitions must be a multiple of num_envs")
    env = make_env(env_name)
    steps = num_transitions // num_envs
    reset, env_step = make_env_stepper(env, num_envs)
    key = jax.random.PRNGKey(seed)
    reset_key, run_key = jax.random.split(key)

    @jax.jit
    def run(params, collector):
        def body(c, t):
            act_key, env_key = jax.random.split(jax.random.fold_in(run_key, t))
            actions = policy(params, c.env_state.obs, act_key)
            return env_step(c, actions, env_key)
        return jax.lax.scan(body, collector, jnp.arange(steps))[1]

    record = jax.device_get(run(params, reset(reset_key)))
    out = {name: np.swapaxes(np.asarray(x), 0, 1).reshape((-1,) + np.shape(x)[2:]) for name, x in record.items()}
    tail = np.zeros((num_envs, steps), bool)
    tail[:, -1] = True
    out["timeouts"] = np.logical_or(out["timeouts"], tail.reshape(-1) & ~out["terminals"])
    return out


def actor_spec(params, hidden=(256, 256)) -> dict:
    """What the JAX-free rollout workers (`cac_jax.data.rollout`) need to evaluate a committed
    actor: its numpy parameters and the log-std clip range of the SAC preset it was trained with."""
    cfg = dataclasses.replace(sac.PRESETS["sac-online"], hidden=tuple(hidden))
    return {"params": jax.tree.map(np.asarray, params), "log_std_min": float(cfg.log_std_min),
            "log_std_max": float(cfg.log_std_max)}


def rollout_gym(env_name: str, params, num_transitions: int, num_streams: int, seed: int,
                workers: Optional[int] = None, hidden=(256, 256), show_progress: bool = True) -> dict:
    """The same recipe in Gymnasium (C MuJoCo on the CPU), giving the same bytes on every machine
    and for any number of worker processes: `num_streams` independent streams (stream i is rows
    [i * T, (i + 1) * T), T = num_transitions / num_streams), each seeded on its own, the actor in
    exact numpy float64 (see `cac_jax.data.rollout` for why and how), one process per group of
    streams (`workers`, default os.cpu_count())."""
    from cac_jax.data import rollout
    return rollout.rollout(env_name, actor_spec(params, hidden), num_transitions, num_streams, seed,
                           workers=workers, show_progress=show_progress)


def stream_ends(num_transitions: int, num_streams: int, offset: int = 0) -> np.ndarray:
    """Row index of the last row of each stream of a rollout laid out stream after stream."""
    steps = num_transitions // num_streams
    return offset + steps * np.arange(1, num_streams + 1) - 1


def episode_table(arrays: dict, ends_of_streams=None) -> dict:
    """Every episode of a dataset in row order: {"start", "length", "return" (float64), "kind"},
    kind 0 = ended by a terminal, 1 = by the 1000-step time limit, 2 = a fragment: the episode
    still running when its stream was cut (it ends at a row of `ends_of_streams`, or at the last
    row of the data, without a terminal and before 1000 steps; the file marks it a timeout)."""
    term = np.asarray(arrays["terminals"]) != 0
    tout = np.asarray(arrays["timeouts"]) != 0
    n = term.shape[0]
    ends = term | tout
    ends[-1] = True
    last = np.flatnonzero(ends)
    start = np.concatenate([[0], last[:-1] + 1])
    length = last - start + 1
    rewards = np.asarray(arrays["rewards"], np.float64)
    ret = np.array([rewards[s:e + 1].sum() for s, e in zip(start, last)]) if n else np.zeros(0)
    cut = np.zeros(n, bool)
    cut[-1] = True
    if ends_of_streams is not None:
        cut[np.asarray(ends_of_streams, np.int64)] = True
    kind = np.where(term[last], 0, np.where(length >= MAX_EPISODE_STEPS, 1, np.where(cut[last] | ~tout[last], 2, 1)))
    return {"start": start, "length": length, "return": ret, "kind": kind}


def episode_returns(arrays: dict) -> np.ndarray:
    """Returns of every episode, fragments included, as the loader splits them."""
    return episode_table(arrays)["return"]


def card_statistics(env: str, arrays: dict, ends_of_streams=None) -> dict:
    """The card's numbers. Return statistics and the terminal / timeout counts are over complete
    episodes only; the fragments (each stream's cut-off last episode) are reported apart, because
    their returns are short by construction and their timeouts are not the env's time limit."""
    from cac_jax.envs import normalized_score

    t = episode_table(arrays, ends_of_streams)
    complete = t["kind"] != 2
    r = t["return"][complete]
    n = int(complete.sum())
    std = float(r.std(ddof=1)) if n > 1 else 0.0
    frag = t["return"][~complete]
    stats = {"transitions": int(np.shape(arrays["rewards"])[0]), "episodes": int(t["kind"].size),
             "complete_episodes": n}
    if n:
        stats.update({"return_mean": float(r.mean()), "return_std": std, "return_se": std / np.sqrt(n),
                      "return_min": float(r.min()), "return_max": float(r.max()),
                      "normalized_mean": float(normalized_score(env, r.mean())),
                      "episode_length_mean": float(t["length"][complete].mean())})
    stats.update({"terminals": int(np.sum(t["kind"] == 0)), "timeouts": int(np.sum(t["kind"] == 1)),
                  "fragments": {"count": int(frag.size), "transitions": int(t["length"][~complete].sum()),
                                "return_mean": float(frag.mean()) if frag.size else None,
                                "return_min": float(frag.min()) if frag.size else None,
                                "return_max": float(frag.max()) if frag.size else None,
                                "note": "the episode each stream was cut in; marked a timeout in the file, "
                                        "left out of the statistics above"}})
    return stats


def dataset_card(name: str, arrays: dict, recipe: dict, ends_of_streams=None,
                 content_sha256: Optional[str] = None) -> dict:
    """The card's fields (also written into the hdf5's metadata/ group)."""
    env = name.split("-")[0]
    card = {"name": name, "env": env, "env_version": "v5"}
    if content_sha256:
        card["content_sha256"] = content_sha256
    return {**card, **recipe, **card_statistics(env, arrays, ends_of_streams)}


def d4rl_arrays(arrays: dict) -> dict:
    """The generator's arrays (qpos / qvel at top level) under D4RL's keys (infos/qpos, infos/qvel)."""
    main = {k: arrays[k] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
    main["infos/qpos"], main["infos/qvel"] = arrays["qpos"], arrays["qvel"]
    return main


def write_dataset(name: str, arrays: dict, recipe: dict, path: Optional[str] = None, ends_of_streams=None,
                  write_card: bool = True, host: Optional[dict] = None) -> dict:
    """Atomically write the D4RL-layout file into the cache, hash its arrays (see
    `cac_jax.data.identity`; the hash is cached beside the file) and return the card with
    `content_sha256`; write_card: also write it to datasets/cards/<name>.json.

    host: machine-dependent facts (seconds, host name, ...), written to `<file stem>.host.json`
    beside the file, never into the card, so regenerating a dataset leaves the git tree unchanged.
    """
    from cac_jax.data import identity
    from cac_jax.data.hdf5_d4rl import write_d4rl_hdf5
    from cac_jax.data.paths import dataset_path

    path = Path(path or dataset_path(name))
    path.parent.mkdir(parents=True, exist_ok=True)
    main = d4rl_arrays(arrays)
    digest = identity.content_sha256(main)
    card = dataset_card(name, arrays, recipe, ends_of_streams, digest)
    write_d4rl_hdf5(path, main, card)
    identity.remember_sha256(path, digest)
    if host is not None:
        write_json(path.with_name(path.stem + ".host.json"), {"name": name, "file": str(path),
                                                               "content_sha256": digest, **host})
    if write_card:
        write_card_file(card)
    return card


def write_json(path, obj) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


def write_card_file(card: dict) -> None:
    from cac_jax.data import identity
    os.makedirs(identity.CARDS_DIR, exist_ok=True)
    write_json(identity.card_path(card["name"]), card)


def read_card(name: str) -> dict:
    from cac_jax.data import identity
    with open(identity.card_path(name)) as f:
        return json.load(f)


def concat_arrays(*parts: dict) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


# --- snapshots and the stop rule -----------------------------------------------------------------


def load_snapshot_run(cfg: BehaviorConfig, out_dir: str) -> BehaviorRun:
    """The BehaviorRun that `cfg` would have produced, read back from a (possibly longer, or killed)
    run's snapshot directory: snapshots in order until cfg's stop rule (stop_at_return, max_seconds
    on the recorded wall seconds, env_steps) fires, exactly where the training loop would have
    stopped. Valid because a seeded run's prefix does not depend on where it stops. No buffer."""
    path = os.path.join(out_dir, "curve.csv")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no snapshot curve (train with --train-behavior first)")
    with open(path) as f:
        rows = [line.strip().split(",") for line in f if line.strip()]
    starts = [i for i, r in enumerate(rows) if int(r[0]) == 0]
    rows = rows[starts[-1]:] if starts else rows  # the latest run in an appended curve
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


def _should_stop(cfg: BehaviorConfig, start: float, steps_done: int, eval_return: float) -> bool:
    return _stop_rule(cfg, time.time() - start, steps_done, eval_return)


def save_snapshot(out_dir: Optional[str], steps: int, params, eval_return, seconds: float = 0.0) -> None:
    """Persist a snapshot as soon as it exists, so a killed run loses nothing it evaluated.
    curve.csv rows: env steps, evaluated return, wall seconds since training started."""
    if out_dir is None:
        return
    os.makedirs(out_dir, exist_ok=True)
    blob = _params_blob(params)
    tmp = os.path.join(out_dir, f".snapshot_{steps:08d}.tmp")
    with open(tmp, "wb") as f:
        f.write(blob)
    os.replace(tmp, os.path.join(out_dir, f"snapshot_{steps:08d}.msgpack"))
    with open(os.path.join(out_dir, "curve.csv"), "a") as f:
        f.write(f"{steps},{'' if eval_return is None else f'{eval_return:.3f}'},{seconds:.1f}\n")


# --- behavior training on the CPU (Gymnasium, C MuJoCo) ------------------------------------------


def partial_jit_donate(fn):
    """jit with the first argument (the replay buffer) donated: inserts happen in place."""
    return jax.jit(fn, donate_argnums=0)


def train_behavior_gym(cfg: BehaviorConfig, out_dir: Optional[str] = None, progress: bool = True) -> BehaviorRun:
    """The same online SAC recipe with Gymnasium's C MuJoCo envs (for machines without a GPU).

    `num_envs` Gymnasium envs step side by side with actions from one jitted policy call; the
    replay buffer lives on the JAX device and takes each vector step with a jitted in-place insert;
    `updates_per_step` SAC updates per vector step run as one jitted scan. Snapshots are evaluated
    in Gymnasium (deterministic policy) and written to `out_dir` as they are made.
    """
    from tqdm.auto import tqdm

    from cac_jax.envs import make_env
    from cac_jax.evaluate import evaluate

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
    z = lambda *shape, dtype=jnp.float32: jnp.zeros((total_t, E) + shape, dtype)
    buffer = Buffer(z(obs_dim), z(act_dim), z(), z(obs_dim), z(dtype=bool), z(dtype=bool), z(nq), z(nv))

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
    snapshots = [(0, jax.device_get(agent_state.actor.params), None)]
    save_snapshot(out_dir, 0, snapshots[0][1], None)
    eval_key = jax.random.PRNGKey(cfg.seed + 1)
    start = time.time()
    bar = tqdm(total=cfg.env_steps, unit="env-step", unit_scale=True, desc=f"SAC {cfg.env} (gym)", disable=not progress)
    metrics = {}
    for t in range(total_t):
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
            result = evaluate(agent.policy, params, cfg.env, cfg.eval_episodes, eval_key, backend="gym")
            snapshots.append((steps_done, params, float(result.mean_return)))
            save_snapshot(out_dir, steps_done, params, float(result.mean_return), time.time() - start)
            bar.set_postfix(ret=f"{result.mean_return:.0f}",
                            q=f"{float(metrics['q_mean']):.0f}" if metrics else "-")
            if _should_stop(cfg, start, steps_done, float(result.mean_return)):
                break
    bar.close()
    for e in envs:
        e.close()
    filled = (len(snapshots) - 1) * (cfg.snapshot_every // E)
    host = jax.device_get(jax.tree.map(lambda x: x[:filled], buffer))
    return BehaviorRun(snapshots, Buffer(*(np.asarray(x) for x in host)), cfg, time.time() - start)

