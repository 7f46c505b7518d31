"""A frozen agent and the data it was trained and calibrated on: reloaded from a run directory of
`experiments.train`, or trained in-process on a tiny random-action hopper dataset (CPU)."""
from __future__ import annotations

import json
import os
from typing import NamedTuple, Optional

import jax
import numpy as np


class RunArtifacts(NamedTuple):
    """A frozen agent and its data. data: OfflineData as the agent sees it (normalised); stats: the
    observation normalisation (ObsStats); state: one seed's agent state; env_name: e.g. "hopper" or
    None; dataset_file: the hdf5 path (for qpos/qvel starts) or None; qpos/qvel: per-row arrays of
    the calibration split when known (tiny runs), else None; reward_scale: the factor the run's
    rewards (and so its Q-values) were multiplied by (1.0 when none)."""

    agent: object
    state: object
    data: object
    stats: object
    env_name: Optional[str]
    dataset_file: Optional[str]
    calib_qpos: Optional[np.ndarray]
    calib_qvel: Optional[np.ndarray]
    description: str
    reward_scale: float = 1.0


def load_run(run_dir: str, seed_index: int = 0, env_name: Optional[str] = None) -> RunArtifacts:
    """A run directory of `experiments.train`: config.json, obs_normalization.npz, checkpoints/.
    Rebuilds the run with `cac_jax.run.reload_run` (same split, normalisation and reward scale as in
    training) and restores the newest readable checkpoint.
    env_name: the environment of (c) when the dataset name does not say it (a file path)."""
    from cac_jax.data import load_dataset, split_by_episode
    from cac_jax.data.names import ENV_OF_DATASET
    from cac_jax.data.paths import dataset_path
    from cac_jax.run import reload_run

    with open(os.path.join(run_dir, "config.json")) as f:
        config = json.load(f)
    algo = config["algo"]
    full = load_dataset(config["env"])
    reloaded = reload_run(run_dir, dataset=full)
    agent, data, stats_, step = reloaded.run.agent, reloaded.run.data, reloaded.run.obs_stats, reloaded.step
    # the calibration split's file rows: the same split of a dataset whose observations are row numbers
    numbered = full._replace(observations=np.arange(full.size, dtype=np.float64)[:, None])
    calib_rows = np.asarray(split_by_episode(numbered, calib_ratio=config["calib_ratio"],
                                             seed=config["split_seed"]).calib.observations[:, 0]).astype(np.int64)
    state = jax.tree.map(lambda x: x[seed_index], reloaded.state.agent)
    env_name = env_name or ENV_OF_DATASET.get(config["env"]) or config.get("eval_env")
    file = str(dataset_path(config["env"])) if config["env"] in ENV_OF_DATASET else (
        config["env"] if str(config["env"]).endswith((".hdf5", ".h5")) else None)
    qpos = qvel = None
    if file is not None and os.path.exists(file):
        import h5py
        with h5py.File(file, "r") as f:
            # rows align with the loaded dataset only if the loader kept every row
            if "infos/qpos" in f and "infos/qvel" in f and f["infos/qpos"].shape[0] == full.size:
                qpos = np.asarray(f["infos/qpos"][()], np.float32)[calib_rows]
                qvel = np.asarray(f["infos/qvel"][()], np.float32)[calib_rows]
    return RunArtifacts(agent, state, data, stats_, env_name, file, qpos, qvel,
                        f"run {run_dir} ({algo}, {config['env']}, seed index {seed_index}, update {step})",
                        reloaded.run.reward_scale)


def random_hopper_dataset(num_episodes: int = 60, max_steps: int = 200, seed: int = 0, env_name: str = "hopper"):
    """A tiny offline dataset from uniformly random actions in Gymnasium (C MuJoCo, CPU), with the
    qpos/qvel of every row (to restart the simulator there). Returns (Dataset, qpos [N, nq], qvel [N, nv])."""
    from cac_jax.data import make_dataset
    from cac_jax.envs import make_gym_env
    env = make_gym_env(env_name, max_episode_steps=max_steps)
    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ("obs", "act", "rew", "next", "term", "timeout", "ep", "qpos", "qvel")}
    for ep in range(num_episodes):
        obs, _ = env.reset(seed=seed * 100_000 + ep)
        for _ in range(max_steps):
            data = env.unwrapped.data
            cols["qpos"].append(data.qpos.copy())
            cols["qvel"].append(data.qvel.copy())
            act = rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)
            next_obs, rew, term, trunc, _ = env.step(act)
            for k, v in zip(("obs", "act", "rew", "next", "term", "timeout", "ep"),
                            (obs, act, rew, next_obs, term, trunc and not term, ep)):
                cols[k].append(v)
            obs = next_obs
            if term or trunc:
                break
    env.close()
    ds = make_dataset(np.array(cols["obs"]), np.array(cols["act"]), np.array(cols["rew"]), np.array(cols["next"]),
                      np.array(cols["term"]), np.array(cols["timeout"]), np.array(cols["ep"]))
    return ds, np.array(cols["qpos"], np.float32), np.array(cols["qvel"], np.float32)


def tiny_run(steps: int = 1000, seed: int = 0, algo: str = "csac-group", hidden=(32, 32)) -> RunArtifacts:
    """Train a tiny agent in-process on `random_hopper_dataset` (CPU, about a minute)."""
    from cac_jax import agents, normalization
    from cac_jax.data import take_rows
    from cac_jax.train import TrainConfig, make_train
    from cac_jax.types import OfflineData

    ds, qpos, qvel = random_hopper_dataset(seed=seed)
    # hold out 30% of the episodes, by episode, keeping row order (as split_by_episode does), so
    # the qpos/qvel rows of the calibration split are known
    ids = np.asarray(ds.episode_ids)
    calib_eps = np.random.default_rng(seed).permutation(ids.max() + 1)[: int(0.3 * (ids.max() + 1))]
    in_calib = np.isin(ids, calib_eps)
    data = OfflineData(take_rows(ds, ~in_calib), take_rows(ds, in_calib))
    stats_ = normalization.fit(data.train)
    data = normalization.normalise(data, stats_)
    cfg = agents.get_config(algo, hidden=tuple(hidden))
    agent = agents.make_agent(algo, data.train.obs_dim, data.train.act_dim, config=cfg, train_data=data.train)
    train = jax.jit(make_train(agent, TrainConfig(steps=steps, batch_size=64, calib_every=50, log_every=steps)))
    run_state, _ = train(jax.random.PRNGKey(seed), jax.device_put(data))
    return RunArtifacts(agent, run_state.agent, data, stats_, "hopper", None, qpos[in_calib], qvel[in_calib],
                        f"tiny in-process run ({algo}, hidden={tuple(hidden)}, {steps} updates, random-action hopper "
                        f"data: {data.train.size} train / {data.calib.size} calibration transitions)")
