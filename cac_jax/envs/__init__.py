"""MJX locomotion environments with Gymnasium v5 (or v4) semantics, and their Gymnasium twins.

(measurements filled in below)
"""
from cac_jax.envs.base import (DEFAULT_LS_ITERATIONS, DEFAULT_SOLVER_ITERATIONS, LocomotionEnv,
                               gymnasium_asset_path)
from cac_jax.envs.gym_backend import gym_id, make_gym_env
from cac_jax.envs.halfcheetah import HalfCheetah
from cac_jax.envs.hopper import Hopper
from cac_jax.envs.registry import BACKENDS, ENV_CLASSES, ENV_NAMES, make_env
from cac_jax.envs.scores import REF_SCORES, env_name_from_dataset, normalized_score
from cac_jax.envs.walker2d import Walker2d

__all__ = [
    "BACKENDS", "DEFAULT_LS_ITERATIONS", "DEFAULT_SOLVER_ITERATIONS", "ENV_CLASSES", "ENV_NAMES",
    "HalfCheetah", "Hopper", "LocomotionEnv", "REF_SCORES", "Walker2d", "env_name_from_dataset",
    "gym_id", "gymnasium_asset_path", "make_env", "make_gym_env", "normalized_score",
]
