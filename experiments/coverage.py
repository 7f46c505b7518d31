"""Coverage verification of the conformal Q-intervals (the paper's Theorems 1 and 2, and beyond).

    # (a) + (b) on synthetic exchangeable scores (seconds, CPU):
    python -m experiments.coverage --synthetic
    # (a) + (b) + (c) on a trained run (GPU: MJX rollouts for the Monte Carlo returns):
    python -m experiments.coverage --run-dir runs/hopper-medium-csac-group-s4 --backend mjx
    # the same pipeline end to end on the CPU with a tiny self-made hopper dataset and agent:
    python -m experiments.coverage --tiny

(a) Theorem 1. A frozen critic (any fixed function) gives scores on held-out data; R random
    calibration/test splits of n / m points. Conditional on the calibration set the coverage of a fresh
    point is Beta(k, n+1-k), k = ceil((n+1)(1-alpha)); the fraction of m test points covered is
    BetaBinomial(m, k, n+1-k)/m, exactly, for any continuous exchangeable scores (it depends on the ranks
    only). Checks: the mean over splits lies in [1-alpha, 1-alpha+1/(n+1)] and equals k/(n+1), both
    within z Monte Carlo standard errors sqrt(Var/R) from the BetaBinomial variance; the R coverages
    fit BetaBinomial (KS and chi-square p-values; KS is conservative for a discrete law); with a known
    score law (synthetic) the conditional coverage F(threshold) fits Beta(k, n+1-k) (exact KS).
    A deliberately wrong quantile (rank k+1, i.e. np.quantile(method="higher"), or k+5) runs
    through the same checks, which must reject it.
(b) Theorem 2. Per-group coverage of group-conditional thresholds over R splits: Mondrian on disjoint
    groups (exact: mean in [1-alpha, 1-alpha+E 1/(n_j+1)]) and the pinball fit on overlapping groups
    (tolerance eps_j = J/((n+1) P(G_j)), the Gibbs-Cherian-Candes bound, two-sided), next to the
    marginal threshold's per-group coverage (which under-covers high-noise groups).
(c) Policy actions. Coverage of [Q(s, a) -+ width] for a = pi(s) (the learned policy, not the data),
    against (i) the one-step target r + gamma V(s') of that action and (ii) the Monte Carlo discounted
    return of following pi, from rollouts in the environment. Nothing guarantees these (the policy's
    actions are not exchangeable with the calibration data, and the intervals are calibrated on
    one-step residuals, not on returns): this measures how far off they are.

Outputs: results/coverage/<tag>/*.csv, *.png and the Markdown section results/coverage.md
(`--md` to put it elsewhere).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import sys
import time
from functools import partial
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from cac_jax import conformal, groups as grp
from experiments import report

DEFAULT_Z = 4.0  # Monte Carlo tolerance in standard errors
DEFAULT_P_MIN = 1e-3  # goodness-of-fit p-values below this reject


# --- (a) Theorem 1: random splits ----------------------------------------------------------------


def shifted_quantile(cal_scores, alpha, rank_offset=0):
    """The split-conformal threshold (rank_offset=0: `conformal.conformal_quantile`, the code under
    test) or a deliberately wrong one, the (k + rank_offset)-th smallest score (+inf beyond n).
    rank_offset may be traced (one compiled program serves every offset)."""
    k = conformal.static_rank(cal_scores.shape[-1], alpha) + jnp.asarray(rank_offset, jnp.int32)
    shifted = conformal.kth_smallest(cal_scores, k)
    return jnp.where(rank_offset == 0, conformal.conformal_quantile(cal_scores, alpha), shifted)


@partial(jax.jit, static_argnames=("n_calib", "num_splits", "alpha", "batch_size"))
def split_coverage(key, scores, n_calib: int, num_splits: int, alpha: float, rank_offset: int = 0,
                   batch_size: int = 64):
    """R random splits of a pool of N scores into n_calib calibration and N - n_calib test points.

    scores: [N]. Returns (coverage [R], threshold [R]): the fraction of test scores <= the threshold
    fitted on that split's calibration scores. Splits are processed `batch_size` at a time
    (lax.map) so a large pool does not need R x N memory.
    """
    scores = jnp.asarray(scores, jnp.float32)

    def one(split_key):
        s = scores[jax.random.permutation(split_key, scores.shape[0])]
        threshold = shifted_quantile(s[:n_calib], alpha, rank_offset)
        return jnp.mean(s[n_calib:] <= threshold), threshold

    return jax.lax.map(one, jax.random.split(key, num_splits), batch_size=min(batch_size, num_splits))


def beta_law(n: int, alpha: float):
    """(a, b) of Beta(k, n + 1 - k), the coverage law given the calibration set."""
    k = conformal.static_rank(n, alpha)
    return k, n + 1 - k


def betabinom_fraction_moments(m: int, a: float, b: float):
    """Mean and variance of BetaBinomial(m, a, b) / m."""
    mean = a / (a + b)
    var = a * b * (a + b + m) / ((a + b) ** 2 * (a + b + 1) * m)
    return mean, var


def chisquare_gof(counts, pmf, min_expected: float = 5.0):
    """Pearson chi-square of integer outcomes `counts` [R] against a pmf over 0..len(pmf)-1, with
    adjacent cells merged until each expects >= min_expected. Returns (stat, p, dof)."""
    counts = np.asarray(counts, np.int64)
    r = counts.size
    observed = np.bincount(counts, minlength=len(pmf))[:len(pmf)].astype(float)
    expected = np.asarray(pmf, float) * r
    obs_cells, exp_cells, o, e = [], [], 0.0, 0.0
    for oi, ei in zip(observed, expected):
        o, e = o + oi, e + ei
        if e >= min_expected:
            obs_cells.append(o)
            exp_cells.append(e)
            o, e = 0.0, 0.0
    if e > 0 or o > 0:
        if exp_cells:
            obs_cells[-1] += o
            exp_cells[-1] += e
        else:
            obs_cells, exp_cells = [o], [e]
    if len(exp_cells) < 2:
        return float("nan"), float("nan"), 0
    exp_cells = np.asarray(exp_cells) * (np.sum(obs_cells) / np.sum(exp_cells))
    stat, p = stats.chisquare(obs_cells, exp_cells)
    return float(stat), float(p), len(exp_cells) - 1


def theorem1_check(coverage, n: int, m: int, alpha: float, cond_coverage=None, z: float = DEFAULT_Z,
                   p_min: float = DEFAULT_P_MIN) -> dict:
    """All Theorem 1 checks on R split coverages (each a fraction of m test points).

    coverage: [R]; n, m: calibration / test sizes; cond_coverage: optional [R] F(threshold) when the
    score law F is known (then KS against Beta(k, n+1-k) too).
    Returns a flat dict (written as one CSV row): the bounds, mean, standard error, p-values, and
    `passed` (every check).
    """
    coverage = np.asarray(coverage, np.float64)
    r = coverage.size
    a, b = beta_law(n, alpha)
    mean_exact, var = betabinom_fraction_moments(m, a, b)
    se = math.sqrt(var / r)
    mean = float(coverage.mean())
    lower, upper = 1.0 - alpha, 1.0 - alpha + 1.0 / (n + 1)
    counts = np.rint(coverage * m).astype(np.int64)
    law = stats.betabinom(m, a, b)
    # KS needs a continuous law: the randomised probability integral transform
    # U = F(c - 1) + V (F(c) - F(c - 1)), V ~ U(0, 1), is exactly uniform under the null
    v = np.random.default_rng(0).uniform(size=counts.size)
    pit = law.cdf(counts - 1) + v * law.pmf(counts)
    ks = stats.kstest(pit, "uniform")
    chi2, chi2_p, dof = chisquare_gof(counts, law.pmf(np.arange(m + 1)))
    out = dict(n=n, m=m, alpha=alpha, splits=r, k=a, lower=lower, upper=upper, mean_exact=mean_exact,
               bounds=f"[{lower:.4f}, {upper:.4f}]", mean=mean, se=se, z=z, sd=float(coverage.std(ddof=1)),
               sd_exact=math.sqrt(var),
               in_bounds=bool(lower - z * se <= mean <= upper + z * se),
               mean_matches=bool(abs(mean - mean_exact) <= z * se),
               ks_betabinom_p=float(ks.pvalue), chi2_betabinom=chi2, chi2_betabinom_p=chi2_p, chi2_dof=dof)
    p_values = [out["ks_betabinom_p"]] + ([chi2_p] if np.isfinite(chi2_p) else [])
    if cond_coverage is not None:
        ks_beta = stats.kstest(np.asarray(cond_coverage, np.float64), stats.beta(a, b).cdf)
        out["ks_beta_p"] = float(ks_beta.pvalue)
        p_values.append(out["ks_beta_p"])
    out["fits_law"] = bool(min(p_values) > p_min)
    out["passed"] = bool(out["in_bounds"] and out["mean_matches"] and out["fits_law"])
    return out


@partial(jax.jit, static_argnames=("sampler", "cdf", "n_calib", "num_splits", "alpha"))
def fresh_conditional_coverage(key, sampler, cdf, n_calib: int, num_splits: int, alpha: float, rank_offset: int = 0):
    """F(threshold) for R calibration sets drawn afresh from a known law: the exact conditional
    coverage, Beta(k, n+1-k) distributed. (Splits of one fixed pool do not give that law: there the
    threshold is always one of the pool's values; the test-point coverage is BetaBinomial either way.)
    sampler(key, n) -> [n] scores; cdf: the law's cdf in JAX. Returns [R]."""
    def one(k):
        return cdf(shifted_quantile(sampler(k, n_calib), alpha, rank_offset))
    return jax.lax.map(one, jax.random.split(key, num_splits), batch_size=min(256, num_splits))


def theorem1_experiment(key, scores, n_calib: int, num_splits: int, alpha: float, law=None,
                        rank_offsets=(0, 1, 5), z: float = DEFAULT_Z) -> list[dict]:
    """`theorem1_check` for the correct quantile and the wrong ones (rank + offset). law: optional
    (sampler, cdf) of the scores' law (synthetic data), adding the exact conditional-coverage check.
    One dict per offset, with its split coverages under 'coverage'."""
    rows = []
    m = int(np.shape(scores)[0]) - n_calib
    split_key, fresh_key = jax.random.split(key)
    for offset in rank_offsets:
        cov, _ = split_coverage(split_key, scores, n_calib, num_splits, alpha, offset)
        cov = np.asarray(cov)
        cond = None if law is None else np.asarray(
            fresh_conditional_coverage(fresh_key, law[0], law[1], n_calib, num_splits, alpha, offset))
        row = theorem1_check(cov, n_calib, m, alpha, cond, z)
        row.update(rank_offset=offset, quantile="conformal (k)" if offset == 0 else
                   ("k+1 = np.quantile(k/n, 'higher')" if offset == 1 else f"k+{offset} (wrong)"))
        row["coverage"] = cov
        rows.append(row)
    return rows


# --- (b) Theorem 2: group-conditional coverage --------------------------------------------------------


@partial(jax.jit, static_argnames=("n_calib", "num_splits", "alpha", "method", "steps", "batch_size"))
def group_split_coverage(key, scores, member, n_calib: int, num_splits: int, alpha: float,
                         method: str = "mondrian", eta: float = 0.0, steps: int = 1000, batch_size: int = 16):
    """Per-group coverage over R random splits, for group thresholds and for the marginal one.

    scores [N], member [N, J] bool. Returns a dict of [R, J] arrays: `group_cov` / `marginal_cov`
    (coverage among a split's test points in G_j; NaN if none), `n_cal` (calibration points in G_j),
    `m_test` (test points in G_j), `fallback` (Mondrian group took the marginal threshold), and
    `width` (mean half-width g over the group's test points).
    """
    scores = jnp.asarray(scores, jnp.float32)
    member = jnp.asarray(member, bool)
    combine = "max" if method == "mondrian" else "sum"

    def one(split_key):
        perm = jax.random.permutation(split_key, scores.shape[0])
        s, mm = scores[perm], member[perm]
        s_cal, m_cal, s_test, m_test = s[:n_calib], mm[:n_calib], s[n_calib:], mm[n_calib:]
        fit = grp.fit_thresholds(s_cal, m_cal, alpha, method, eta, steps=steps, return_info=True)
        g = grp.thresholds(fit.lambdas, m_test, combine=combine, uncovered=fit.marginal)
        cov, counts = grp.group_coverage(s_test, m_test, g)
        marg, _ = grp.group_coverage(s_test, m_test, jnp.full_like(s_test, fit.marginal))
        width = (g @ m_test.astype(jnp.float32)) / jnp.maximum(counts, 1.0)
        return dict(group_cov=cov, marginal_cov=marg, n_cal=fit.sizes, m_test=counts, fallback=fit.fallback,
                    width=width, marginal_width=jnp.full_like(width, fit.marginal))

    return jax.lax.map(one, jax.random.split(key, num_splits), batch_size=min(batch_size, num_splits))


def theorem2_table(result: dict, n_calib: int, alpha: float, method: str, num_groups_dim: Optional[int] = None,
                   p_group=None, z: float = DEFAULT_Z, names=None) -> list[dict]:
    """One row per group: mean coverage (group thresholds and marginal), Monte Carlo SE, the bound
    interval and whether the mean lies inside it within z SE.

    Mondrian: [1 - alpha, 1 - alpha + mean_R 1/(n_j + 1)] (exact). Pinball: 1 - alpha +- eps_j with
    eps_j = J / ((n + 1) P(G_j)) (J = num_groups_dim, P(G_j) = p_group[j], the pool frequency).
    Splits in which a group fell back to the marginal threshold are left out of its mean (their rate
    is reported): the guarantee holds conditionally on the group sizes, so for the remaining splits.
    """
    res = {k: np.asarray(v, np.float64) for k, v in result.items()}
    r, num = res["group_cov"].shape
    rows = []
    for j in range(num):
        cov = res["group_cov"][:, j]
        # splits where the group fell back to the marginal threshold (too few calibration points) are
        # left out: given the group sizes, Mondrian's guarantee holds exactly for every other split
        ok = np.isfinite(cov) & (res["fallback"][:, j] == 0)
        mean, se = float(np.mean(cov[ok])), float(np.std(cov[ok], ddof=1) / math.sqrt(max(ok.sum(), 2)))
        marg = res["marginal_cov"][:, j][ok]
        if method == "mondrian":
            lo, hi = 1.0 - alpha, 1.0 - alpha + float(np.mean(1.0 / (res["n_cal"][:, j] + 1.0)))
            eps = hi - lo
        else:
            eps = num_groups_dim / ((n_calib + 1) * float(p_group[j]))
            lo, hi = 1.0 - alpha - eps, 1.0 - alpha + eps
        fallback = float(np.mean(res["fallback"][:, j]))
        rows.append(dict(group=names[j] if names else j, method=method, mean_n_cal=float(res["n_cal"][:, j].mean()),
                         mean_m_test=float(res["m_test"][:, j].mean()), coverage=mean, se=se, lower=lo, upper=hi,
                         eps=eps, within=bool(lo - z * se <= mean <= hi + z * se),
                         fallback_rate=fallback, marginal_coverage=float(np.mean(marg)),
                         marginal_se=float(np.std(marg, ddof=1) / math.sqrt(max(marg.size, 2))),
                         marginal_undercovers=bool(np.mean(marg) < 1.0 - alpha - z * np.std(marg, ddof=1) / math.sqrt(max(marg.size, 2))),
                         width=float(np.nanmean(res["width"][:, j])), marginal_width=float(np.mean(res["marginal_width"][:, j])),
                         splits_with_group=int(ok.sum())))
    return rows


# --- synthetic data -----------------------------------------------------------------------------------


def exponential_sampler(key, n):
    return jax.random.exponential(key, (n,))


def exponential_cdf(t):
    return -jnp.expm1(-t)  # 1 - exp(-t) without cancellation near 0


def synthetic_exchangeable(key, num: int):
    """Exponential(1) scores (continuous: no ties) and their law (sampler, cdf)."""
    return exponential_sampler(key, num), (exponential_sampler, exponential_cdf)


def synthetic_heteroscedastic(key, num: int, p_noisy: float = 0.2, sigma: float = 3.0):
    """Two disjoint groups: 1 - p_noisy of the points with scores |N(0, 1)|, p_noisy with |N(0, sigma^2)|.
    The marginal 90% threshold sits near the quiet group's and under-covers the noisy one.
    Returns (scores [N], member [N, 2] bool)."""
    group_key, noise_key = jax.random.split(key)
    noisy = jax.random.uniform(group_key, (num,)) < p_noisy
    scores = jnp.abs(jax.random.normal(noise_key, (num,))) * jnp.where(noisy, sigma, 1.0)
    return scores, jnp.stack([~noisy, noisy], axis=1)


def synthetic_overlapping(key, num: int):
    """Features x ~ U(-1, 1)^2, scores |N(0, 1)| (1 + 2 [x1 >= 0] + [x2 >= 0]); overlapping groups
    {x1 < 0}, {x1 >= 0}, {x2 < 0}, {x2 >= 0}. Returns (scores [N], member [N, 4] bool)."""
    x_key, noise_key = jax.random.split(key)
    x = jax.random.uniform(x_key, (num, 2), minval=-1.0, maxval=1.0)
    sigma = 1.0 + 2.0 * (x[:, 0] >= 0) + 1.0 * (x[:, 1] >= 0)
    scores = jnp.abs(jax.random.normal(noise_key, (num,))) * sigma
    return scores, grp.membership(grp.action_halves(0, 2), jnp.zeros((num, 0)), x)


# --- trained runs: loading, held-out scores -----------------------------------------------------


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


def critic_fns(agent):
    """(q1(params_state, obs, act) -> [n], v_target(state, obs) -> [n]) for agents with csac's state
    layout (critic: twin Q stacked, value_target)."""
    from cac_jax.agents import csac
    nets = csac.make_networks(agent.config, agent.obs_dim, agent.act_dim)
    q1 = lambda state, obs, act: nets.critic.apply(state.critic.params, obs, act)[0]
    v = lambda state, obs: nets.value.apply(state.value_target, obs)
    return q1, v


def heldout_scores(agent, state, split) -> np.ndarray:
    """|Q1(s, a) - (r + gamma (1 - d) V_target(s'))| on a (normalised) split. [N]."""
    q1, v = critic_fns(agent)
    fn = jax.jit(lambda st, d: conformal.residual_scores(q1(st, d.observations, d.actions), d.rewards, d.terminals,
                                                         v(st, d.next_observations), agent.config.gamma))
    return np.asarray(fn(state, split))


def run_groups(run: RunArtifacts, num_clusters: int = 8, seed: int = 0):
    """The disjoint groups for (b): the agent's own (csac-group state) or k-means on the training
    split; and the overlapping ones: action sign halves. Returns ((name, spec, method, combine), ...)."""
    obs_dim, act_dim = run.data.train.obs_dim, run.data.train.act_dim
    own = getattr(run.state, "groups", None)
    disjoint = own if own is not None else grp.kmeans_groups(jax.random.PRNGKey(seed), run.data.train.observations,
                                                             run.data.train.actions, num_clusters)
    return (("agent groups" if own is not None else f"{num_clusters}-means", disjoint, "mondrian"),
            ("action halves", grp.action_halves(obs_dim, act_dim), "pinball"))


# --- (c) policy actions, Monte Carlo returns -------------------------------------------------------


def discounted_returns(rewards, alive, gamma: float):
    """G_t = sum_{u >= t} gamma^(u-t) r_u over the alive steps. rewards, alive: [E, T] -> [E, T]."""
    r = np.where(alive, rewards, 0.0).astype(np.float64)
    out = np.zeros_like(r)
    acc = np.zeros(r.shape[0])
    for t in range(r.shape[1] - 1, -1, -1):  # host-side post-processing, not an update loop
        acc = r[:, t] + gamma * acc
        out[:, t] = acc
    return out


def rollouts_gym(env_name: str, policy, params, stats_, num_episodes: int, max_steps: int, seed: int,
                 starts=None, stochastic: bool = False):
    """Roll the policy out in Gymnasium (CPU). starts: optional (qpos [E, nq], qvel [E, nv]) to
    restart the simulator at (Gymnasium's set_state), else env.reset. Returns dict of [E, T(, .)]
    arrays: obs, act, rew, next_obs, term, alive (raw, unnormalised observations)."""
    from cac_jax.envs import make_gym_env
    envs = [make_gym_env(env_name, max_episode_steps=max_steps + 1) for _ in range(num_episodes)]
    obs = []
    for i, env in enumerate(envs):
        o, _ = env.reset(seed=seed * 1000 + i)
        if starts is not None:
            env.unwrapped.set_state(np.asarray(starts[0][i], np.float64), np.asarray(starts[1][i], np.float64))
            o = env.unwrapped._get_obs()
        obs.append(o)
    obs = np.asarray(obs, np.float32)
    act_fn = jax.jit(lambda p, o, k: policy(p, (o - stats_.mean) / stats_.std, k if stochastic else None))
    e, od = obs.shape
    out = {k: [] for k in ("obs", "act", "rew", "next_obs", "term", "alive")}
    alive = np.ones(e, bool)
    key = jax.random.PRNGKey(seed)
    for t in range(max_steps):  # CPU simulator loop (C MuJoCo); the policy is one jitted call per step
        key, step_key = jax.random.split(key)
        act = np.asarray(act_fn(params, jnp.asarray(obs), step_key))
        nxt, rew, term = obs.copy(), np.zeros(e), np.zeros(e, bool)
        for i, env in enumerate(envs):
            if alive[i]:
                o, r, te, _, _ = env.step(act[i])
                nxt[i], rew[i], term[i] = o, r, te
        for k, v in zip(out, (obs, act, rew, nxt, term, alive.copy())):
            out[k].append(v)
        alive = alive & ~term
        obs = nxt
    for env in envs:
        env.close()
    return {k: np.stack(v, axis=1) for k, v in out.items()}


def rollouts_mjx(env_name: str, policy, params, stats_, num_episodes: int, max_steps: int, seed: int,
                 starts=None, stochastic: bool = False):
    """The same as `rollouts_gym` with the MJX env: all episodes vmapped, one lax.scan (GPU)."""
    from cac_jax.envs import make_env
    env = make_env(env_name, backend="mjx")
    mean, std = jnp.asarray(stats_.mean), jnp.asarray(stats_.std)

    @jax.jit
    def run(params, key, qpos, qvel):
        reset_key, policy_key = jax.random.split(key)
        if starts is None:
            state = jax.vmap(env.reset)(jax.random.split(reset_key, num_episodes))
        else:
            state = jax.vmap(env.reset_to)(qpos, qvel)

        def body(carry, step_key):
            state, alive = carry
            norm = (state.obs - mean) / std
            if stochastic:
                act = jax.vmap(lambda o, k: policy(params, o, k))(norm, jax.random.split(step_key, num_episodes))
            else:
                act = policy(params, norm)
            nxt = jax.vmap(env.step)(state, act)
            term = nxt.done > 0
            row = dict(obs=state.obs, act=act, rew=nxt.reward, next_obs=nxt.obs, term=term, alive=alive)
            return (nxt, alive & ~term), row

        _, rows = jax.lax.scan(body, (state, jnp.ones(num_episodes, bool)), jax.random.split(policy_key, max_steps))
        return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), rows)

    qpos = jnp.zeros((num_episodes, env.mj_model.nq)) if starts is None else jnp.asarray(starts[0])
    qvel = jnp.zeros((num_episodes, env.mj_model.nv)) if starts is None else jnp.asarray(starts[1])
    return {k: np.asarray(v) for k, v in run(params, jax.random.PRNGKey(seed), qpos, qvel).items()}


