"""Adding an agent touches its module and the registry, nothing else: a small conformal agent defined
in this file, registered with `agents.register`, runs through the training CLI, a sweep (a traced
miscoverage axis and the coverage summary) and the coverage tools, by the contract alone
(`cac_jax.types.Agent`: traceable_fields, conformal, loss names, LABELS).

The agent: a linear critic Q(s, a) = w . [s, a] + b regressing on the one-step target
y = r + gamma (1 - d) Q(s', 0) (no gradient through y), scores |Q - y| on held-out rows and the
split-conformal threshold q_hat at `miscoverage`; its policy always plays 0."""
import csv
import dataclasses
import math
import json
import os
import sys
import types
from fractions import Fraction
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cac_jax import agents, conformal

from cac_jax.training import run as run_lib

from cac_jax.training import sharding
from cac_jax.agents import common
from cac_jax.coverage.critics import heldout_scores
from cac_jax.types import Agent, ConformalCritic, Requirements
from synthetic import random_dataset, write_hdf5

NAME = "tiny-linear-conformal"


@dataclasses.dataclass(frozen=True)
class TinyConfig:
    traceable_fields: ClassVar[tuple] = ("miscoverage",)

    gamma: float = 0.9
    critic_lr: float = 1e-2
    miscoverage: float = 0.2

    def validate(self):
        if not 0.0 < self.miscoverage < 1.0:
            raise ValueError(f"{NAME} config field 'miscoverage' must lie in (0, 1), got {self.miscoverage}")
        return self

    def requirements(self) -> Requirements:
        return Requirements(miscoverage=self.miscoverage, normalizes_states=False, normalizes_rewards=False)


class TinyState(NamedTuple):
    critic: common.TrainState
    q_hat: jax.Array
    step: jax.Array


PRESETS = {NAME: TinyConfig()}
LABELS = {NAME: "Tiny linear conformal"}


def q_value(params, obs, act):
    return jnp.concatenate([obs, act], -1) @ params["w"] + params["b"]


def target(cfg, params, rows):
    next_q = q_value(params, rows.next_observations, jnp.zeros_like(rows.actions))
    return jax.lax.stop_gradient(rows.rewards + cfg.gamma * (1.0 - rows.terminals) * next_q)


def make(config=None, obs_dim=None, act_dim=None, *, train_data=None):
    del train_data
    cfg = common.checked(config or TinyConfig())
    opt = common.adam(cfg.critic_lr)

    def init(key):
        params = {"w": 0.1 * jax.random.normal(key, (obs_dim + act_dim,)), "b": jnp.zeros(())}
        return TinyState(common.create(opt, params), jnp.zeros(()), jnp.zeros((), jnp.int32))

    def update(state, batch, key):
        y = target(cfg, state.critic.params, batch)
        loss_fn = lambda p: (common.critic_mse(q_value(p, batch.observations, batch.actions)[None], y), None)
        critic, loss, _ = common.gradient_step(opt, state.critic, loss_fn)
        return state._replace(critic=critic, step=state.step + 1), {"critic_loss": loss}

    def scores(state, rows, key):
        return jnp.abs(q_value(state.critic.params, rows.observations, rows.actions) - target(cfg, state.critic.params, rows))

    def calibrate(state, calib, key):
        q_hat = conformal.conformal_quantile(scores(state, calib, key), cfg.miscoverage)
        return state._replace(q_hat=q_hat), {"q_hat": q_hat}

    def interval(state, obs, act):
        q = q_value(state.critic.params, obs, act)
        return q - state.q_hat, q + state.q_hat

    critic = ConformalCritic(center=lambda state, obs, act: q_value(state.critic.params, obs, act),
                             target=lambda state, rows, key: target(cfg, state.critic.params, rows),
                             scores=scores, interval=interval)
    return Agent(name=NAME, config=cfg, obs_dim=obs_dim, act_dim=act_dim, init=init, update=update,
                 calibrate=calibrate, policy=lambda params, obs, key=None: jnp.zeros(obs.shape[:-1] + (act_dim,)),
                 policy_params=lambda state: state.critic.params, requirements=cfg.requirements(),
                 traceable_fields=TinyConfig.traceable_fields, conformal=critic)


@pytest.fixture(scope="module")
def registered():
    agents.register(NAME, sys.modules[__name__])
    yield NAME
    agents.ALGORITHMS.pop(NAME, None)  # leave the registry as other test files expect it
    agents._REGISTERED.pop(NAME, None)


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory):
    # hopper's dims (obs 11, act 3), so the sweep can evaluate the policy in Gymnasium's hopper
    return str(write_hdf5(tmp_path_factory.mktemp("data") / "toy.hdf5", random_dataset(num_episodes=20)))


def test_the_registry_knows_it(registered):
    assert registered in agents.available()
    assert agents.label(registered) == "Tiny linear conformal"
    assert sharding.sweepable_fields(registered) == ("critic_lr", "miscoverage")
    with pytest.raises(ValueError, match="cannot hold algorithm 'csac'"):
        agents.register("csac", sys.modules[__name__])  # this module has no PRESETS["csac"]
    other = types.ModuleType("other_tiny")
    other.PRESETS, other.make = PRESETS, make
    with pytest.raises(ValueError, match="already registered"):
        agents.register(NAME, other)


