"""Continuous-control tasks restricted to the corners of the action box, and Gymnasium rollouts
that record action traces (for the switching metrics).

* `snap_dataset(dataset, a_max)`: a Dataset whose actions are the nearest corners (sign; 0 -> +).
  Used for hopper / halfcheetah: the project's continuous datasets (`cac_data.load_dataset`) become
  bang-bang datasets; rewards and transitions are kept as recorded (they were produced by the
  continuous actions, so the snapped dataset is an approximation, and the evaluation below measures
  what the corner policy really earns).
* `gym_trace_rollout(...)`: S x N Gymnasium envs stepped in lockstep (`cac_jax.evaluate.gym_episodes`,
  the evaluation's own loop), one batched policy call per step, optional memory (the previous
  action) for `policy_with_memory`; returns the action trace, rewards and the taken-step mask for
  every episode.
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import numpy as np

from cac_jax.types import Dataset


def snap_dataset(dataset: Dataset, a_max: float = 1.0) -> Dataset:
    """The dataset with every action replaced by its nearest corner a_max * sign(a) (0 -> +a_max)."""
    actions = np.asarray(dataset.actions)
    return dataset._replace(actions=np.where(actions >= 0, a_max, -a_max).astype(np.float32))


def corner_fraction(dataset: Dataset) -> np.ndarray:
    """[2^d] fraction of rows whose (sign of the) action is each corner (bit i set = dimension i +)."""
    bits = (np.asarray(dataset.actions) >= 0).astype(np.int64)
    index = (bits << np.arange(bits.shape[-1])).sum(-1)
    return np.bincount(index, minlength=2 ** bits.shape[-1]) / max(len(index), 1)


class Traces(NamedTuple):
    """actions [S, N, T, d] (as given to the env, before `to_env_action`), rewards [S, N, T],
    valid [S, N, T] bool, returns [S, N], lengths [S, N], observations [S, N, T, O] (when recorded)."""

    actions: np.ndarray
    rewards: np.ndarray
    valid: np.ndarray
    returns: np.ndarray
    lengths: np.ndarray
    observations: Optional[np.ndarray]


def gym_trace_rollout(make_env: Callable, act: Callable, num_seeds: int, num_episodes: int,
                      max_steps: int, act_dim: int, seed: int = 0,
                      to_env_action: Callable = lambda a: a, record_obs: bool = False) -> Traces:
    """Roll out S policies (e.g. the seeds of a vmapped run) on N episodes each, in lockstep.

    make_env() -> a Gymnasium env (with its own TimeLimit). act(obs [S, N, O], prev [S, N, d],
    first: bool) -> actions [S, N, d] (numpy or jax); at the first step `prev` is zeros and `first`
    is True (memory policies then act memorylessly). Every seed sees the same N start states (reset
    seeds seed, seed+1, ...), so differences between seeds are differences between policies.
    to_env_action(a [d]) -> what env.step takes (e.g. an int for a discrete env).
    Finished episodes keep their last observation and are not stepped again.
    """
    from cac_jax.evaluate import gym_episodes

    shape = (num_seeds, num_episodes)
    envs = [make_env() for _ in range(num_seeds) for _ in range(num_episodes)]  # seed-major rows
    obs = np.asarray([e.reset(seed=seed + k % num_episodes)[0] for k, e in enumerate(envs)], np.float32)

    def flat_act(t, obs, prev):
        prev = np.zeros(shape + (act_dim,), np.float32) if prev is None else prev.reshape(shape + (act_dim,))
        a = act(obs.reshape(shape + obs.shape[1:]), prev, t == 0)
        return np.asarray(a, np.float32).reshape((-1, act_dim))

    _, _, tr = gym_episodes(envs, obs, flat_act, max_steps, record=True, to_env_action=to_env_action)
    unflat = lambda x: x.reshape(shape + x.shape[1:])
    valid = unflat(tr.alive)
    actions = np.where(valid[..., None], unflat(tr.act), 0.0).astype(np.float32)
    rewards = unflat(tr.rew).astype(np.float32)
    observations = np.where(valid[..., None], unflat(tr.obs), 0.0).astype(np.float32) if record_obs else None
    return Traces(actions, rewards, valid, rewards.sum(-1), valid.sum(-1), observations)


def random_corner_dataset(env_name: str, num_episodes: int = 6, max_steps: int = 100,
                          seed: int = 0) -> Dataset:
    """A tiny D4RL-like dataset of uniformly random corner actions in the Gymnasium env (for the
    CPU smoke run of the corner code path; not a benchmark dataset)."""
    from cac_jax.envs import make_gym_env

    rng = np.random.default_rng(seed)
    env = make_gym_env(env_name, max_episode_steps=max_steps)
    act_dim = env.action_space.shape[0]
    cols = {k: [] for k in ("obs", "act", "rew", "next", "term", "tout", "ids")}
    for e in range(num_episodes):
        obs, _ = env.reset(seed=seed * 100_003 + e)
        done = False
        while not done:
            action = np.where(rng.random(act_dim) < 0.5, -1.0, 1.0).astype(np.float32)
            nxt, rew, terminated, truncated, _ = env.step(action)
            cols["obs"].append(obs); cols["act"].append(action); cols["rew"].append(rew)
            cols["next"].append(nxt); cols["term"].append(float(terminated))
            cols["tout"].append(float(truncated and not terminated)); cols["ids"].append(e)
            obs, done = nxt, terminated or truncated
    env.close()
    f32 = lambda x: np.asarray(x, np.float32)
    return Dataset(f32(cols["obs"]), f32(cols["act"]), f32(cols["rew"]), f32(cols["next"]),
                   f32(cols["term"]), f32(cols["tout"]), np.asarray(cols["ids"], np.int32))
