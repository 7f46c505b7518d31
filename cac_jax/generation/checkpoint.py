"""Resumable behavior runs: the whole training state at a snapshot boundary, written atomically.

A behavior run (`cac_jax.generation.behavior`) is a pure function of its config and seed: every
JAX key is `fold_in(run_key, vector step)`, so nothing but the carried state links one vector step
to the next. A checkpoint is that carried state at a snapshot boundary, under
`<out_dir>/state/` (out_dir is $CAC_DATA/behavior/<env>/, never git):

  buffer_<t0>_<t1>.npz   replay-buffer rows [t0, t1) (vector steps, [t1 - t0, E, ...]); each
                         checkpoint adds only the rows collected since the previous one
  state_<steps>.npz      the leaves of every carried pytree (actor, twin critics, target critics,
                         Adam moments and counts, entropy temperature and its optimiser, the MJX env
                         states), plus host-side state (numpy RNG, Gymnasium/MuJoCo env states)
  latest.json            {"env_steps", "state", "chunks", "config", "seconds"}: written last, with
                         os.replace, so a run killed mid-write leaves the previous checkpoint intact

Leaves are restored into the tree structure of a freshly initialised state (`restore_tree`),
with their saved dtypes and bits. Gymnasium envs are restored exactly: MuJoCo's full integration
state (`mj_getState(mjSTATE_INTEGRATION)`: time, qpos, qvel, act, ctrl, warm start, ...), the
env's reset RNG and its TimeLimit counter (`gym_env_state` / `set_gym_env_state`), so a resumed
run continues mid-episode with the same bits as an uninterrupted one, for every env (not only
halfcheetah, whose episodes never terminate).
"""
from __future__ import annotations

import json
import os
from typing import Optional

import numpy as np

from cac_jax.io import atomic_write_json, atomic_write_npz

STATE_DIR = "state"
LATEST = "latest.json"


def state_dir(out_dir: str) -> str:
    return os.path.join(out_dir, STATE_DIR)


def _atomic_npz(path: str, arrays: dict) -> None:
    atomic_write_npz(path, arrays)  # a full disk: cac_jax.io.DiskFull, the previous file intact


def _atomic_json(path: str, obj) -> None:
    atomic_write_json(path, obj, indent=1)


def clear(out_dir: str) -> None:
    """Remove a previous run's checkpoints (a fresh, non-resumed run starts here)."""
    d = state_dir(out_dir)
    if os.path.isdir(d):
        for name in os.listdir(d):
            os.remove(os.path.join(d, name))


def save(out_dir: str, env_steps: int, trees: dict, host: dict, buffer_rows: dict, t0: int, config: dict,
         seconds: float) -> None:
    """Write a checkpoint after `env_steps` env steps.

    trees: name -> pytree of arrays (restored with `restore_tree` against a template).
    host: JSON-able host state (numpy RNG states, ...), plus `host_arrays` entries if any arrays.
    buffer_rows: field -> numpy [t1 - t0, E, ...], the buffer rows collected since the last
        checkpoint (vector steps t0 .. t1 - 1).
    config: the run's config (asdict); a resume checks it against its own.
    """
    import jax

    d = state_dir(out_dir)
    os.makedirs(d, exist_ok=True)
    prev = latest(out_dir)
    chunks = list(prev["chunks"]) if prev else []
    t1 = t0 + int(next(iter(buffer_rows.values())).shape[0])
    if t1 > t0:
        name = f"buffer_{t0:09d}_{t1:09d}.npz"
        _atomic_npz(os.path.join(d, name), buffer_rows)
        chunks.append(name)
    arrays = {}
    for tree_name, tree in trees.items():
        for i, leaf in enumerate(jax.tree.leaves(tree)):
            arrays[f"{tree_name}/{i}"] = np.asarray(jax.device_get(leaf))
    for k, v in host.pop("host_arrays", {}).items():
        arrays[f"host/{k}"] = np.asarray(v)
    state_name = f"state_{env_steps:010d}.npz"
    _atomic_npz(os.path.join(d, state_name), arrays)
    _atomic_json(os.path.join(d, LATEST), {"env_steps": env_steps, "state": state_name, "chunks": chunks,
                                           "buffer_rows": t1, "config": config, "seconds": seconds,
                                           "host": host})
    for name in os.listdir(d):  # older state files are no longer referenced
        if name.startswith("state_") and name.endswith(".npz") and name != state_name:
            os.remove(os.path.join(d, name))


