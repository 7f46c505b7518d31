"""The project's dataset names: 3 envs x 5 kinds, '<env>-<kind>' like D4RL's (without '-v2').

E.g. 'hopper-medium', 'halfcheetah-medium-replay', 'walker2d-medium-expert'. Plain Python (no numpy,
no JAX), so that the generator's command line and its rollout worker processes can read the names
without importing the loaders.
"""
from __future__ import annotations

ENVS: tuple[str, ...] = ("hopper", "halfcheetah", "walker2d")
KINDS: tuple[str, ...] = ("random", "medium", "expert", "medium-replay", "medium-expert")
DATASET_NAMES: tuple[str, ...] = tuple(f"{env}-{kind}" for env in ENVS for kind in KINDS)
ENV_OF_DATASET: dict[str, str] = {f"{env}-{kind}": env for env in ENVS for kind in KINDS}


def env_of(name: str) -> str:
    """The env of a project dataset name: 'walker2d-medium-replay' -> 'walker2d'."""
    try:
        return ENV_OF_DATASET[name]
    except KeyError:
        raise ValueError(f"unknown dataset {name!r}; known: {', '.join(DATASET_NAMES)}") from None


def kind_of(name: str) -> str:
    """The kind of a project dataset name: 'walker2d-medium-replay' -> 'medium-replay'."""
    return name[len(env_of(name)) + 1:]
