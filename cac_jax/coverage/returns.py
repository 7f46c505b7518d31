"""Monte Carlo returns of a policy: rollouts in Gymnasium (CPU, optionally restarted at given
qpos / qvel) or in MJX (vmapped, one lax.scan), and the discounted return G_t of every step."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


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