def policy_coverage(run: RunArtifacts, backend: str = "gym", num_episodes: int = 32, max_steps: int = 1000,
                    horizon: int = 300, starts: str = "reset", alpha: Optional[float] = None, seed: int = 0,
                    stochastic: bool = False, burn_in: int = 0) -> tuple[list[dict], dict]:
    """(c): coverage at policy actions. Rolls the policy out (from env.reset, or from calibration-split
    states when starts="dataset"), then at every step t of every episode with a = pi(s_t) compares
    Q1(s_t, a_t) with the one-step target r_t + gamma (1 - d_t) V_target(s_{t+1}) and with the
    discounted Monte Carlo return G_t. A start point counts only if its return is complete: the
    episode terminated, or at least `horizon` steps remain (truncation error <= gamma^horizon |V|).
    Widths: the marginal q_alpha and, when the agent has groups, g(s, a), both refitted on the
    calibration split with the final critic. Returns (rows, extras).
    """
    alpha = alpha if alpha is not None else run.agent.requirements.miscoverage
    gamma = run.agent.config.gamma
    q1, v = critic_fns(run.agent)
    params = run.agent.policy_params(run.state)
    start_arrays = None
    if starts == "dataset":
        qpos, qvel = dataset_starts(run, num_episodes, seed)
        start_arrays = (qpos, qvel)
    fn = rollouts_mjx if backend == "mjx" else rollouts_gym
    t0 = time.time()
    roll = fn(run.env_name, run.agent.policy, params, run.stats, num_episodes, max_steps, seed, start_arrays, stochastic)
    seconds = time.time() - t0
    returns = discounted_returns(roll["rew"], roll["alive"], gamma)
    alive = roll["alive"]
    lengths = alive.sum(1)
    terminated = (roll["term"] & alive).any(1)
    t_index = np.arange(alive.shape[1])[None]
    complete = alive & (terminated[:, None] | (lengths[:, None] - t_index >= horizon)) & (t_index >= burn_in)
    norm = lambda o: (o - run.stats.mean) / run.stats.std
    obs, act = norm(roll["obs"][complete]), roll["act"][complete]
    nxt, rew, term = norm(roll["next_obs"][complete]), roll["rew"][complete], roll["term"][complete]
    g_mc = returns[complete]
    q = np.asarray(jax.jit(q1)(run.state, obs, act))
    y_td = rew + gamma * (1.0 - term) * np.asarray(jax.jit(v)(run.state, nxt))

    # widths refitted on the calibration split with this (final) critic
    cal = run.data.calib
    cal_scores = heldout_scores(run.agent, run.state, cal)
    q_alpha = float(conformal.conformal_quantile(cal_scores, alpha))
    widths = {"marginal q_alpha": np.full(q.shape, q_alpha)}
    data_cov = {"marginal q_alpha": float(np.mean(cal_scores <= q_alpha))}
    if getattr(run.state, "groups", None) is not None:
        from cac_jax.agents import csac_group
        method = csac_group.resolve_method(run.agent.config, run.agent.act_dim)
        member_cal = grp.membership(run.state.groups, cal.observations, cal.actions)
        lam = grp.fit_thresholds(cal_scores, member_cal, alpha, method, run.agent.config.eta)
        combine = "max" if method == "mondrian" else "sum"
        widths["group g(s,a)"] = np.asarray(grp.thresholds(lam, grp.membership(run.state.groups, obs, act),
                                                           combine, uncovered=q_alpha))
        data_cov["group g(s,a)"] = float(np.mean(cal_scores <= np.asarray(grp.thresholds(lam, member_cal, combine,
                                                                                          uncovered=q_alpha))))
    rows = []
    for name, w in widths.items():
        for target_name, target in (("one-step target r + gamma V(s')", y_td), ("Monte Carlo return", g_mc)):
            err = np.abs(q - target)
            rows.append(dict(width=name, target=target_name, points=int(q.size), episodes=num_episodes,
                             coverage=float(np.mean(err <= w)), mean_width=float(np.mean(w)),
                             median_abs_error=float(np.median(err)), mean_error=float(np.mean(q - target)),
                             calib_coverage_data_actions=data_cov[name] if target_name.startswith("one") else float("nan")))
    extras = dict(q=q, g_mc=g_mc, y_td=y_td, widths=widths, q_alpha=q_alpha, lengths=lengths, seconds=seconds,
                  backend=backend, starts=starts, mean_episode_length=float(lengths.mean()))
    return rows, extras


