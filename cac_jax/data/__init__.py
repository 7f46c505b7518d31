"""Offline datasets: loaders (D4RL hdf5, Minari, the project's own files), validation, splits.

Everything here is numpy on the host; nothing is compiled. Typical use:

    from cac_jax.data import load_dataset, split_by_episode
    data = split_by_episode(load_dataset("hopper-medium"), calib_ratio=0.1, seed=0)

The dataset generator (behavior-policy rollouts) lives in its own module above agents and envs and
is not imported here; it plugs into `load_dataset` through `set_dataset_maker`.
"""
from cac_jax.data.build import (concatenate, dataset_to_arrays, episode_ids_from_flags,
                                episode_lengths, make_dataset, renumber_episodes, take_rows)
from cac_jax.data.hdf5_d4rl import load_d4rl_hdf5, read_d4rl_metadata, write_d4rl_hdf5
from cac_jax.data.minari import load_minari, local_minari_ids, resolve_minari
from cac_jax.data.paths import cac_data_dir, dataset_path, datasets_dir, minari_datasets_dir
from cac_jax.data.registry import (DATASET_NAMES, ENV_OF_DATASET, ENVS, KINDS, env_of,
                                   load_dataset, set_dataset_maker)
from cac_jax.data.split import min_calib_size, split_by_episode
from cac_jax.data.validate import ACTION_TOL, ENV_DIMS, DatasetError, validate_arrays

__all__ = [
    "ACTION_TOL", "DATASET_NAMES", "ENVS", "ENV_DIMS", "ENV_OF_DATASET", "KINDS", "DatasetError",
    "cac_data_dir", "concatenate", "dataset_path", "dataset_to_arrays",
    "datasets_dir", "env_of", "episode_ids_from_flags", "episode_lengths", "load_d4rl_hdf5",
    "load_dataset", "load_minari", "local_minari_ids", "make_dataset", "min_calib_size",
    "minari_datasets_dir", "read_d4rl_metadata", "renumber_episodes", "resolve_minari",
    "set_dataset_maker", "split_by_episode", "take_rows", "validate_arrays", "write_d4rl_hdf5",
]
