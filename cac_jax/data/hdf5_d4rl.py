"""D4RL's hdf5 layout: the atomic writer, the loader and the metadata reader.

Layout (what D4RL's `hopper-medium-v2.hdf5` and friends contain, and what the project writes):

    observations       [N, obs_dim] float32
    actions            [N, act_dim] float32
    rewards            [N]          float32
    next_observations  [N, obs_dim] float32   (absent in D4RL v0-style files)
    terminals          [N]          bool      true termination: no bootstrap
    timeouts           [N]          bool      time-limit cut: bootstrap through it
    infos/qpos, infos/qvel, infos/* [N, ...]  optional, stored with the dtype given
    metadata/                       group: the dataset card's fields (see `write_d4rl_hdf5`)

Episodes are not stored explicitly: an episode ends at every row with terminals | timeouts.
"""
from __future__ import annotations

import contextlib
import json
import os
import secrets
import warnings
from pathlib import Path
from typing import Any, Mapping

import h5py
import numpy as np

from cac_jax.data.build import episode_ids_from_flags, make_dataset, renumber_episodes
from cac_jax.data.validate import (ACTION_TOL, FLAG_KEYS, DatasetError, open_hdf5,
                                   validate_arrays)
from cac_jax.io import DiskFull, free_bytes, is_disk_full
from cac_jax.types import Dataset

MAIN_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
_FLOAT32_KEYS = ("observations", "actions", "rewards", "next_observations")
_JSON_FIELDS_ATTR = "_json_fields"  # names of metadata attrs that hold JSON text


# ----------------------------------------------------------------------------------------- writer

