"""Gymnasium rollouts of a committed actor that give the same bytes on every machine.

The dataset generator needs the recorded float32 arrays to be a function of (policy parameters,
seed, number of streams) only: not of the number of processes, the CPU model, the BLAS build or
the JAX version. Three choices make that hold:

* **The actor runs in numpy float64, with every matrix product exact.** Before a product, both
  factors are split into two pieces of at most 22 significant bits on power-of-two grids (the
  weights per output column, the inputs per row). Each piece is an integer times a power of two,
  so every product of two pieces has at most 44 bits and every partial sum of a dot product over
  K <= 512 terms stays below 2**53: BLAS computes it *exactly*, whatever its kernel, blocking,
  summation order or use of FMA. The four piece products are then added in a fixed order. The
  result differs from the float64 product by about 1e-13 relative (the bits the split drops),
  the same on every machine. A plain `x @ W` would not do: OpenBLAS picks its kernel by CPU model,
  and a last-bit difference anywhere eventually flips a float32 action and, through MuJoCo's
  chaotic contacts, the rest of the stream.
* **exp and tanh are written with +, -, *, /, rint and ldexp only** (Cody-Waite range reduction
  and a degree-13 Taylor polynomial), which IEEE 754 rounds the same way everywhere; numpy's own
  `np.exp` / `np.tanh` dispatch to SIMD implementations (e.g. AVX-512 SVML) that differ in the
  last bit from the scalar libm ones.
* **Noise is numpy's PCG64**, one `Generator` per stream from `SeedSequence(seed,
  spawn_key=(stream,))`, drawn as one [steps, act_dim] block of standard normals per stream. The
  Gymnasium env of a stream is reset with a seed from the same SeedSequence. Streams never share
  state, so splitting them over processes cannot change them.

The sampled action a = tanh(mean + std * noise) is rounded to float32 and that float32 value is
both recorded and sent to MuJoCo, so the file's actions are exactly the ones applied. What is left
machine-dependent: MuJoCo itself (pinned, deterministic C), and the rare standard-normal draws that
numpy's ziggurat computes through libm's log1p (about 1 in 10^4); a 1-ulp difference there changes
the float32 action only if it straddles a float32 rounding boundary (about 1 in 10^9).

This module imports numpy and Gymnasium only (no JAX), so worker processes start quickly and never
touch an accelerator.

It is deliberately not the rollout core that evaluation, coverage's Monte Carlo returns and the
bang-bang traces share (`cac_jax.evaluate.gym_episodes` / `mjx_episodes`): that one acts with the
JAX policy, whose float32 products may differ in the last bit between machines, and a dataset's
bytes must be the same on every machine (the content hash on its card).
"""
from __future__ import annotations

import math
import multiprocessing as mp
import os
import time
from typing import Callable, Optional, Sequence

import numpy as np

MAX_EPISODE_STEPS = 1000
# Gymnasium ids (kept here rather than imported from cac_jax.envs, whose package imports JAX).
GYM_IDS = {"hopper": "Hopper", "halfcheetah": "HalfCheetah", "walker2d": "Walker2d"}
PIECE_BITS = 22  # 2 * 22 + log2(512) = 53: exact dot products of up to 512 terms
MAX_K = 512
REFERENCE_KEY = 2 ** 31  # spawn_key prefix of reference-episode seeds (apart from stream indices)
_PROGRESS_EVERY = 500


# --- deterministic arithmetic --------------------------------------------------------------------


