"""Loading Minari datasets from disk (offline: this module never downloads anything).

Minari's hdf5 layout, for a dataset id such as 'mujoco/hopper/medium-v0':

    $MINARI_DATASETS_PATH/mujoco/hopper/medium-v0/data/metadata.json
    $MINARI_DATASETS_PATH/mujoco/hopper/medium-v0/data/main_data.hdf5
        episode_0/observations   [T+1, obs_dim]   includes the final observation
        episode_0/actions        [T, act_dim]
        episode_0/rewards        [T]
        episode_0/terminations   [T] bool
        episode_0/truncations    [T] bool
        episode_1/...

metadata.json fields used here: 'data_format' (only 'hdf5' is read), 'total_episodes' and
'total_steps' (checked against the episodes found), 'observation_space' / 'action_space' (JSON text
of a serialized gymnasium space; the Box shape is checked against the data) and 'env_spec' (JSON
text of a gymnasium EnvSpec; its 'id', e.g. 'Hopper-v5', selects the obs/act sizes to check when
the caller names no env). Minari versions before 0.5 kept these as attributes of main_data.hdf5;
they are read from there when metadata.json is absent.
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from cac_jax.data.build import make_dataset
from cac_jax.data.paths import minari_datasets_dir
from cac_jax.data.validate import (ACTION_TOL, DatasetError, normalize_env, open_hdf5,
                                   validate_arrays)
from cac_jax.types import Dataset

_EPISODE_RE = re.compile(r"episode_(\d+)")
_EPISODE_KEYS = ("observations", "actions", "rewards", "terminations", "truncations")


def local_minari_ids(root: Path | None = None) -> list[str]:
    """Ids of the Minari datasets present under `root` (default: Minari's local root)."""
    root = minari_datasets_dir() if root is None else Path(root)
    if not root.is_dir():
        return []
    return sorted(str(p.parent.parent.relative_to(root)) for p in root.glob("**/data/metadata.json"))


def resolve_minari(path_or_id) -> Path:
    """The `data/` directory (holding main_data.hdf5) of a Minari dataset.

    path_or_id: a dataset directory (the one containing `data/`, or `data/` itself) or a dataset
        id resolved under `$MINARI_DATASETS_PATH` (default ~/.minari/datasets).
    Raises FileNotFoundError (with the local ids) when nothing is found; no download is tried.
    """
    given = Path(path_or_id).expanduser()
    candidates = [given / "data", given]
    root = minari_datasets_dir()
    if not given.is_absolute():
        candidates += [root / str(path_or_id) / "data"]
    for cand in candidates:
        if (cand / "main_data.hdf5").is_file() or (cand / "metadata.json").is_file():
            return cand
    if given.is_dir():
        raise DatasetError(given, "not a Minari dataset directory: expected data/metadata.json and "
                                  "data/main_data.hdf5 inside it")
    local = local_minari_ids(root)
    raise FileNotFoundError(
        f"Minari dataset {str(path_or_id)!r} not found (looked in {root}; set MINARI_DATASETS_PATH "
        f"to change). cac_jax reads Minari data offline and never downloads: fetch it elsewhere "
        f"with `minari download {path_or_id}` and copy it here. Local Minari datasets: "
        f"{', '.join(local) if local else '(none)'}")


def _json_field(value: Any) -> Any:
    """Minari stores spaces and env specs as JSON text; accept already-decoded dicts too."""
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    return json.loads(value) if isinstance(value, str) else value


def _read_metadata(data_dir: Path) -> dict[str, Any] | None:
    meta_path = data_dir / "metadata.json"
    if not meta_path.is_file():
        return None
    try:
        return json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(meta_path, f"not valid JSON: {e}") from e


def _box_shape(meta: dict, key: str, source) -> tuple[int, ...] | None:
    """Shape of the Box space serialized under metadata[key], None if absent."""
    if key not in meta:
        return None
    try:
        space = _json_field(meta[key])
    except json.JSONDecodeError as e:
        raise DatasetError(source, f"metadata field {key!r} is not valid JSON: {e}", field=key) from e
    if not isinstance(space, dict) or space.get("type") != "Box":
        kind = space.get("type") if isinstance(space, dict) else type(space).__name__
        raise DatasetError(source, f"metadata field {key!r} is a {kind} space; only Box (flat "
                                   f"vector) spaces are supported", field=key)
    return tuple(int(s) for s in space["shape"])


def _env_from_spec(meta: dict) -> str | None:
    """metadata['env_spec'].id (e.g. 'Hopper-v5') if it is a known env, else None.

    The gym id itself is returned (the validator maps it to the sizes), so errors name it.
    """
    try:
        spec = _json_field(meta.get("env_spec"))
        env_id = spec.get("id") if isinstance(spec, dict) else None
        if env_id:
            normalize_env(env_id)
        return env_id or None
    except (ValueError, AttributeError):
        return None


def _read_episodes(f: h5py.File, h5_path: Path) -> list[dict[str, np.ndarray]]:
    """All episode groups, in numeric order (episode_2 before episode_10), shape-checked."""
    numbered = {int(m.group(1)): name for name in f.keys() if (m := _EPISODE_RE.fullmatch(name))}
    order = sorted(numbered)
    if not order:
        raise DatasetError(h5_path, f"empty dataset: no 'episode_<i>' groups (found: "
                                    f"{', '.join(sorted(f.keys())) or 'nothing'})", field="episodes")
    if order != list(range(len(order))):
        gap = next(i for i, k in enumerate(order) if i != k)
        raise DatasetError(h5_path, f"episode groups are not numbered 0..{len(order) - 1}: "
                                    f"'episode_{gap}' is missing", field=f"episode_{gap}")
    episodes = []
    for index in order:
        name = numbered[index]
        group = f[name]
        ep = {}
        for key in _EPISODE_KEYS:
            if key not in group:
                raise DatasetError(h5_path, f"{name}: missing {key!r}; it has: "
                                            f"{', '.join(sorted(group.keys()))}", field=key)
            if not isinstance(group[key], h5py.Dataset):
                raise DatasetError(h5_path, f"{name}/{key} is a group (a Dict or Tuple space); only "
                                            f"flat Box spaces are supported", field=key)
            ep[key] = group[key][()]
        steps = int(np.shape(ep["rewards"])[0]) if np.ndim(ep["rewards"]) else -1
        if np.ndim(ep["observations"]) != 2 or np.shape(ep["observations"])[0] != steps + 1:
            raise DatasetError(h5_path, f"{name}/observations has shape {np.shape(ep['observations'])}"
                                        f"; expected [T+1, obs_dim] with T = len(rewards) = {steps}",
                               field="observations")
        for key in ("actions", "terminations", "truncations"):
            if np.ndim(ep[key]) == 0 or np.shape(ep[key])[0] != steps:
                raise DatasetError(h5_path, f"{name}/{key} has shape {np.shape(ep[key])}; expected "
                                            f"{steps} rows like rewards", field=key)
        if episodes and ep["observations"].shape[1:] != episodes[0]["observations"].shape[1:]:
            raise DatasetError(h5_path, f"{name}/observations has obs_dim "
                                        f"{ep['observations'].shape[1]}, episode_0 has "
                                        f"{episodes[0]['observations'].shape[1]}", field="observations")
        episodes.append(ep)
    return episodes


def load_minari(path_or_id, *, env: str | None = None,
                expected_dims: tuple[int, int] | None = None,
                action_tol: float | None = ACTION_TOL) -> Dataset:
    """Load a Minari (hdf5 format) dataset from disk into a numpy `Dataset`.

    path_or_id: a Minari dataset directory or an id like 'mujoco/hopper/medium-v0' (see
        `resolve_minari`).
    env / expected_dims: sizes to check; when neither is given and metadata's env_spec names a
        known env (hopper, halfcheetah, walker2d), that env's sizes are checked.
    action_tol: see `cac_jax.data.validate`.

    Each episode of T steps gives T rows: observations = obs[:-1], next_observations = obs[1:],
    terminals = terminations, timeouts = truncations, episode_ids = its rank among the non-empty
    episodes (episodes with T = 0 contribute no rows). N = sum of T.

    Raises FileNotFoundError (not on disk) or DatasetError (layout, metadata mismatch, values).
    """
    data_dir = resolve_minari(path_or_id)
    h5_path = data_dir / "main_data.hdf5"
    meta = _read_metadata(data_dir)
    meta_source = data_dir / "metadata.json"
    fmt = (meta or {}).get("data_format", "hdf5")
    if fmt != "hdf5":
        raise DatasetError(meta_source, f"data_format is {fmt!r}; only Minari's 'hdf5' format is "
                                        f"supported", field="data_format")
    if not h5_path.is_file():
        raise DatasetError(data_dir, "main_data.hdf5 is missing", field="main_data.hdf5")

    with open_hdf5(h5_path) as f:
        if meta is None:  # Minari < 0.5 kept the metadata as file attributes
            meta = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
            meta_source = h5_path
        episodes = _read_episodes(f, h5_path)

    steps = [int(ep["rewards"].shape[0]) for ep in episodes]
    for key, found in (("total_episodes", len(episodes)), ("total_steps", sum(steps))):
        if key in meta and int(meta[key]) != found:
            raise DatasetError(meta_source, f"metadata says {key}={int(meta[key])} but "
                                            f"main_data.hdf5 holds {found}", field=key)
    obs_dim = episodes[0]["observations"].shape[1]
    act_dim = int(np.shape(episodes[0]["actions"])[1]) if np.ndim(episodes[0]["actions"]) == 2 else None
    for key, dim in (("observation_space", obs_dim), ("action_space", act_dim)):
        shape = _box_shape(meta, key, meta_source)
        if shape is not None and dim is not None and shape != (dim,):
            raise DatasetError(meta_source, f"metadata {key} has shape {list(shape)} but the episodes "
                                            f"have {dim} columns", field=key)

    if env is None and expected_dims is None:
        env = _env_from_spec(meta)
    kept = [ep for ep, t in zip(episodes, steps) if t > 0]
    if not kept:
        raise DatasetError(h5_path, "empty dataset (every episode has 0 steps)", field="rewards")

    def cat(key, rows=slice(None)):
        return np.concatenate([ep[key][rows] for ep in kept])

    arrays = {
        "observations": cat("observations", slice(None, -1)),
        "next_observations": cat("observations", slice(1, None)),
        "actions": cat("actions"),
        "rewards": cat("rewards"),
        "terminals": cat("terminations"),
        "timeouts": cat("truncations"),
    }
    validate_arrays(arrays, h5_path, env=env, expected_dims=expected_dims, action_tol=action_tol)
    ids = np.repeat(np.arange(len(kept), dtype=np.int32), [ep["rewards"].shape[0] for ep in kept])
    return make_dataset(arrays["observations"], arrays["actions"], arrays["rewards"],
                        arrays["next_observations"], arrays["terminals"], arrays["timeouts"], ids,
                        clip_actions=action_tol is not None)
