"""`make_env`: one factory for the MJX envs and their Gymnasium counterparts."""
from __future__ import annotations

from cac_jax.envs.base import LocomotionEnv
from cac_jax.envs.gym_backend import make_gym_env
from cac_jax.envs.halfcheetah import HalfCheetah
from cac_jax.envs.hopper import Hopper
from cac_jax.envs.walker2d import Walker2d

ENV_CLASSES: dict[str, type[LocomotionEnv]] = {
    "hopper": Hopper,
    "halfcheetah": HalfCheetah,
    "walker2d": Walker2d,
}
ENV_NAMES: tuple[str, ...] = tuple(sorted(ENV_CLASSES))
BACKENDS = ("mjx", "gym")


def make_env(name: str, version: str = "v5", backend: str = "mjx", **options):
    """Make an environment by name.

    name: one of ENV_NAMES ("halfcheetah", "hopper", "walker2d").
    version: "v5" (default) or "v4" Gymnasium semantics.
    backend: "mjx" -> a `brax.envs.base.Env` (`LocomotionEnv`, jit/vmap-able);
             "gym" -> `gymnasium.make("<Name>-<version>")` (C MuJoCo on the CPU).
    options: constructor keywords. MJX: `solver_iterations`, `ls_iterations`,
             `exclude_current_positions_from_observation`, `xml_file` and Gymnasium's reward /
             termination / reset-noise keywords. Gym: Gymnasium's keywords and
             `max_episode_steps`.
    """
    if name not in ENV_CLASSES:
        raise ValueError(f"unknown env {name!r}; known envs: {list(ENV_NAMES)}")
    if backend == "mjx":
        return ENV_CLASSES[name](version, **options)
    if backend == "gym":
        return make_gym_env(name, version, **options)
    raise ValueError(f"unknown backend {backend!r}; known backends: {list(BACKENDS)}")