def split_pieces(a: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """(hi, lo) with a ~= hi + lo, each an integer of at most 22 bits times a power of two that is
    shared along `axis` (chosen from the largest |a| of that slice). float64 in and out."""
    m = np.max(np.abs(a), axis=axis, keepdims=True)
    e = np.frexp(m)[1]  # m < 2**e
    q_hi = np.ldexp(1.0, e - PIECE_BITS)
    hi = np.rint(a / q_hi) * q_hi
    q_lo = np.ldexp(1.0, e - 2 * PIECE_BITS)
    lo = np.rint((a - hi) / q_lo) * q_lo
    return hi, lo


class ExactDense:
    """y = x @ W + b for x [B, K] float64, computed exactly on the split pieces (see module doc).
    Each row's result depends on that row only, so batch size and composition do not matter."""

    def __init__(self, kernel: np.ndarray, bias: np.ndarray):
        w = np.asarray(kernel, np.float64)
        if w.ndim != 2 or w.shape[0] > MAX_K:
            raise ValueError(f"dense kernel of shape {w.shape}: need [K <= {MAX_K}, N]")
        hi, lo = split_pieces(w, axis=0)
        self.n = w.shape[1]
        self.w = np.ascontiguousarray(np.concatenate([hi, lo], axis=1))  # [K, 2N]
        self.b = np.asarray(bias, np.float64)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        hi, lo = split_pieces(x, axis=1)
        b = x.shape[0]
        p = np.concatenate([hi, lo], axis=0) @ self.w  # [2B, 2N], every entry exact
        n = self.n
        return ((p[:b, :n] + p[:b, n:]) + (p[b:, :n] + p[b:, n:])) + self.b


_LN2_HI = 6.93147180369123816490e-01  # ln 2 split so that k * _LN2_HI is exact for |k| < 2**20
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e+00
_EXPM1_COEFS = tuple(1.0 / math.factorial(n) for n in range(13, 0, -1))  # 1/13!, ..., 1/1!


def _reduce(x):
    k = np.rint(x * _INV_LN2)
    r = (x - k * _LN2_HI) - k * _LN2_LO  # |r| <= 0.35
    p = _EXPM1_COEFS[0]
    for c in _EXPM1_COEFS[1:]:
        p = p * r + c
    return k, p * r  # expm1(r), to ~1e-17


def det_exp(x: np.ndarray) -> np.ndarray:
    """exp(x) from basic IEEE operations only (bit-identical on every platform); |x| < 700."""
    k, em1 = _reduce(np.asarray(x, np.float64))
    return np.ldexp(1.0 + em1, k.astype(np.int64))


def det_tanh(x: np.ndarray) -> np.ndarray:
    """tanh(x) = -m / (2 + m), m = expm1(-2|x|), from basic IEEE operations only."""
    x = np.asarray(x, np.float64)
    k, em1 = _reduce(-2.0 * np.minimum(np.abs(x), 20.0))  # tanh(20) is 1.0 in float64
    ki = k.astype(np.int64)
    m = np.ldexp(em1, ki) + (np.ldexp(1.0, ki) - 1.0)  # expm1(-2|x|), exact rescaling
    return np.copysign(-m / (2.0 + m), x)


class NumpyActor:
    """The SAC tanh-Gaussian actor (ReLU MLP -> [mean, log_std], log_std clipped) evaluated with
    `ExactDense` layers. params: the actor's flax parameters ({'params': {'Dense_0': {'kernel',
    'bias'}, ...}} or the inner dict), as saved in datasets/policies/*.msgpack."""

    def __init__(self, params, log_std_min: float = -10.0, log_std_max: float = 2.0):
        layers = params.get("params", params)
        names = sorted(layers, key=lambda s: int(s.rsplit("_", 1)[1]))
        self.layers = [ExactDense(layers[n]["kernel"], layers[n]["bias"]) for n in names]
        self.act_dim = self.layers[-1].n // 2
        self.obs_dim = int(np.shape(layers[names[0]]["kernel"])[0])
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)

    def mean_log_std(self, obs: np.ndarray):
        h = np.asarray(obs, np.float64)
        for layer in self.layers[:-1]:
            h = np.maximum(layer(h), 0.0)
        out = self.layers[-1](h)
        a = self.act_dim
        return out[:, :a], np.clip(out[:, a:], self.log_std_min, self.log_std_max)

    def act(self, obs: np.ndarray, noise: Optional[np.ndarray]) -> np.ndarray:
        """float32 actions [B, A] for float32 observations [B, O]: tanh(mean + std * noise), or
        tanh(mean) when noise is None."""
        mean, log_std = self.mean_log_std(obs)
        u = mean if noise is None else mean + det_exp(log_std) * noise
        return det_tanh(u).astype(np.float32)


# --- seeds ---------------------------------------------------------------------------------------


def stream_seeds(seed: int, key: tuple) -> tuple[int, np.random.Generator]:
    """(Gymnasium reset seed, noise Generator) of one stream; key is (stream,) for dataset streams
    and (REFERENCE_KEY, episode) for reference episodes."""
    env_ss, noise_ss = np.random.SeedSequence(seed, spawn_key=tuple(key)).spawn(2)
    return int(env_ss.generate_state(1)[0]), np.random.Generator(np.random.PCG64(noise_ss))


# --- one worker: several streams in lockstep ------------------------------------------------------

_progress = None  # a shared counter in worker processes (set by _init_worker)


def _init_worker(counter):
    global _progress
    _progress = counter