def _flatten_arrays(arrays: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Accept either {'infos/qpos': x} or {'infos': {'qpos': x}}; return flat 'a/b' keys."""
    flat: dict[str, np.ndarray] = {}
    for key, value in arrays.items():
        if isinstance(value, Mapping):
            for sub, arr in _flatten_arrays(value).items():
                flat[f"{key}/{sub}"] = np.asarray(arr)
        else:
            flat[key] = np.asarray(value)
    return flat


def _json_default(value):
    """JSON for the numpy / pathlib values a card may contain."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"metadata value of type {type(value).__name__} is not JSON-serializable")


def _write_arrays(f: h5py.File, flat: Mapping[str, np.ndarray], compression: str | None) -> None:
    for key, value in flat.items():
        if key in _FLOAT32_KEYS:
            value = value.astype(np.float32, copy=False)
        elif key in FLAG_KEYS:
            value = value != 0
        f.create_dataset(key, data=value, compression=compression)


def _write_metadata(f: h5py.File, metadata: Mapping[str, Any]) -> None:
    """Card fields into the `metadata/` group.

    str / bool / int / float (and numpy scalars) -> attributes as they are; numpy arrays -> small
    datasets; everything else (dicts, lists, tuples, None) -> JSON text attributes, listed in the
    attribute '_json_fields' so `read_d4rl_metadata` decodes exactly those and no plain string that
    happens to look like JSON.
    """
    group = f.create_group("metadata")
    json_fields = []
    for key, value in metadata.items():
        if key == _JSON_FIELDS_ATTR:
            raise ValueError(f"metadata key {_JSON_FIELDS_ATTR!r} is reserved")
        if isinstance(value, np.ndarray):
            group.create_dataset(key, data=value)
        elif isinstance(value, (str, bool, int, float, np.generic)):
            group.attrs[key] = value
        else:
            group.attrs[key] = json.dumps(value, default=_json_default, sort_keys=True)
            json_fields.append(key)
    if json_fields:
        group.attrs[_JSON_FIELDS_ATTR] = json.dumps(json_fields)


def _fsync_path(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_d4rl_hdf5(path, arrays: Mapping[str, Any], metadata: Mapping[str, Any] | None = None, *,
                    compression: str | None = None,
                    action_tol: float | None = ACTION_TOL) -> Path:
    """Write `arrays` in D4RL's layout at `path`, atomically. Returns the path.

    arrays: 'observations' [N, obs_dim], 'actions' [N, act_dim], 'rewards' [N], 'terminals' [N],
        'timeouts' [N] (required), 'next_observations' [N, obs_dim] (optional but recommended:
        without it the loader drops rows, see `load_d4rl_hdf5`), and any 'infos/<name>' [N, ...]
        (e.g. 'infos/qpos', 'infos/qvel'; a nested {'infos': {...}} dict works too). Floats are
        stored as float32, flags as bool, infos with the dtype given. Other keys raise ValueError.
    metadata: the dataset card, written to the `metadata/` group (see `_write_metadata`).
    compression: h5py compression for the arrays (None, like D4RL's files, reads fastest).
    action_tol: passed to the validator; the arrays are validated before anything is written, so
        the writer never produces a file that the loader would reject.

    Atomic: the file is written under a temporary name in the same directory, fsynced, then moved
    over `path` with `os.replace` (and the directory fsynced). A crash or exception at any point
    leaves either the old file or no file under `path`, never a partial one; the temporary file is
    removed on error (a hard kill may leave a '.<name>.*.tmp' file, never the final name). A full
    disk raises `cac_jax.io.DiskFull`: one line naming `path`, about the bytes the arrays need and
    the bytes free.
    """
    path = Path(path)
    flat = _flatten_arrays(arrays)
    unknown = [k for k in flat if k not in MAIN_KEYS and not k.startswith("infos/")]
    if unknown:
        raise ValueError(f"{path}: keys {unknown} are not part of D4RL's layout (allowed: "
                         f"{', '.join(MAIN_KEYS)}, infos/<name>)")
    validate_arrays(flat, path, action_tol=action_tol)

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
    try:
        # mode 'x' refuses to clobber; permissions follow the umask like any other new file.
        with h5py.File(tmp, "x") as f:
            _write_arrays(f, flat, compression)
            _write_metadata(f, metadata or {})
        _fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(err, Exception) and is_disk_full(err):  # one line, not HDF5's page of detail
            needed = sum(np.asarray(v).nbytes for v in flat.values())
            raise DiskFull(path, needed, free_bytes(path.parent), what="the dataset", about=True) from None
        raise
    _fsync_path(path.parent, directory=True)
    return path


# ----------------------------------------------------------------------------------------- reader

def _decode(value):
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.dtype.kind in "OS":
        return [v.decode("utf-8") if isinstance(v, bytes) else v for v in value.tolist()]
    if isinstance(value, np.generic):
        return value.item()
    return value


def read_d4rl_metadata(path) -> dict[str, Any]:
    """The `metadata/` group of a D4RL-layout file as a dict ({} if the file has none).

    Attributes come back as Python scalars / str (JSON ones decoded), datasets as numpy arrays or
    scalars, keyed by their path inside the group (real D4RL files nest e.g. 'policy/fc0/weight').
    """
    path = Path(path)
    with open_hdf5(path) as f:
        if "metadata" not in f:
            return {}
        group = f["metadata"]
        json_fields = set(json.loads(_decode(group.attrs.get(_JSON_FIELDS_ATTR, "[]"))))
        out: dict[str, Any] = {}
        for key, value in group.attrs.items():
            if key == _JSON_FIELDS_ATTR:
                continue
            value = _decode(value)
            out[key] = json.loads(value) if key in json_fields else value

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out[name] = _decode(obj[()])

        group.visititems(visit)
    return out


def _file_keys(f: h5py.File) -> list[str]:
    """Names of all datasets outside `metadata/`, for error messages."""
    names: list[str] = []
    f.visititems(lambda name, obj: names.append(name)
                 if isinstance(obj, h5py.Dataset) and not name.startswith("metadata/") else None)
    return sorted(names)


def _rebuild_next_observations(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """For files without next_observations: fill it in and return the mask [N] of rows to keep.

    Within an episode next_observations[i] = observations[i+1]. The last row of an episode has no
    recorded successor:
      - if it is a terminal, it is kept (dropping it would delete every termination signal, which
        hopper and walker2d critics need) with next_observations = its own observation as a
        placeholder; the Bellman target multiplies that term by (1 - terminal) = 0, so it is unused;
      - otherwise (a timeout, or the trailing partial episode) it is dropped, because the critic
        would bootstrap from the missing state.
    """
    obs, term = arrays["observations"], arrays["terminals"] != 0
    ids = episode_ids_from_flags(term, arrays["timeouts"])
    last = np.ones(ids.shape[0], dtype=bool)
    last[:-1] = ids[1:] != ids[:-1]
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]
    next_obs[last] = obs[last]
    arrays["next_observations"] = next_obs
    return ~last | term


def load_d4rl_hdf5(path, *, env: str | None = None, expected_dims: tuple[int, int] | None = None,
                   action_tol: float | None = ACTION_TOL) -> Dataset:
    """Load a D4RL-layout hdf5 file (real D4RL or the project's own) into a numpy `Dataset`.

    path: the .hdf5 file.
    env / expected_dims: if given (e.g. env='hopper' or expected_dims=(11, 3)), observation and
        action sizes are checked against them.
    action_tol: see `cac_jax.data.validate` (beyond it -> DatasetError; within it -> clipped).

    Returns a Dataset with leading axis N (N_file, or fewer, see below); episode ids 0..E-1 from
    terminals | timeouts (a trailing partial episode counts as one).

    Files without `next_observations` (D4RL v0/v1 style) get it rebuilt from the next row of the
    same episode; the last row of each episode is dropped unless it is a terminal (details in
    `_rebuild_next_observations`). Such files must have `timeouts`, else episode boundaries at the
    time limit are unknown and the rebuilt transitions would cross them (DatasetError). Files with
    next_observations but no timeouts load with timeouts = 0 and a warning.

    Raises FileNotFoundError (no file) or DatasetError (unreadable file, missing keys, bad shapes,
    NaN/inf, actions out of range, ... see `validate_arrays`).
    """
    path = Path(path)
    with open_hdf5(path) as f:
        present = _file_keys(f)
        missing = [k for k in ("observations", "actions", "rewards", "terminals") if k not in present]
        if not missing and "timeouts" not in present and "next_observations" not in present:
            missing = ["timeouts"]
            why = " (needed to rebuild next_observations, which the file also lacks)"
        else:
            why = ""
        if missing:
            raise DatasetError(path, f"missing key(s) {', '.join(map(repr, missing))}{why}; the file "
                                     f"has: {', '.join(present) or '(no datasets)'}", field=missing[0])
        arrays = {k: f[k][()] for k in MAIN_KEYS if k in present}

    # Some converters store per-step scalars as [N, 1].
    for key in ("rewards", "terminals", "timeouts"):
        if key in arrays and arrays[key].ndim == 2 and arrays[key].shape[1] == 1:
            arrays[key] = arrays[key][:, 0]
    if "timeouts" not in arrays:
        warnings.warn(f"{path}: no 'timeouts' key; treating every step as non-timeout (episode ids "
                      f"then split only at terminals)", stacklevel=2)
        arrays["timeouts"] = np.zeros(np.shape(arrays["terminals"]), dtype=bool)

    validate_arrays(arrays, path, env=env, expected_dims=expected_dims, action_tol=action_tol)

    if "next_observations" in arrays:
        keep = None
    else:
        keep = _rebuild_next_observations(arrays)
        if not keep.any():
            raise DatasetError(path, "no transitions left after rebuilding next_observations (every "
                                     "episode is a single non-terminal row)", field="next_observations")

    ids = episode_ids_from_flags(arrays["terminals"], arrays["timeouts"])
    if keep is not None:
        arrays = {k: v[keep] for k, v in arrays.items()}
        ids = renumber_episodes(ids[keep])
    return make_dataset(arrays["observations"], arrays["actions"], arrays["rewards"],
                        arrays["next_observations"], arrays["terminals"], arrays["timeouts"], ids,
                        clip_actions=action_tol is not None)
