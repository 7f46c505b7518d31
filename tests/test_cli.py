"""The training driver end to end: a tiny run, bit-identical resume in a fresh process, clear
errors before compiling, and a NaN that stops the run while keeping the last good checkpoint."""
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cac_jax import agents
from cac_jax.checkpoint import Checkpointer
from experiments import train as cli
from synthetic import random_dataset, write_hdf5

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMON = ["--no-eval", "--seeds", "2", "--steps", "400", "--log-every", "100", "--calib-every", "20",
          "--chunk", "200", "--batch-size", "32", "--set", "hidden=(16, 16)"]


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory):
    return str(write_hdf5(tmp_path_factory.mktemp("data") / "toy.hdf5", random_dataset(num_episodes=30)))


def run_cli(args):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-m", "experiments.train", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    return proc


def final_state(run_dir):
    ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"))
    step = ckpt.latest_step()
    restored = ckpt._manager.restore(step)  # raw pytree, no template needed
    ckpt.close()
    return step, restored


def test_resume_is_bit_identical(dataset_file, tmp_path):
    straight, split = str(tmp_path / "straight"), str(tmp_path / "split")
    p = run_cli(["--env", dataset_file, "--run-dir", straight, *COMMON])
    assert p.returncode == 0, p.stderr
    p = run_cli(["--env", dataset_file, "--run-dir", split, *COMMON, "--stop-after-chunks", "1"])
    assert p.returncode == 0, p.stderr
    assert final_state(split)[0] == 200
    p = run_cli(["--env", dataset_file, "--run-dir", split, *COMMON, "--resume"])
    assert p.returncode == 0, p.stderr
    assert "resuming" in p.stdout
    (s1, a), (s2, b) = final_state(straight), final_state(split)
    assert s1 == s2 == 400
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) > 0
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # the metric log of the resumed run is the straight run's, row for row
    with open(os.path.join(straight, "metrics.csv")) as f1, open(os.path.join(split, "metrics.csv")) as f2:
        assert f1.read() == f2.read()
    for name in ("config.json", "summary.json", "q_alpha.png", "q_mean.png"):
        assert os.path.exists(os.path.join(straight, name)), name


def test_resume_refuses_a_changed_config(dataset_file, tmp_path):
    run_dir = str(tmp_path / "r")
    assert cli.main(["--env", dataset_file, "--run-dir", run_dir, *COMMON, "--stop-after-chunks", "1"]) == 0
    changed = [a if a != "400" else "800" for a in COMMON]
    with pytest.raises(ValueError, match="'train' differs"):
        cli.main(["--env", dataset_file, "--run-dir", run_dir, *changed, "--resume"])


@pytest.mark.parametrize("extra, message", [
    (["--set", "alpha=1.5"], "'alpha' must lie in (0, 1)"),
    (["--batch-size", "100000"], "'batch_size'=100000 exceeds"),
    (["--steps", "-5"], "'steps' must be a positive integer"),
    (["--algo", "nope"], "unknown algorithm 'nope'"),
    (["--set", "alpha=0.01"], "calibration split has"),
])
def test_bad_input_fails_before_compiling_with_a_named_field(dataset_file, tmp_path, capsys, extra, message):
    args = ["--env", dataset_file, "--run-dir", str(tmp_path / "x"), *COMMON, *extra]
    assert cli.main(args) == 2
    assert message in capsys.readouterr().err


def test_unknown_dataset_lists_known_names(capsys, tmp_path):
    assert cli.main(["--env", "hopper-mediumm", "--run-dir", str(tmp_path / "x"), "--no-eval"]) == 2
    err = capsys.readouterr().err
    assert "hopper-mediumm" in err and "hopper-medium" in err


def test_nan_stops_the_run_and_keeps_the_last_good_checkpoint(dataset_file, tmp_path, monkeypatch, capsys):
    real_make = agents.make_agent

    def poisoned(name, obs_dim, act_dim, config=None, **kw):
        agent = real_make(name, obs_dim, act_dim, config=config, **kw)

        def update(state, batch, key):
            state, m = agent.update(state, batch, key)
            # from update 250 on, the loss (and the parameters) become NaN
            bad = state.step >= 250
            m = {**m, "critic_loss": jnp.where(bad, jnp.nan, m["critic_loss"])}
            return state, m

        return agent._replace(update=update)

    monkeypatch.setattr(agents, "make_agent", poisoned)
    run_dir = str(tmp_path / "nan")
    assert cli.main(["--env", dataset_file, "--run-dir", run_dir, *COMMON]) == 3
    assert "non-finite critic_loss" in capsys.readouterr().err
    step, _ = final_state(run_dir)
    assert step == 200


def test_evaluation_in_gymnasium_writes_scores_and_plot(dataset_file, tmp_path, capsys):
    """The toy data has hopper's sizes (11 / 3), so the driver can evaluate in Hopper-v5."""
    run_dir = str(tmp_path / "eval")
    args = ["--env", dataset_file, "--run-dir", run_dir, "--eval-env", "hopper", "--eval-backend", "gym",
            "--eval-episodes", "2", "--seeds", "2", "--steps", "200", "--log-every", "100", "--calib-every", "20",
            "--chunk", "200", "--batch-size", "32", "--set", "hidden=(16, 16)"]
    assert cli.main(args) == 0
    assert "final D4RL-normalised score on hopper" in capsys.readouterr().out
    rows = cli.CsvLog(os.path.join(run_dir, "eval.csv"))
    with open(rows.path) as f:
        lines = f.read().strip().splitlines()
    assert lines[0].startswith("step,seed,return_mean") and len(lines) == 3  # header + 2 seeds
    summary = json.load(open(os.path.join(run_dir, "summary.json")))
    assert len(summary["normalized_score_per_seed"]) == 2
    assert summary["env"] == "hopper" and np.isfinite(summary["normalized_score_mean"])
    assert os.path.exists(os.path.join(run_dir, "eval_score.png"))
