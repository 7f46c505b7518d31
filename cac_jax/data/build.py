"""Turning validated numpy arrays into `Dataset`s, and small whole-dataset operations.

Every loader returns the same thing: a `cac_jax.types.Dataset` of numpy arrays, observations /
actions / rewards / next_observations float32, terminals / timeouts float32 0/1, episode_ids int32
numbered 0..E-1 in row order (nondecreasing). Numpy, not jax: the data stays on the host until a
caller decides where it goes (and nothing here triggers a compile).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from cac_jax.types import Dataset


def episode_ids_from_flags(terminals: np.ndarray, timeouts: np.ndarray) -> np.ndarray:
    """Episode number of each row, [N] int32, from D4RL's end-of-episode flags.

    Row i ends an episode if terminals[i] or timeouts[i]; row i+1 then starts the next one. A run of
    rows after the last flag (a trailing partial episode) is an episode of its own.
    Example: terminals [0,1,0,0,0], timeouts [0,0,0,1,0] -> [0,0,1,1,2].
    """
    ends = (np.asarray(terminals) != 0) | (np.asarray(timeouts) != 0)
    ids = np.zeros(ends.shape[0], dtype=np.int32)
    if ends.shape[0] > 1:
        ids[1:] = np.cumsum(ends[:-1], dtype=np.int64)
    return ids


def renumber_episodes(episode_ids: np.ndarray) -> np.ndarray:
    """Map episode ids (nondecreasing, maybe with gaps after rows were dropped) onto 0..E-1, [N] int32."""
    _, dense = np.unique(np.asarray(episode_ids), return_inverse=True)
    return dense.astype(np.int32).reshape(-1)


def episode_lengths(episode_ids: np.ndarray) -> np.ndarray:
    """[E] int64: number of rows of each episode 0..E-1 (ids must be dense 0..E-1)."""
    return np.bincount(np.asarray(episode_ids))


def make_dataset(observations, actions, rewards, next_observations, terminals, timeouts,
                 episode_ids, *, clip_actions: bool = True) -> Dataset:
    """A `Dataset` with the canonical dtypes. Inputs are [N, ...] array-likes (already validated).

    clip_actions: clip actions into [-1, 1]; the validator has already rejected anything beyond the
    tolerance, so this only removes float rounding that would make atanh(action) infinite.
    """
    actions = np.asarray(actions, dtype=np.float32)
    if clip_actions:
        actions = np.clip(actions, -1.0, 1.0)
    return Dataset(
        observations=np.asarray(observations, dtype=np.float32),
        actions=actions,
        rewards=np.asarray(rewards, dtype=np.float32).reshape(-1),
        next_observations=np.asarray(next_observations, dtype=np.float32),
        terminals=(np.asarray(terminals) != 0).astype(np.float32).reshape(-1),
        timeouts=(np.asarray(timeouts) != 0).astype(np.float32).reshape(-1),
        episode_ids=np.asarray(episode_ids, dtype=np.int32).reshape(-1),
    )


def take_rows(dataset: Dataset, rows: np.ndarray) -> Dataset:
    """Rows `rows` (bool mask [N] or int index, in order) of `dataset`, episode ids renumbered 0..E'-1."""
    picked = Dataset(*(np.asarray(field)[rows] for field in dataset))
    return picked._replace(episode_ids=renumber_episodes(picked.episode_ids))


def concatenate(datasets: Sequence[Dataset]) -> Dataset:
    """Stack datasets row-wise (e.g. medium + expert -> medium-expert); episodes stay distinct.

    Episode ids of the k-th input are shifted past those of inputs 0..k-1, so the result is numbered
    0..E-1 in order. All inputs must share obs_dim and act_dim.
    """
    if not datasets:
        raise ValueError("concatenate needs at least one dataset")
    dims = {(d.obs_dim, d.act_dim) for d in datasets}
    if len(dims) > 1:
        raise ValueError(f"cannot concatenate datasets with different (obs_dim, act_dim): {sorted(dims)}")
    shifted, offset = [], 0
    for d in datasets:
        ids = renumber_episodes(d.episode_ids)
        shifted.append(d._replace(episode_ids=ids + offset))
        offset += int(ids.max()) + 1 if ids.size else 0
    return Dataset(*(np.concatenate([np.asarray(getattr(d, f)) for d in shifted])
                     for f in Dataset._fields))


def dataset_to_arrays(dataset: Dataset) -> dict[str, np.ndarray]:
    """A `Dataset` as D4RL-named arrays (bool terminals/timeouts), ready for `write_d4rl_hdf5`.

    episode_ids are not written: D4RL files have no such key, and the loader rebuilds them from
    terminals | timeouts. (So an episode that ends with neither flag merges with the next one.)
    """
    return {
        "observations": np.asarray(dataset.observations, dtype=np.float32),
        "actions": np.asarray(dataset.actions, dtype=np.float32),
        "rewards": np.asarray(dataset.rewards, dtype=np.float32),
        "next_observations": np.asarray(dataset.next_observations, dtype=np.float32),
        "terminals": np.asarray(dataset.terminals) != 0,
        "timeouts": np.asarray(dataset.timeouts) != 0,
    }