def _tick(n: int, local: Optional[Callable]):
    if local is not None:
        local(n)
    elif _progress is not None:
        with _progress.get_lock():
            _progress.value += n


def run_streams(env_name: str, actor_spec: dict, keys: Sequence[tuple], steps: int, seed: int,
                deterministic: bool = False, one_episode: bool = False,
                progress: Optional[Callable] = None) -> dict:
    """Roll out len(keys) independent streams of `steps` env steps each, side by side.

    actor_spec: {"params": actor params (numpy), "log_std_min", "log_std_max"}.
    keys: each stream's seed key (see `stream_seeds`).
    one_episode: stop each stream at the end of its first episode (reference returns); then the
        result is {"returns" [S] float64, "lengths" [S] int64}.
    Otherwise returns D4RL arrays [S, steps, ...] (float32, bool flags); a stream's episodes reset
    at termination or after 1000 steps, and its last row is marked a timeout if not a terminal.
    """
    import gymnasium

    actor = NumpyActor(actor_spec["params"], actor_spec.get("log_std_min", -10.0),
                       actor_spec.get("log_std_max", 2.0))
    s_count = len(keys)
    envs, noise = [], []
    obs = np.zeros((s_count, actor.obs_dim), np.float32)
    for i, key in enumerate(keys):
        env_seed, rng = stream_seeds(seed, key)
        env = gymnasium.make(f"{GYM_IDS[env_name]}-v5", max_episode_steps=MAX_EPISODE_STEPS).unwrapped
        obs[i] = env.reset(seed=env_seed)[0]
        envs.append(env)
        noise.append(None if deterministic else rng.standard_normal((steps, actor.act_dim)))
    nq, nv = envs[0].model.nq, envs[0].model.nv
    if one_episode:
        returns = np.zeros(s_count, np.float64)
        lengths = np.zeros(s_count, np.int64)
        live = np.ones(s_count, bool)
    else:
        shape = lambda *tail: (s_count, steps) + tail
        rec = dict(observations=np.zeros(shape(actor.obs_dim), np.float32),
                   actions=np.zeros(shape(actor.act_dim), np.float32),
                   rewards=np.zeros(shape(), np.float32),
                   next_observations=np.zeros(shape(actor.obs_dim), np.float32),
                   terminals=np.zeros(shape(), bool), timeouts=np.zeros(shape(), bool),
                   qpos=np.zeros(shape(nq), np.float32), qvel=np.zeros(shape(nv), np.float32))
    ep_step = np.zeros(s_count, np.int64)
    pending = 0
    for t in range(steps):
        rows = np.flatnonzero(live) if one_episode else np.arange(s_count)
        if rows.size == 0:
            break
        z = None if deterministic else np.stack([noise[i][t] for i in rows])
        actions = actor.act(obs[rows], z)
        for j, i in enumerate(rows):
            env = envs[i]
            if not one_episode:
                rec["qpos"][i, t] = env.data.qpos
                rec["qvel"][i, t] = env.data.qvel
            next_obs, reward, terminated, _, _ = env.step(actions[j])
            ep_step[i] += 1
            timeout = ep_step[i] >= MAX_EPISODE_STEPS and not terminated
            if one_episode:
                returns[i] += reward
                lengths[i] += 1
                if terminated or timeout:
                    live[i] = False
                obs[i] = next_obs
                continue
            rec["observations"][i, t] = obs[i]
            rec["actions"][i, t] = actions[j]
            rec["rewards"][i, t] = reward
            rec["next_observations"][i, t] = next_obs
            rec["terminals"][i, t] = terminated
            rec["timeouts"][i, t] = timeout
            if terminated or timeout:
                next_obs = env.reset()[0]
                ep_step[i] = 0
            obs[i] = next_obs
        pending += rows.size
        if pending >= _PROGRESS_EVERY:
            _tick(pending, progress)
            pending = 0
    _tick(pending, progress)
    for env in envs:
        env.close()
    if one_episode:
        return {"returns": returns, "lengths": lengths}
    rec["timeouts"][:, -1] |= ~rec["terminals"][:, -1]  # the stream is cut here
    return rec


def _run_task(args):
    return run_streams(*args)


# --- many workers --------------------------------------------------------------------------------


def default_workers() -> int:
    return max(1, os.cpu_count() or 1)


