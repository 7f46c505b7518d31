"""Policy evaluation: undiscounted episode returns, lengths and D4RL-normalized scores.

Two backends behind one API:
  "mjx": every episode in one vmapped batch, one `lax.scan` over `max_steps` env steps, vmapped
         over a seed axis of policy parameters (solo evaluation is one seed), jitted once per
         (policy, env, version, num_episodes, max_steps, options) and cached, with the policy
         parameters passed as an argument (new params during training do not retrace).
         An episode stops accumulating reward and length at its first terminal step.
  "gym": a CPU loop over Gymnasium envs (C MuJoCo), one jitted policy call per step on the
         observations of all episodes ([N, obs_dim], finished ones padded) so it compiles once.
  "auto": "mjx" on a GPU, "gym" otherwise (MJX with Gymnasium's RK4 models is slow on a CPU).

The episode loops themselves are `mjx_episodes` (one lax.scan) and `gym_episodes` (Gymnasium envs
in lockstep), optionally recording every step (`Trace`): evaluation here, coverage's Monte Carlo
returns (`cac_jax.coverage.returns`) and the bang-bang traces (`cac_jax.bangbang.corners`) all roll
out through them. Dataset generation does not: its rollout (`cac_jax.generation.rollout`) is a
numpy-only actor whose bytes must be the same on every machine.

A policy is `policy(params, obs [..., obs_dim], key=None) -> action [..., act_dim]` in [-1, 1]
(deterministic when key is None; see `cac_jax.types.Agent`).
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cac_jax.envs import ENV_NAMES, make_env, make_gym_env, normalized_score

Policy = Callable[..., jax.Array]
BACKENDS = ("auto", "mjx", "gym")
# Constructor options that only the MJX envs understand (not passed to gymnasium.make).
_MJX_ONLY_OPTIONS = ("solver_iterations", "ls_iterations")


class EvalResult(NamedTuple):
    """Evaluation of N episodes (or S seeds x N episodes for `evaluate_seeds`).

    returns:         [N] (or [S, N]) float64 undiscounted episode returns
    lengths:         [N] (or [S, N]) int64 episode lengths, each in [1, max_steps]
    mean_return:     float (or [S]) mean over episodes
    std_return:      float (or [S]) std over episodes (ddof=0)
    normalized_mean: float (or [S]) D4RL-normalized mean return
    normalized_std:  float (or [S]) std of the per-episode normalized scores
    """

    returns: np.ndarray
    lengths: np.ndarray
    mean_return: Any
    std_return: Any
    normalized_mean: Any
    normalized_std: Any


def _summarize(env_name: str, returns, lengths) -> EvalResult:
    returns = np.asarray(returns, np.float64)
    lengths = np.asarray(lengths, np.int64)
    scores = normalized_score(env_name, returns)

    def stat(fn, x):
        value = fn(x, axis=-1)
        return float(value) if np.ndim(value) == 0 else value

    return EvalResult(returns, lengths, stat(np.mean, returns), stat(np.std, returns),
                      stat(np.mean, scores), stat(np.std, scores))


def resolve_backend(backend: str) -> str:
    """"auto" -> "mjx" on a GPU, else "gym"; "mjx" / "gym" unchanged; anything else is a ValueError."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; known backends: {list(BACKENDS)}")
    if backend == "auto":
        return "mjx" if jax.default_backend() == "gpu" else "gym"
    return backend


def _check_args(env_name: str, num_episodes: int, max_steps: int):
    if env_name not in ENV_NAMES:
        raise ValueError(f"unknown env {env_name!r}; known envs: {list(ENV_NAMES)}")
    if int(num_episodes) < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if int(max_steps) < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")


