"""Switching metrics of one episode's action trace; every function vmaps over episodes.

Inputs: actions [T, d] (or [T], read as d = 1) holding corners, valid [T] bool, True for the steps
actually taken (a prefix: episode length L = valid.sum()). A *switch* happens at step t >= 1 when
a_t != a_{t-1} in any dimension and step t was taken. Definitions:
* switches:          number of switches in the episode.
* dimension_switches: sum over dimensions of per-dimension sign changes (>= switches when d > 1).
* switch_rate(where): switches at steps t in `where` / number of steps t >= 1 in `where`
                      (0 if there are none).
* chattering_index(last_n): the switch rate over the last `last_n` steps taken, steps t in
                      [max(1, L - last_n), L). High when a policy dithers at the end (near the target
                      for a reaching task). `switch_rate(valid & near_target)` is the state-based form.
* mean_dwell_time:    mean number of steps between switches, L / (switches + 1) (every maximal run of
                      one action counts, the first and the last included; = L with no switch).
* total_variation:    sum_{t >= 1 taken} ||a_t - a_{t-1}||_1 (2 a_max per flipped dimension).
* episode_return:     sum of rewards over the steps taken.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def _as_2d(actions):
    actions = jnp.asarray(actions, jnp.float32)
    return actions[:, None] if actions.ndim == 1 else actions


def _switch_steps(actions, valid):
    """[T] bool, True at taken steps t >= 1 whose action differs from step t-1's."""
    actions = _as_2d(actions)
    valid = jnp.asarray(valid, bool)
    changed = jnp.any(actions[1:] != actions[:-1], axis=-1)
    return jnp.concatenate([jnp.zeros((1,), bool), changed & valid[1:]])


def switches(actions, valid):
    return jnp.sum(_switch_steps(actions, valid)).astype(jnp.float32)


def dimension_switches(actions, valid):
    actions = _as_2d(actions)
    valid = jnp.asarray(valid, bool)
    flips = (actions[1:] != actions[:-1]) & valid[1:, None]
    return jnp.sum(flips).astype(jnp.float32)


def switch_rate(actions, valid, where):
    """Switches at steps in `where` ([T] bool) per step t >= 1 in `where` (and taken)."""
    eligible = jnp.asarray(where, bool) & jnp.asarray(valid, bool) & (jnp.arange(len(valid)) >= 1)
    count = jnp.sum(eligible)
    hits = jnp.sum(_switch_steps(actions, valid) & eligible)
    return jnp.where(count > 0, hits / jnp.maximum(count, 1), 0.0).astype(jnp.float32)


def chattering_index(actions, valid, last_n: int = 20):
    """Switch rate over the last `last_n` steps taken (see the module docstring)."""
    length = jnp.sum(jnp.asarray(valid, bool))
    t = jnp.arange(len(valid))
    return switch_rate(actions, valid, t >= length - last_n)


def mean_dwell_time(actions, valid):
    length = jnp.sum(jnp.asarray(valid, bool)).astype(jnp.float32)
    return length / (switches(actions, valid) + 1.0)


def total_variation(actions, valid):
    actions = _as_2d(actions)
    valid = jnp.asarray(valid, bool)
    steps = jnp.sum(jnp.abs(actions[1:] - actions[:-1]), axis=-1)
    return jnp.sum(jnp.where(valid[1:], steps, 0.0)).astype(jnp.float32)


def episode_return(rewards, valid):
    return jnp.sum(jnp.where(jnp.asarray(valid, bool), rewards, 0.0)).astype(jnp.float32)


def summarize(actions, rewards, valid, last_n: int = 20, near=None):
    """All metrics of one episode as a dict of scalars. near: optional [T] bool "close to the
    target" mask for the state-based chattering rate. Vmap it for [E, T, ...] batches."""
    out = {"return": episode_return(rewards, valid),
           "length": jnp.sum(jnp.asarray(valid, bool)).astype(jnp.float32),
           "switches": switches(actions, valid),
           "dimension_switches": dimension_switches(actions, valid),
           "chattering_index": chattering_index(actions, valid, last_n),
           "mean_dwell_time": mean_dwell_time(actions, valid),
           "total_variation": total_variation(actions, valid)}
    if near is not None:
        out["near_target_switch_rate"] = switch_rate(actions, valid, near)
    return out


def summarize_batch(actions, rewards, valid, last_n: int = 20, near=None):
    """`summarize` over a leading episode axis: actions [E, T, d], rewards [E, T], valid [E, T]."""
    if near is None:
        return jax.vmap(lambda a, r, v: summarize(a, r, v, last_n))(actions, rewards, valid)
    return jax.vmap(lambda a, r, v, n: summarize(a, r, v, last_n, n))(actions, rewards, valid, near)