def _child_env():
    """Environment for worker processes: no accelerator (they never need JAX, but a re-imported
    main module may import it) and single-threaded BLAS (one process per core already)."""
    return {"JAX_PLATFORMS": "cpu", "CUDA_VISIBLE_DEVICES": "", "OPENBLAS_NUM_THREADS": "1",
            "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def parallel_streams(env_name: str, actor_spec: dict, keys: Sequence[tuple], steps: int, seed: int,
                     workers: Optional[int] = None, deterministic: bool = False, one_episode: bool = False,
                     desc: str = "rollout", show_progress: bool = True) -> list[dict]:
    """`run_streams` over `keys` split into contiguous groups, one 'spawn' process per group (also
    for workers=1, so that BLAS runs single-threaded as `_child_env` asks). Returns the groups'
    results in order. Because each stream is computed from its own seed only, the results do not
    depend on `workers`."""
    from tqdm.auto import tqdm

    workers = max(1, min(int(workers or default_workers()), len(keys)))
    groups = [list(g) for g in np.array_split(np.arange(len(keys)), workers) if len(g)]
    tasks = [(env_name, actor_spec, [tuple(keys[i]) for i in g], steps, seed, deterministic, one_episode)
             for g in groups]
    total = len(keys) * steps
    bar = tqdm(total=total, desc=desc, unit="step", unit_scale=True, disable=not show_progress,
               bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_fmt}]")
    try:
        ctx = mp.get_context("spawn")
        counter = ctx.Value("q", 0)
        saved = {k: os.environ.get(k) for k in _child_env()}
        os.environ.update(_child_env())
        try:
            pool = ctx.Pool(workers, initializer=_init_worker, initargs=(counter,))
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        with pool:
            pending = pool.map_async(_run_task, tasks, chunksize=1)
            while not pending.ready():
                pending.wait(0.5)
                bar.update(counter.value - bar.n)
            results = pending.get()
        bar.update(total - bar.n)
        return results
    finally:
        bar.close()


def rollout(env_name: str, actor_spec: dict, num_transitions: int, num_streams: int, seed: int,
            workers: Optional[int] = None, show_progress: bool = True) -> dict:
    """D4RL arrays of `num_streams` streams of num_transitions / num_streams steps, stream after
    stream (stream i = rows [i * steps, (i + 1) * steps)); qpos/qvel under those names."""
    if num_transitions % num_streams:
        raise ValueError(f"transitions ({num_transitions}) must be a multiple of the number of streams "
                         f"({num_streams})")
    steps = num_transitions // num_streams
    parts = parallel_streams(env_name, actor_spec, [(i,) for i in range(num_streams)], steps, seed,
                             workers, desc=f"rollout {env_name}", show_progress=show_progress)
    return {k: np.concatenate([p[k] for p in parts]).reshape((num_transitions,) + parts[0][k].shape[2:])
            for k in parts[0]}


def reference_episodes(env_name: str, actor_spec: dict, episodes: int, seed: int, deterministic: bool,
                       workers: Optional[int] = None, show_progress: bool = True) -> dict:
    """Returns and lengths of `episodes` independent episodes (at most 1000 steps) of the actor,
    episode j seeded by (REFERENCE_KEY, j); deterministic=True uses tanh(mean) from the same start
    states. {"returns": [E] float64, "lengths": [E] int64}."""
    keys = [(REFERENCE_KEY, j) for j in range(episodes)]
    parts = parallel_streams(env_name, actor_spec, keys, MAX_EPISODE_STEPS, seed, workers,
                             deterministic=deterministic, one_episode=True,
                             desc=f"reference {'deterministic' if deterministic else 'stochastic'}",
                             show_progress=show_progress)
    return {k: np.concatenate([p[k] for p in parts]) for k in ("returns", "lengths")}


def summarize_returns(returns: np.ndarray, lengths: np.ndarray, deterministic: bool,
                      normalize: Optional[Callable] = None) -> dict:
    """Mean, std, standard error (std / sqrt(n), ddof=1) and the normalized mean and its SE."""
    r = np.asarray(returns, np.float64)
    n = r.size
    std = float(r.std(ddof=1)) if n > 1 else 0.0
    out = {"actions": "deterministic (tanh of the mean)" if deterministic else "stochastic (sampled)",
           "episodes": int(n), "return_mean": float(r.mean()), "return_std": std,
           "return_se": std / math.sqrt(n), "length_mean": float(np.mean(lengths))}
    if normalize is not None:
        out["normalized_mean"] = float(normalize(out["return_mean"]))
        out["normalized_se"] = float(normalize(out["return_se"]) - normalize(0.0))
    return out


def timed(fn, *args, **kwargs):
    start = time.time()
    out = fn(*args, **kwargs)
    return out, time.time() - start
