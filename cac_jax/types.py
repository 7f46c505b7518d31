"""Data containers shared by every module.

All containers are `typing.NamedTuple`s, hence JAX pytrees: they pass through `jit`, `vmap` and
`lax.scan` unchanged and are updated with `._replace`.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax

Params = Any  # a pytree of arrays
Metrics = dict  # flat dict of scalar arrays


class Transition(NamedTuple):
    """A batch of transitions; every field has leading shape [B].

    observations:      [B, obs_dim] float32
    actions:           [B, act_dim] float32, in [-1, 1]
    rewards:           [B] float32
    next_observations: [B, obs_dim] float32
    terminals:         [B] float32, 1.0 where the episode truly terminated (no bootstrap)
    """

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    next_observations: jax.Array
    terminals: jax.Array


class Dataset(NamedTuple):
    """A whole offline dataset (or one split of it); every field has leading shape [N].

    The first five fields are a `Transition`; `timeouts` marks time-limit cuts (not terminals: the
    critic bootstraps through them) and `episode_ids` numbers episodes 0..E-1 so splits can be made
    by episode.
    """

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    next_observations: jax.Array
    terminals: jax.Array
    timeouts: jax.Array
    episode_ids: jax.Array

    @property
    def size(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[-1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[-1])


class OfflineData(NamedTuple):
    """The two disjoint splits a run consumes: `train` is sampled for updates, `calib` only for
    conformal calibration (never for gradient steps)."""

    train: Dataset
    calib: Dataset


class Agent(NamedTuple):
    """The contract every algorithm in `cac_jax.agents` satisfies.

    init(key) -> state
    update(state, batch: Transition, key) -> (state, metrics)       one gradient step
    calibrate(state, calib: Dataset, key) -> (state, metrics)       periodic work (identity for
                                                                    algorithms without conformal)
    policy(params, obs [..., obs_dim], key=None) -> action [..., act_dim]   deterministic if no key
    policy_params(state) -> params                                  what `policy` takes
    """

    name: str
    config: Any
    init: Callable
    update: Callable
    calibrate: Callable
    policy: Callable
    policy_params: Callable
    obs_dim: int
    act_dim: int


def no_calibration(state, calib, key):
    """`Agent.calibrate` for algorithms with no periodic work."""
    del calib, key
    return state, {}