def _raw_key(key: jax.Array) -> jax.Array:
    """A uint32 [..., 2] key whether the caller passed `jax.random.key` or `PRNGKey`."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


# --- the episode loops ---------------------------------------------------------------------------

class Trace(NamedTuple):
    """Every step of N episodes, [N, T, ...] with T = max_steps, when a rollout records them.

    obs: the observation acted on; act: the action as the policy returned it; rew: the reward;
    next_obs: the observation after the step; term: a true termination (not a time-limit cut);
    alive: the episode was still running before this step (the step is part of it). Entries where
    alive is False belong to no episode (finished MJX episodes keep simulating; the Gymnasium loop
    stops once every episode is over): mask them.
    """

    obs: Any
    act: Any
    rew: Any
    next_obs: Any
    term: Any
    alive: Any


def mjx_episodes(env, policy: Policy, params, state, key, max_steps: int, deterministic: bool = True,
                 record: bool = False):
    """N episodes of the MJX `env` from its batched state (`state.obs` [N, obs_dim]) for `max_steps`
    steps in one lax.scan; traceable (callers jit). Reward and length stop accumulating after an
    episode's first terminal (the physics of finished episodes keeps running, masked out, because
    under vmap a branch would cost the same). key: split into one key per step, and with
    `deterministic=False` each step's into one per episode for the policy.
    Returns (returns [N] f32, lengths [N] i32, Trace or None)."""
    num_episodes = state.obs.shape[0]
    step = jax.vmap(env.step)

    def body(carry, step_key):
        state, returns, lengths, alive = carry
        if deterministic:
            action = policy(params, state.obs)
        else:
            action = jax.vmap(lambda o, k: policy(params, o, k))(state.obs, jax.random.split(step_key, num_episodes))
        nxt = step(state, action)
        # where, not multiply: a finished episode's physics may drift to inf/nan.
        returns = returns + jnp.where(alive, nxt.reward, 0.0)
        lengths = lengths + alive.astype(jnp.int32)
        row = Trace(state.obs, action, nxt.reward, nxt.obs, nxt.done > 0, alive) if record else None
        alive = alive & (nxt.done == 0)
        return (nxt, returns, lengths, alive), row

    carry = (state, jnp.zeros((num_episodes,), jnp.float32), jnp.zeros((num_episodes,), jnp.int32),
             jnp.ones((num_episodes,), bool))
    (_, returns, lengths, _), rows = jax.lax.scan(body, carry, jax.random.split(key, max_steps))
    return returns, lengths, (jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), rows) if record else None)


def gym_episodes(envs, obs, act: Callable, max_steps: int, record: bool = False,
                 to_env_action: Callable | None = None):
    """N Gymnasium envs stepped in lockstep until every episode is over, at most `max_steps` steps.

    envs: N envs already reset (closed on return); obs: [N, obs_dim] their first observations.
    act(t, obs [N, obs_dim] float32, prev) -> actions [N, act_dim]: one call per step on the whole
    batch (finished rows keep their last observation: one shape, one compile); prev is the previous
    step's actions (None at t = 0), for policies with memory. An episode ends when its env reports
    terminated or truncated (its TimeLimit). to_env_action(a [act_dim]) -> what env.step takes.
    Returns (returns [N] float64 summed step by step, lengths [N] int64, Trace of numpy arrays or None).
    """
    num = len(envs)
    obs = np.array(obs, np.float32)
    returns, lengths = np.zeros(num, np.float64), np.zeros(num, np.int64)
    alive = np.ones(num, bool)
    trace, prev = None, None
    try:
        for t in range(max_steps):
            if not alive.any():
                break
            actions = np.asarray(act(t, obs, prev))
            if record:
                if trace is None:
                    trace = Trace(np.zeros((num, max_steps) + obs.shape[1:], np.float32),
                                  np.zeros((num, max_steps) + actions.shape[1:], actions.dtype),
                                  np.zeros((num, max_steps), np.float64), np.zeros((num, max_steps) + obs.shape[1:],
                                                                                   np.float32),
                                  np.zeros((num, max_steps), bool), np.zeros((num, max_steps), bool))
                trace.obs[:, t], trace.act[:, t], trace.alive[:, t] = obs, actions, alive
            for i in np.flatnonzero(alive):
                o, r, terminated, truncated, _ = envs[i].step(actions[i] if to_env_action is None
                                                              else to_env_action(actions[i]))
                obs[i] = o
                returns[i] += r
                lengths[i] += 1
                if record:
                    trace.rew[i, t], trace.term[i, t] = r, terminated
                if terminated or truncated:
                    alive[i] = False
            if record:
                trace.next_obs[:, t] = obs
            prev = actions
    finally:
        for env in envs:
            env.close()
    return returns, lengths, trace


# --- MJX backend ------------------------------------------------------------------------------

def make_mjx_rollout(policy: Policy, env_name: str, num_episodes: int, max_steps: int = 1000,
                     version: str = "v5", deterministic: bool = True, **env_options):
    """An un-jitted `rollout(params, key) -> (returns [N] f32, lengths [N] i32)` on MJX.

    All N episodes start from `env.reset` with independent keys split from `key` and run in one
    vmapped batch for `max_steps` steps (`mjx_episodes`). With `deterministic=False` the policy gets
    a fresh key per step ([N] keys, one per episode).
    """
    _check_args(env_name, num_episodes, max_steps)
    env = make_env(env_name, version=version, backend="mjx", **env_options)
    reset = jax.vmap(env.reset)

    def rollout(params, key):
        reset_key, policy_key = jax.random.split(_raw_key(key))
        state = reset(jax.random.split(reset_key, num_episodes))
        returns, lengths, _ = mjx_episodes(env, policy, params, state, policy_key, max_steps, deterministic)
        return returns, lengths

    return rollout


# Compiled rollouts by (policy, env, version, N, max_steps, deterministic, options, compiler options).
# Bounded, oldest out first: callers that wrap their policy in a fresh closure per call would
# otherwise keep every compiled program alive.
_MJX_CACHE: dict = {}
_CACHE_SIZE = 32


def _remember(cache: dict, key, value):
    if len(cache) >= _CACHE_SIZE:
        cache.pop(next(iter(cache)))
    cache[key] = value
    return value


def _compiled_mjx_rollout(policy, env_name, num_episodes, max_steps, version, deterministic,
                          env_options, compiler_options=None):
    """The cached jitted rollout of S seeds: vmap over (params [S, ...], keys [S, 2]).

    Solo evaluation is the S = 1 case, so there is one kind of MJX program (S is part of its shape).
    compiler_options: XLA options for this program (jax.jit's), e.g. a CPU optimisation level.
    """
    compiler_options = dict(compiler_options or {})
    cache_key = (policy, env_name, version, int(num_episodes), int(max_steps), bool(deterministic),
                 tuple(sorted(env_options.items())), tuple(sorted(compiler_options.items())))
    if cache_key not in _MJX_CACHE:
        rollout = make_mjx_rollout(policy, env_name, num_episodes, max_steps, version,
                                   deterministic, **env_options)
        jitted = jax.jit(jax.vmap(rollout), compiler_options=compiler_options or None)
        return _remember(_MJX_CACHE, cache_key, jitted)
    return _MJX_CACHE[cache_key]


# --- Gym backend ------------------------------------------------------------------------------

_POLICY_CACHE: dict = {}


def _jitted_policy(policy, deterministic: bool):
    """jit(policy) on an [N, obs_dim] batch, cached so repeated evaluations do not retrace."""
    if (policy, deterministic) not in _POLICY_CACHE:
        if deterministic:
            fn = lambda p, o: policy(p, o)
        else:
            fn = lambda p, o, k: jax.vmap(lambda oi, ki: policy(p, oi, ki))(
                o, jax.random.split(k, o.shape[0]))
        return _remember(_POLICY_CACHE, (policy, deterministic), jax.jit(fn))
    return _POLICY_CACHE[(policy, deterministic)]


def _gym_rollout(policy, params, env_name, num_episodes, max_steps, key, version, deterministic,
                 env_options):
    """Returns ([N] returns, [N] lengths) from N Gymnasium envs stepped in lockstep."""
    options = {k: v for k, v in env_options.items() if k not in _MJX_ONLY_OPTIONS}
    envs = [make_gym_env(env_name, version, max_episode_steps=max_steps, **options)
            for _ in range(num_episodes)]
    reset_key, policy_key = jax.random.split(_raw_key(key))
    seeds = np.asarray(jax.random.randint(reset_key, (num_episodes,), 0, 2**31 - 1))
    obs = np.stack([env.reset(seed=int(s))[0] for env, s in zip(envs, seeds)]).astype(np.float32)
    jitted = _jitted_policy(policy, deterministic)
    if deterministic:
        act = lambda t, o, prev: jitted(params, o)
    else:
        act = lambda t, o, prev: jitted(params, o, jax.random.fold_in(policy_key, t))
    returns, lengths, _ = gym_episodes(envs, obs, act, max_steps)
    return returns, lengths


# --- public API -------------------------------------------------------------------------------

def evaluate(policy: Policy, params, env_name: str, num_episodes: int, key: jax.Array,
             backend: str = "auto", max_steps: int = 1000, version: str = "v5",
             deterministic: bool = True, env_options: dict | None = None,
             compiler_options: dict | None = None) -> EvalResult:
    """Evaluate one policy over `num_episodes` episodes of at most `max_steps` steps.

    policy: `policy(params, obs [..., obs_dim], key=None) -> action [..., act_dim]`; keep passing
      the same function object so the MJX backend reuses its compiled rollout.
    params: the policy parameters (a pytree; an argument of the compiled rollout, not a constant).
    env_name: "hopper", "halfcheetah" or "walker2d".
    key: PRNG key for the start states (and the policy's noise if not deterministic). The same
      key gives the same result on the same backend; the two backends draw different start states.
    backend: "auto" (mjx on GPU, else gym), "mjx" or "gym".
    env_options: Gymnasium-style constructor keywords for both backends (e.g.
      {"reset_noise_scale": 0.0}); "solver_iterations"/"ls_iterations" only affect MJX.
    compiler_options: XLA options for the MJX program (`jax.jit`'s), e.g.
      {"xla_backend_optimization_level": 1}; ignored by the gym backend.

    It is `evaluate_seeds` of a one-seed stack (the same code and, on MJX, the same kind of
    program). Returns an `EvalResult` with [N] returns and lengths and float summaries.
    """
    _check_args(env_name, num_episodes, max_steps)
    one_seed = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], params)
    returns, lengths = _seed_rollouts(policy, one_seed, 1, _raw_key(key)[None], env_name, num_episodes,
                                      backend, max_steps, version, deterministic, env_options,
                                      compiler_options)
    return _summarize(env_name, returns[0], lengths[0])


def evaluate_seeds(policy: Policy, params, env_name: str, num_episodes: int, key: jax.Array,
                   backend: str = "auto", max_steps: int = 1000, version: str = "v5",
                   deterministic: bool = True, env_options: dict | None = None,
                   compiler_options: dict | None = None) -> EvalResult:
    """Evaluate S independently trained policies (a vmapped run's params) in one call.

    params: a pytree whose leaves all have a leading seed axis [S, ...].
    key: one key (every seed is evaluated from the same N start states, so differences between
      seeds are differences between policies) or S keys [S] / [S, 2] (one per seed).
    Seed i's results equal `evaluate(policy, params_i, ..., key or key[i])`.
    compiler_options: as for `evaluate`.

    Returns an `EvalResult` with [S, N] returns and lengths and [S] summaries. On MJX it is one
    compiled call for all S x N episodes; on gym a loop over seeds.
    """
    _check_args(env_name, num_episodes, max_steps)
    leaves = jax.tree_util.tree_leaves(params)
    if not leaves:
        raise ValueError("params has no arrays; evaluate_seeds needs a leading seed axis")
    num_seeds = int(np.shape(leaves[0])[0]) if np.ndim(leaves[0]) else 0
    if num_seeds < 1 or any(np.ndim(x) == 0 or np.shape(x)[0] != num_seeds for x in leaves):
        raise ValueError("every leaf of params needs the same leading seed axis [S, ...]; "
                         f"got shapes {[np.shape(x) for x in leaves]}")
    raw = _raw_key(key)
    per_seed_keys = raw.ndim == 2
    if per_seed_keys and raw.shape[0] != num_seeds:
        raise ValueError(f"got {raw.shape[0]} keys for {num_seeds} seeds")
    # A shared key is broadcast to one per seed, so both cases are the same compiled program.
    seed_keys = raw if per_seed_keys else jnp.broadcast_to(raw, (num_seeds,) + raw.shape)
    returns, lengths = _seed_rollouts(policy, params, num_seeds, seed_keys, env_name, num_episodes, backend,
                                      max_steps, version, deterministic, env_options, compiler_options)
    return _summarize(env_name, returns, lengths)


def _seed_rollouts(policy, params, num_seeds, seed_keys, env_name, num_episodes, backend, max_steps,
                   version, deterministic, env_options, compiler_options):
    """([S, N] returns, [S, N] lengths) of S stacked params, seed i from seed_keys[i] ([S, 2])."""
    env_options = dict(env_options or {})
    if resolve_backend(backend) == "mjx":
        rollout = _compiled_mjx_rollout(policy, env_name, num_episodes, max_steps, version,
                                        deterministic, env_options, compiler_options)
        return jax.device_get(rollout(params, seed_keys))
    results = [_gym_rollout(policy, jax.tree_util.tree_map(lambda x: x[i], params), env_name,
                            num_episodes, max_steps, seed_keys[i], version, deterministic, env_options)
               for i in range(num_seeds)]
    return np.stack([r for r, _ in results]), np.stack([n for _, n in results])
