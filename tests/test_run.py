"""cac_jax.training.run: a run is built in one place and reloaded from its directory exactly as trained."""
import os
import re

import jax
import numpy as np
import pytest

from cac_jax import agents

from cac_jax.training import run as run_lib
from cac_jax.training.checkpoint import Checkpointer
from experiments import train as cli
from synthetic import random_dataset, write_hdf5
from cac_jax.training import rundir

# test_cli.py's COMMON settings and data, one chunk of it: the csac run's two programs are the same
# as there, so within one suite run they come from the persistent compilation cache.
TINY = ["--no-eval", "--seeds", "2", "--steps", "200", "--log-every", "100", "--calib-every", "20",
        "--chunk", "200", "--batch-size", "32", "--set", "hidden=(16, 16)"]


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    data_file = str(write_hdf5(d / "toy.hdf5", random_dataset(num_episodes=30)))
    dirs = {}
    for algo, extra in (("csac", []), ("cql-tuned", ["--set", "critic_hidden=16,16", "--set", "normalize_rewards=True"])):
        dirs[algo] = str(d / algo)
        assert cli.main(["--env", data_file, "--algo", algo, "--run-dir", dirs[algo], *TINY, *extra]) == 0
    return data_file, dirs


def test_build_run_normalises_with_training_statistics_and_scales_rewards():
    ds = random_dataset(num_episodes=30)
    cfg = agents.get_config("cql-tuned", normalize_rewards=True)
    built = run_lib.build_run("cql-tuned", cfg, ds, calib_ratio=0.2, split_seed=1)
    obs = np.asarray(built.data.train.observations, np.float64)
    np.testing.assert_allclose(obs.mean(0), 0.0, atol=1e-4)  # standardised by its own statistics
    assert built.data.calib.size > 0 and built.data.train.size + built.data.calib.size == ds.size
    returns = np.bincount(np.unique(np.asarray(built.data.train.episode_ids), return_inverse=True)[1],
                          weights=np.asarray(built.data.train.rewards, np.float64))
    np.testing.assert_allclose(returns.max() - returns.min(), 1000.0, rtol=1e-4)  # 1000 / return range


def test_reload_restores_the_trained_state_and_the_same_data(toy):
    data_file, dirs = toy
    reloaded = run_lib.reload_run(dirs["csac"])
    assert reloaded.step == 200
    ckpt = Checkpointer(rundir.paths(dirs["csac"]).checkpoints)
    raw = ckpt._manager.restore(200)
    ckpt.close()
    # the raw restore is a nested dict: match leaves by their path names, not by order
    def by_path(tree):
        return {tuple(re.findall(r"[A-Za-z_0-9]+", jax.tree_util.keystr(path))): leaf
                for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}
    got, want = by_path(reloaded.state), by_path(raw)
    assert set(got) == set(want) and len(got) > 10
    for name in got:
        np.testing.assert_array_equal(np.asarray(got[name]), np.asarray(want[name]), err_msg=str(name))
    saved = np.load(os.path.join(dirs["csac"], "obs_normalization.npz"))
    np.testing.assert_array_equal(reloaded.run.obs_stats.mean, saved["mean"])


def test_theorem4_runs_on_two_trained_runs_in_return_units(toy):
    from cac_jax.coverage.theorem4 import theorem4_fraction
    out = theorem4_fraction(toy[1]["csac"], toy[1]["cql-tuned"])
    # by hand: seed 0's first critic of each run in a float64 numpy forward pass (test_rebrac's
    # np_mlp), on each run's own calibration rows (cql-tuned's are normalised, csac's raw), Q-values
    # divided by each run's reward scale; L = Q1_csac - q_alpha against Q1_cql
    from test_rebrac import np_mlp
    q = {}
    for algo in ("csac", "cql-tuned"):
        reloaded = run_lib.reload_run(toy[1][algo])
        agent_state = jax.tree.map(lambda x: np.asarray(x)[0], reloaded.state.agent)  # seed 0
        q1_params = jax.tree.map(lambda x: x[0], agent_state.critic.params)  # the first critic
        rows = reloaded.run.data.calib
        layer_norm = any(k.startswith("LayerNorm") for k in q1_params["params"])
        x = np.concatenate([rows.observations, rows.actions], -1)
        q[algo] = np_mlp(q1_params, x, layer_norm)[:, 0] / reloaded.run.reward_scale
        if algo == "csac":
            q_alpha, scale = float(agent_state.q_alpha), reloaded.run.reward_scale
    lower = q["csac"] - q_alpha / scale
    assert out["points"] == lower.size and out["q_alpha"] == q_alpha
    assert out["fraction"] == pytest.approx(np.mean(lower >= q["cql-tuned"]), abs=1.0 / lower.size)
    np.testing.assert_allclose([out["mean_lower_bound"], out["mean_q_cql"], out["median_gap"]],
                               [lower.mean(), q["cql-tuned"].mean(), np.median(lower - q["cql-tuned"])], rtol=1e-4,
                               atol=1e-4)


def test_a_run_directory_with_old_field_names_reloads_and_resumes(toy, tmp_path):
    """Run directories written before `alpha` became `miscoverage` record the old name."""
    import json
    import shutil
    _, dirs = toy
    old_dir = shutil.copytree(dirs["csac"], str(tmp_path / "old"))
    path = rundir.paths(old_dir).config
    with open(path) as f:
        current = json.load(f)
    old = json.loads(json.dumps(current))
    old["algo_config"]["alpha"] = old["algo_config"].pop("miscoverage")
    with open(path, "w") as f:
        json.dump(old, f)
    a, b = run_lib.reload_run(dirs["csac"]), run_lib.reload_run(old_dir)
    assert b.run.config == a.run.config and b.step == a.step
    for x, y in zip(jax.tree.leaves(a.state), jax.tree.leaves(b.state)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    cli.check_resume_config(old_dir, current)  # --resume with today's names accepts the old directory
    current["algo_config"]["miscoverage"] = 0.2
    with pytest.raises(ValueError, match="'algo_config' differs"):
        cli.check_resume_config(old_dir, current)
