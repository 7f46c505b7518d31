"""Writing a generated dataset: the D4RL-layout file, its content hash and its card.

A dataset's card (datasets/cards/<name>.json, committed) records the recipe (seed, streams,
backend, policy hash), the arrays' content sha256 (checked by the loader, `cac_jax.data.identity`)
and statistics over its episodes. Complete episodes and fragments (the episode each rollout stream
was cut in) are counted apart, because a fragment's return is short by construction.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import numpy as np

from cac_jax.generation.rollout import MAX_EPISODE_STEPS
from cac_jax.io import atomic_write_json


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
    """`obj` as indented JSON, written atomically (a full disk: cac_jax.io.DiskFull, the old file intact)."""
    atomic_write_json(path, obj, indent=2)


def write_card_file(card: dict) -> None:
    from cac_jax.data import identity
    os.makedirs(identity.CARDS_DIR, exist_ok=True)
    write_json(identity.card_path(card["name"]), card)


def concat_arrays(*parts: dict) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