def test_it_trains_through_the_cli_and_its_loss_is_checked(registered, dataset_file, tmp_path):
    from experiments import train
    run_dir = tmp_path / "run"
    rc = train.main(["--dataset", dataset_file, "--algo", registered, "--seeds", "2", "--steps", "40",
                     "--log-every", "20", "--calib-every", "10", "--batch-size", "16", "--no-eval",
                     "--run-dir", str(run_dir)])
    assert rc == 0
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 2 and all(np.isfinite(float(r["critic_loss"])) for r in rows)
    # each seed's q_hat logged at update 40 is the exact conformal quantile of its final critic's
    # held-out scores, by hand in float64: |w . [s, a] + b - (r + gamma (1 - d) (w . [s', 0] + b))|
    reloaded = run_lib.reload_run(str(run_dir))
    calib = reloaded.run.data.calib
    x = np.concatenate([calib.observations, calib.actions], -1).astype(np.float64)
    x_next = np.concatenate([calib.next_observations, np.zeros_like(calib.actions)], -1).astype(np.float64)
    k = math.ceil((calib.size + 1) * (1 - Fraction("0.2")))
    for seed in (0, 1):
        w, b = (np.asarray(reloaded.state.agent.critic.params[n][seed], np.float64) for n in ("w", "b"))
        scores = np.sort(np.abs(x @ w + b - (calib.rewards + 0.9 * (1.0 - calib.terminals) * (x_next @ w + b))))
        logged = [float(r["q_hat"]) for r in rows if int(r["seed"]) == seed and int(r["step"]) == 40]
        assert logged == [pytest.approx(scores[k - 1], rel=1e-5)], (seed, logged, scores[k - 1])
    # the divergence check reads the contract's loss names: a non-finite critic_loss stops the run
    with pytest.raises(train.RunDiverged, match="critic_loss"):
        train.check_finite({"critic_loss": np.array([[1.0, np.nan]]), "q_hat": np.zeros((1, 2))}, 40)


def test_a_sweep_traces_its_miscoverage_and_checks_its_coverage(registered, dataset_file, tmp_path):
    from experiments import sweep
    rc = sweep.main(["--dataset", dataset_file, "--algo", registered, "--seeds", "1", "--axis",
                     "miscoverage=0.2,0.4", "--out", str(tmp_path), "--tag", "t", "--eval-env", "hopper",
                     "--eval-backend", "gym", "--eval-episodes", "1", "--steps", "40", "--log-every", "20",
                     "--calib-every", "10", "--batch-size", "16"])
    assert rc == 0
    summary = json.loads((tmp_path / "t" / "summary.json").read_text())
    cov = summary["coverage"]
    # each run's band is [1 - miscoverage, 1 - miscoverage + 1/(n+1)] at its own miscoverage
    assert [round(b[0], 6) for b in cov["band_per_run"]] == [0.8, 0.6]
    # half of the held-out rows calibrate (n), the other half test (m), over S random halvings. For
    # distinct scores a random halving puts the test rows' ranks among the calibration rows uniformly,
    # so the number of test rows at or below the k-th smallest calibration score (k = ceil((n+1)(1-alpha)))
    # is negative hypergeometric: mean m k / (n+1), variance m (n+m+1) k (n+1-k) / ((n+1)^2 (n+2)). A
    # split's coverage X lies in [0, 1]; the mean of S independent splits is within t of k / (n+1) but
    # with probability at most 2 exp(-S t^2 / (2 Var X + 2t/3)) (Bernstein): t is solved for 1e-6
    n, m, splits = cov["n_calibration"], cov["n_test"], cov["splits"]
    for c, alpha in zip(cov["mean_coverage_per_run"], ("0.2", "0.4")):
        k = math.ceil((n + 1) * (1 - Fraction(alpha)))
        var = (n + m + 1) * k * (n + 1 - k) / ((n + 1) ** 2 * (n + 2) * m)
        log_term = math.log(2 / 1e-6)
        t = (2 * log_term / 3 + math.sqrt((2 * log_term / 3) ** 2 + 8 * splits * log_term * var)) / (2 * splits)
        assert abs(c - k / (n + 1)) <= t, (c, k / (n + 1), t)
    with open(tmp_path / "t" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert sorted({float(r["miscoverage"]) for r in rows}) == pytest.approx([0.2, 0.4])


def test_coverage_reads_its_scores_through_the_contract(registered):
    run = run_lib.build_run(registered, None, random_dataset(num_episodes=20, obs_dim=4, act_dim=2), calib_ratio=0.3)
    state = run.agent.init(jax.random.PRNGKey(0))
    calib = run.data.calib
    got = heldout_scores(run.agent, state, calib)
    # by hand, in float64: |w . [s, a] + b - (r + gamma (1 - d) (w . [s', 0] + b))|
    w, b = (np.asarray(state.critic.params[k], np.float64) for k in ("w", "b"))
    x = np.concatenate([calib.observations, calib.actions], -1).astype(np.float64)
    x_next = np.concatenate([calib.next_observations, np.zeros_like(calib.actions)], -1).astype(np.float64)
    want = np.abs(x @ w + b - (calib.rewards + 0.9 * (1.0 - calib.terminals) * (x_next @ w + b)))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
