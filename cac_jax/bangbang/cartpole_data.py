"""CartPole-v1 (Gymnasium) as the paper's appendix bang-bang setting: the two discrete actions are
the corners {-1, +1} of a 1-d action box (push left = -1 <-> action 0, push right = +1 <-> action 1).

The project generates its own offline dataset: a mixture of uniformly random episodes and a simple
heuristic controller, push toward the side the pole falls to, u = sign(theta + 0.5 theta_dot),
taking a uniformly random action with probability epsilon (the mixture `epsilons`; epsilon = 1 is
the random policy). The heuristic alone balances for the full 500 steps from the usual starts; with
epsilon = 0.2 it averages about 370, with 0.5 about 160 (10 episodes each, measured); random
episodes are short (a few tens of steps).
"""
from __future__ import annotations

import gymnasium
import numpy as np

from cac_jax.types import Dataset

ENV_ID = "CartPole-v1"
MAX_STEPS = 500


def to_env_action(action) -> int:
    """Corner (+-1, shape [1] or []) -> Gymnasium's discrete action (1 = push right)."""
    return int(np.reshape(action, -1)[0] >= 0)


def from_env_action(index: int) -> np.ndarray:
    return np.array([1.0 if index == 1 else -1.0], np.float32)


def heuristic_action(obs) -> int:
    """Push toward the falling side: 1 if theta + 0.5 theta_dot > 0 else 0."""
    return int(obs[2] + 0.5 * obs[3] > 0)


def make_env():
    return gymnasium.make(ENV_ID, max_episode_steps=MAX_STEPS)


def generate_dataset(num_episodes: int = 200, seed: int = 0,
                     epsilons=(1.0, 0.5, 0.2, 0.05)) -> Dataset:
    """A D4RL-like numpy Dataset from `num_episodes` episodes, the behaviour epsilon cycling through
    `epsilons` episode by episode. terminals: the pole fell or the cart left the track
    (Gymnasium's `terminated`); timeouts: the 500-step cut; actions [N, 1] in {-1, +1}; rewards 1."""
    rng = np.random.default_rng(seed)
    env = make_env()
    cols = {k: [] for k in ("obs", "act", "rew", "next", "term", "tout", "ids")}
    for e in range(num_episodes):
        epsilon = epsilons[e % len(epsilons)]
        obs, _ = env.reset(seed=seed * 100_003 + e)
        done = False
        while not done:
            index = int(rng.integers(2)) if rng.random() < epsilon else heuristic_action(obs)
            nxt, rew, terminated, truncated, _ = env.step(index)
            cols["obs"].append(obs); cols["act"].append(from_env_action(index)); cols["rew"].append(rew)
            cols["next"].append(nxt); cols["term"].append(float(terminated))
            cols["tout"].append(float(truncated and not terminated)); cols["ids"].append(e)
            obs, done = nxt, terminated or truncated
    env.close()
    f32 = lambda x: np.asarray(x, np.float32)
    return Dataset(f32(cols["obs"]), f32(cols["act"]).reshape(-1, 1), f32(cols["rew"]), f32(cols["next"]),
                   f32(cols["term"]), f32(cols["tout"]), np.asarray(cols["ids"], np.int32))