def dataset_starts(run: RunArtifacts, num: int, seed: int):
    """qpos/qvel of `num` random calibration-split rows (tiny runs carry them; `load_run` reads them
    from the dataset file's infos/qpos, infos/qvel)."""
    if run.calib_qpos is None:
        raise ValueError("--starts dataset needs qpos/qvel of the calibration split: a D4RL-layout hdf5 file "
                         "with infos/qpos and infos/qvel whose rows all load (next_observations present)")
    rng = np.random.default_rng(seed)
    rows = rng.choice(run.calib_qpos.shape[0], size=num, replace=run.calib_qpos.shape[0] < num)
    return run.calib_qpos[rows], run.calib_qvel[rows]


# --- output ------------------------------------------------------------------------------------------


def write_csv(path, rows, skip=("coverage",)):
    import csv
    keys = [k for k in rows[0] if k not in skip or not isinstance(rows[0][k], np.ndarray)]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for row in rows:
            w.writerow({k: row[k] for k in keys})


def _fmt(x, digits=4):
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "NO"
    if isinstance(x, (float, np.floating)):
        return f"{x:.{digits}g}" if abs(x) < 1e-3 and x != 0 else f"{x:.{digits}f}"
    return str(x)


def md_table(rows, cols):
    head = "| " + " | ".join(c for c, _ in cols) + " |\n|" + "---|" * len(cols) + "\n"
    return head + "".join("| " + " | ".join(_fmt(r[k]) for _, k in cols) + " |\n" for r in rows)