def latest(out_dir: str) -> Optional[dict]:
    path = os.path.join(state_dir(out_dir), LATEST)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def load(out_dir: str):
    """(meta, arrays of the state file, buffer rows [t, E, ...] per field) of the latest checkpoint."""
    meta = latest(out_dir)
    if meta is None:
        raise FileNotFoundError(f"{os.path.join(state_dir(out_dir), LATEST)}: no checkpoint to resume from "
                                f"(start the run without --resume)")
    d = state_dir(out_dir)
    with np.load(os.path.join(d, meta["state"])) as z:
        arrays = {k: z[k] for k in z.files}
    parts = []
    for name in meta["chunks"]:
        with np.load(os.path.join(d, name)) as z:
            parts.append({k: z[k] for k in z.files})
    rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
    return meta, arrays, rows


def restore_tree(template, arrays: dict, tree_name: str):
    """`template`'s structure with the saved leaves `tree_name/i` (same dtypes and bits)."""
    import jax
    import jax.numpy as jnp

    leaves, treedef = jax.tree.flatten(template)
    saved = [arrays[f"{tree_name}/{i}"] for i in range(len(leaves))]
    for i, (a, b) in enumerate(zip(leaves, saved)):
        if np.shape(a) != b.shape or np.asarray(a).dtype != b.dtype:
            raise ValueError(f"checkpoint {tree_name} leaf {i}: saved {b.dtype}{list(b.shape)}, this run has "
                             f"{np.asarray(a).dtype}{list(np.shape(a))} (another network size or env?)")
    return jax.tree.unflatten(treedef, [jnp.asarray(b) for b in saved])


def check_config(saved: dict, current: dict, out_dir: str, defaults: Optional[dict] = None) -> None:
    """A resume must continue the same run: every config field but the stop rules and the length.
    defaults: field defaults, standing in for fields a checkpoint written before they existed lacks."""
    free = {"env_steps", "max_seconds", "stop_at_return"}
    norm = lambda v: list(v) if isinstance(v, (list, tuple)) else v
    saved = {**(defaults or {}), **saved}
    diff = {k: (saved.get(k), current.get(k)) for k in current
            if k not in free and norm(saved.get(k)) != norm(current.get(k))}
    if diff:
        raise ValueError(f"{state_dir(out_dir)}: the checkpointed run has another config "
                         + ", ".join(f"{k}: saved {a!r}, asked {b!r}" for k, (a, b) in diff.items())
                         + "; resume with the same arguments, or start afresh without --resume")


# --- Gymnasium env state ---------------------------------------------------------------------


def _time_limit(env):
    from gymnasium.wrappers import TimeLimit
    while env is not None:
        if isinstance(env, TimeLimit):
            return env
        env = getattr(env, "env", None)
    return None


def gym_env_state(env) -> tuple[np.ndarray, dict]:
    """(MuJoCo integration state float64 [n], JSON-able rest) of a Gymnasium MuJoCo env."""
    import mujoco
    u = env.unwrapped
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    s = np.empty(mujoco.mj_stateSize(u.model, spec), np.float64)
    mujoco.mj_getState(u.model, u.data, s, spec)
    limit = _time_limit(env)
    return s, {"np_random": u.np_random.bit_generator.state,
               "elapsed_steps": None if limit is None else int(limit._elapsed_steps)}


def set_gym_env_state(env, physics: np.ndarray, rest: dict) -> None:
    """Undo `gym_env_state` into an env that has been reset once (Gymnasium's order check)."""
    import mujoco
    u = env.unwrapped
    mujoco.mj_setState(u.model, u.data, np.asarray(physics, np.float64), mujoco.mjtState.mjSTATE_INTEGRATION)
    u.np_random.bit_generator.state = rest["np_random"]
    limit = _time_limit(env)
    if limit is not None and rest["elapsed_steps"] is not None:
        limit._elapsed_steps = rest["elapsed_steps"]
