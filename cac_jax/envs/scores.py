"""D4RL reference returns and the normalized score.

normalized = 100 * (return - REF_MIN) / (REF_MAX - REF_MIN), with D4RL's reference returns
(REF_MIN: a random policy, REF_MAX: an expert SAC policy, 1000-step episodes).
"""
from __future__ import annotations

import numpy as np

# (REF_MIN, REF_MAX) per environment, from D4RL's infos.py (locomotion v2 datasets).
REF_SCORES: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
}

# Spellings seen in dataset ids (D4RL, Minari, Gymnasium) mapped to this package's env names.
_ALIASES = {
    "hopper": "hopper",
    "halfcheetah": "halfcheetah",
    "half_cheetah": "halfcheetah",
    "half-cheetah": "halfcheetah",
    "cheetah": "halfcheetah",
    "walker2d": "walker2d",
    "walker": "walker2d",
}


def env_name_from_dataset(dataset_name: str) -> str:
    """The env name of a dataset id: "hopper-medium-replay" -> "hopper",
    "halfcheetah-medium-expert-v2" -> "halfcheetah", "mujoco/walker2d/medium-v0" -> "walker2d",
    "Hopper-v5" -> "hopper". Raises ValueError when no known env name is found."""
    text = dataset_name.lower()
    for part in text.replace("/", " ").split():
        head = part.split("-")[0]
        if head in _ALIASES:
            return _ALIASES[head]
    for alias in sorted(_ALIASES, key=len, reverse=True):  # e.g. "d4rl_half_cheetah"
        if alias in text:
            return _ALIASES[alias]
    raise ValueError(f"cannot tell the environment of dataset {dataset_name!r}; "
                     f"known environments: {sorted(REF_SCORES)}")


def normalized_score(env_name: str, returns):
    """D4RL-normalized score(s) of undiscounted episode return(s).

    env_name: "hopper", "halfcheetah", "walker2d" (or a dataset id such as "hopper-medium").
    returns: a float or an array of any shape. Returns the same shape (float or np.ndarray);
    100 = the expert reference, 0 = the random one.
    """
    if env_name not in REF_SCORES:
        env_name = env_name_from_dataset(env_name)
    low, high = REF_SCORES[env_name]
    score = 100.0 * (np.asarray(returns, dtype=np.float64) - low) / (high - low)
    return float(score) if score.ndim == 0 else score