def plot_theorem1(rows, path, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    m, n = rows[0]["m"], rows[0]["n"]
    a, b = beta_law(n, rows[0]["alpha"])
    support = np.arange(m + 1)
    pmf = stats.betabinom(m, a, b).pmf(support)
    ax.plot(support / m, pmf, "k-", lw=1.5, label=f"BetaBinomial({m}, {a}, {b})/{m}")
    for row, color in zip(rows, ("tab:blue", "tab:orange", "tab:red")):
        counts = np.bincount(np.rint(row["coverage"] * m).astype(int), minlength=m + 1) / row["splits"]
        ax.step(support / m, counts, where="mid", color=color, lw=1, label=f"{row['quantile']} (KS p={row['ks_betabinom_p']:.2g})")
    ax.axvline(1 - rows[0]["alpha"], color="gray", ls="--", lw=1)
    ax.set_xlim(max(0.0, 1 - 4 * rows[0]["alpha"]), 1.0)
    ax.set_xlabel("coverage of the test points of one split")
    ax.set_ylabel("fraction of splits")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_theorem2(tables, path, title, alpha):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(tables), figsize=(4.5 * len(tables), 3.6), squeeze=False)
    for ax, (name, rows) in zip(axes[0], tables):
        x = np.arange(len(rows))
        cov = [r["coverage"] for r in rows]
        ax.errorbar(x - 0.1, cov, yerr=[4 * r["se"] for r in rows], fmt="o", label="group thresholds")
        ax.errorbar(x + 0.1, [r["marginal_coverage"] for r in rows], yerr=[4 * r["marginal_se"] for r in rows],
                    fmt="s", label="marginal q_alpha")
        for i, r in enumerate(rows):
            ax.fill_between([i - 0.3, i + 0.3], r["lower"], r["upper"], color="green", alpha=0.2, lw=0)
        ax.axhline(1 - alpha, color="gray", ls="--", lw=1)
        ax.set_xticks(x, [str(r["group"]) for r in rows], fontsize=7, rotation=30)
        ax.set_title(f"{name} ({rows[0]['method']})", fontsize=9)
        ax.set_ylabel("coverage in group (mean over splits, +-4 SE)")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_policy(extras, path, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.scatter(extras["g_mc"], extras["q"], s=4, alpha=0.5, label="Q1(s, pi(s)) vs MC return")
    lo, hi = np.min(extras["g_mc"]), np.max(extras["g_mc"])
    ax.plot([lo, hi], [lo, hi], "k-", lw=1)
    ax.plot([lo, hi], [lo + extras["q_alpha"], hi + extras["q_alpha"]], "k--", lw=0.8, label="+- q_alpha")
    ax.plot([lo, hi], [lo - extras["q_alpha"], hi - extras["q_alpha"]], "k--", lw=0.8)
    ax.set_xlabel("Monte Carlo discounted return")
    ax.set_ylabel("critic Q1")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


T1_COLS = [("quantile", "quantile"), ("n", "n"), ("m", "m"), ("splits", "splits"), ("mean coverage", "mean"),
           ("MC SE", "se"), ("k/(n+1)", "mean_exact"), ("bounds [1-a, 1-a+1/(n+1)]", "bounds"),
           ("in bounds", "in_bounds"), ("= k/(n+1)", "mean_matches"), ("sd", "sd"), ("exact sd", "sd_exact"),
           ("KS p (BetaBinom)", "ks_betabinom_p"), ("chi2 p", "chi2_betabinom_p"), ("passed", "passed")]
T2_COLS = [("group", "group"), ("mean n_j", "mean_n_cal"), ("coverage", "coverage"), ("SE", "se"),
           ("lower", "lower"), ("upper", "upper"), ("within", "within"), ("fallback rate", "fallback_rate"),
           ("marginal coverage", "marginal_coverage"), ("marginal under-covers", "marginal_undercovers"),
           ("mean width", "width"), ("marginal width", "marginal_width")]
PC_COLS = [("width", "width"), ("target", "target"), ("points", "points"), ("coverage", "coverage"),
           ("mean width", "mean_width"), ("median |Q - target|", "median_abs_error"), ("mean Q - target", "mean_error"),
           ("calibration-split coverage, data actions (in-sample)", "calib_coverage_data_actions")]


def section_theorem1(rows, label):
    r = rows[0]
    text = (f"### (a) Theorem 1, {label}\n\n{r['splits']} random splits, n = {r['n']} calibration / m = {r['m']} test "
            f"points, alpha = {r['alpha']}; tolerance = {r['z']:g} Monte Carlo SE, SE = sqrt(Var[BetaBinomial(m, k, n+1-k)/m] / R); "
            f"Goodness of fit: KS "
            f"(of the randomised probability integral transform, exact for the discrete law) and chi-square against BetaBinomial(m, {r['k']}, {r['n'] + 1 - r['k']}). "
            + ("With a known score law also KS of the exact conditional coverage F(threshold) of fresh "
               "calibration draws against Beta(k, n+1-k): p = "
               + ", ".join(f"{x.get('ks_beta_p', float('nan')):.3g}" for x in rows) + " (same row order). "
               if "ks_beta_p" in r else "") + "The wrong quantiles must fail.\n\n")
    return text + md_table(rows, T1_COLS) + "\n"


def section_theorem2(tables, label, alpha):
    text = f"### (b) Theorem 2, {label}\n\n"
    for name, rows in tables:
        r = rows[0]
        bound = ("exact Mondrian bounds [1-alpha, 1-alpha + E 1/(n_j+1)]" if r["method"] == "mondrian" else
                 "1-alpha +- J/((n+1) P(G_j)) (Gibbs-Cherian-Candes dimension bound, applied two-sided to the "
                 "un-augmented pinball fit)")
        text += (f"**{name}** ({r['method']}; {bound}; 'within' = the mean lies in the bounds within 4 SE; splits "
                 f"where the group had too few calibration points for a finite threshold (fallback to the marginal "
                 f"one) are left out of its mean, their rate is shown):\n\n" + md_table(rows, T2_COLS) + "\n")
    return text


def run_theorems(key, scores, n_calib, splits, alpha, group_sets, tag, outdir, law=None, pinball_splits=None,
                 pinball_steps=1000, label="", theorem1=True):
    """(a) (unless theorem1=False) and (b) on one pool of scores; group_sets: ((name, member [N, J], method), ...)."""
    a_key, b_key = jax.random.split(key)
    t1 = None
    if theorem1:
        t1 = theorem1_experiment(a_key, scores, n_calib, splits, alpha, law)
        write_csv(os.path.join(outdir, f"theorem1_{tag}.csv"), t1)
        plot_theorem1(t1, os.path.join(outdir, f"theorem1_{tag}.png"), f"Theorem 1, {label}")
    tables = []
    for name, member, method in group_sets:
        r = splits if method == "mondrian" else (pinball_splits or min(splits, 200))
        res = group_split_coverage(b_key, scores, member, n_calib, r, alpha, method, steps=pinball_steps)
        member_np = np.asarray(member)
        rows = theorem2_table(res, n_calib, alpha, method, num_groups_dim=member_np.shape[1],
                              p_group=member_np.mean(0))
        tables.append((name, rows))
        write_csv(os.path.join(outdir, f"theorem2_{tag}_{re.sub(r'[^A-Za-z0-9]+', '_', name).strip('_')}.csv"), rows)
    if tables:
        plot_theorem2(tables, os.path.join(outdir, f"theorem2_{tag}.png"), f"Theorem 2, {label}", alpha)
    return t1, tables


def build_parser():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--synthetic", action="store_true", help="(a) and (b) on synthetic exchangeable scores")
    src.add_argument("--run-dir", help="a run directory of experiments.train (uses its last checkpoint)")
    src.add_argument("--tiny", action="store_true", help="train a tiny agent on random-action hopper data (CPU)")
    p.add_argument("--seed-index", type=int, default=0, help="which seed of the run")
    p.add_argument("--env-name", default=None, help="(c) environment when the run's dataset is a file path")
    p.add_argument("--alpha", type=float, default=0.1)
    p.add_argument("--splits", type=int, default=2000, help="random calibration/test splits R")
    p.add_argument("--pinball-splits", type=int, default=200, help="R for the (slower) pinball fits")
    p.add_argument("--pinball-steps", type=int, default=1000)
    p.add_argument("--calib-fraction", type=float, default=0.5, help="n / (n + m) of the held-out pool")
    p.add_argument("--max-pool", type=int, default=20000, help="subsample the held-out pool to this many rows")
    p.add_argument("--synthetic-pool", type=int, default=400)
    p.add_argument("--tiny-steps", type=int, default=1000)
    p.add_argument("--no-policy", action="store_true", help="skip (c)")
    p.add_argument("--backend", default="auto", choices=("auto", "mjx", "gym"), help="(c) simulator")
    p.add_argument("--episodes", type=int, default=None, help="(c) rollouts (default 256 mjx / 16 gym)")
    p.add_argument("--max-steps", type=int, default=1000, help="(c) episode length cap")
    p.add_argument("--horizon", type=int, default=300, help="(c) steps a truncated return must still have")
    p.add_argument("--starts", default="reset", choices=("reset", "dataset"), help="(c) start states")
    p.add_argument("--stochastic", action="store_true", help="(c) sample actions from the policy")
    p.add_argument("--out", default="results/coverage")
    p.add_argument("--md", default="results/coverage.md")
    p.add_argument("--seed", type=int, default=0)
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    key = jax.random.PRNGKey(args.seed)
    tag = "synthetic" if args.synthetic else ("tiny" if args.tiny else os.path.basename(os.path.normpath(args.run_dir)))
    outdir = os.path.join(args.out, tag)
    os.makedirs(outdir, exist_ok=True)
    device = jax.devices()[0].device_kind
    md = [f"## Coverage verification: {tag}\n\nCommand: `python -m experiments.coverage "
          f"{' '.join(argv if argv is not None else sys.argv[1:])}` on {device} ({jax.default_backend()}). "
          f"Files: `{outdir}/`.\n"]
    t_start = time.time()
    if args.synthetic:
        pool_key, het_key, ov_key, run_key = jax.random.split(key, 4)
        n = int(args.synthetic_pool * args.calib_fraction)
        scores, law = synthetic_exchangeable(pool_key, args.synthetic_pool)
        t1, _ = run_theorems(run_key, scores, n, args.splits, args.alpha, (), tag, outdir, law=law,
                             label="Exponential(1) scores")
        md.append(section_theorem1(t1, "synthetic Exponential(1) scores"))
        s_het, m_het = synthetic_heteroscedastic(het_key, 2 * args.synthetic_pool)
        s_ov, m_ov = synthetic_overlapping(ov_key, 2 * args.synthetic_pool)
        _, tab_het = run_theorems(run_key, s_het, int(2 * args.synthetic_pool * args.calib_fraction), args.splits, args.alpha,
                                  (("two groups, sigma 1 / 3", m_het, "mondrian"),), tag + "_het", outdir,
                                  label="heteroscedastic, disjoint groups", theorem1=False)
        _, tab_ov = run_theorems(run_key, s_ov, int(2 * args.synthetic_pool * args.calib_fraction), args.splits, args.alpha,
                                 (("halves of x1, x2", m_ov, "pinball"),), tag + "_overlap", outdir,
                                 pinball_splits=args.pinball_splits, pinball_steps=args.pinball_steps,
                                 label="heteroscedastic, overlapping groups", theorem1=False)
        md.append(section_theorem2(tab_het + tab_ov, "synthetic heteroscedastic scores", args.alpha))
    else:
        run = tiny_run(args.tiny_steps, args.seed) if args.tiny else load_run(args.run_dir, args.seed_index, args.env_name)
        md.append(f"Agent: {run.description}. Scores: |Q1(s,a) - (r + gamma (1-d) V_target(s'))| of the frozen final critic "
                  f"on the held-out calibration split, split at random (rows) into calibration and test parts.\n")
        scores = heldout_scores(run.agent, run.state, run.data.calib)
        rows = np.arange(scores.shape[0])
        if rows.size > args.max_pool:
            rows = np.sort(np.random.default_rng(args.seed).choice(rows.size, args.max_pool, replace=False))
        scores = scores[rows]
        ties = scores.size - np.unique(scores).size
        n = int(scores.size * args.calib_fraction)
        cal = run.data.calib
        group_sets = [(name, np.asarray(grp.membership(spec, cal.observations[rows], cal.actions[rows])), method)
                      for name, spec, method in run_groups(run)]
        t1, tables = run_theorems(key, scores, n, args.splits, args.alpha, group_sets, tag, outdir,
                                  pinball_splits=args.pinball_splits, pinball_steps=args.pinball_steps,
                                  label=f"held-out scores ({tag})")
        md.append(section_theorem1(t1, f"held-out scores of the frozen critic ({scores.size} points, {ties} tied)"))
        md.append(section_theorem2(tables, "held-out scores", args.alpha))
        if not args.no_policy:
            if run.env_name is None:
                md.append("(c) skipped: the dataset names no environment.\n")
            else:
                backend = args.backend if args.backend != "auto" else ("mjx" if jax.default_backend() == "gpu" else "gym")
                episodes = args.episodes or (256 if backend == "mjx" else 16)
                max_steps = args.max_steps if not args.tiny else min(args.max_steps, 200)
                horizon = args.horizon if not args.tiny else min(args.horizon, 50)
                pc_rows, extras = policy_coverage(run, backend, episodes, max_steps, horizon, args.starts,
                                                  args.alpha, args.seed, args.stochastic)
                write_csv(os.path.join(outdir, "policy_coverage.csv"), pc_rows)
                plot_policy(extras, os.path.join(outdir, "policy_coverage.png"), f"policy actions ({tag})")
                md.append(f"### (c) Policy actions, {tag}\n\n{episodes} {backend} rollouts of the "
                          f"{'stochastic' if args.stochastic else 'deterministic'} policy from "
                          f"{'env.reset' if args.starts == 'reset' else 'calibration-split states (reset_to)'}, "
                          f"mean episode length {extras['mean_episode_length']:.1f} (cap {max_steps}); every step with a complete "
                          f"return (terminated, or >= {horizon} steps left) is a test point; a = pi(s). No guarantee applies "
                          f"(action shift; the intervals are calibrated on one-step residuals, not returns); the last column "
                          f"is the coverage at the calibration split's own (data) actions for comparison. Rollouts took {extras['seconds']:.1f} s.\n\n"
                          + md_table(pc_rows, PC_COLS) + "\n")
    md.append(f"Total time {time.time() - t_start:.1f} s.\n")
    text = "\n".join(md)
    with open(os.path.join(outdir, "coverage.md"), "w") as f:
        f.write(text)
    _update_md(args.md, tag, text)
    print(text)
    return 0


def _update_md(path, tag, text, title="Coverage verification"):
    """Replace this tag's section of the shared Markdown file (other tags' sections are kept)."""
    report.update_md_section(path, "coverage", tag, text, title)


if __name__ == "__main__":
    sys.exit(main())
