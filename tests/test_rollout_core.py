"""The one Gymnasium episode loop (`cac_jax.evaluate.gym_episodes`) behind evaluation, coverage's
Monte Carlo returns and the bang-bang traces: equal to a plain one-episode-at-a-time loop, and the
three callers keep the numbers their own loops gave before they shared it (CPU, Gymnasium hopper)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cac_jax import evaluate as ev
from cac_jax import normalization
from cac_jax.envs import make_gym_env

# elementwise (no sums), so its float32 actions are the same for any batch shape, jitted or not
GAIN = np.float32(3.0)


def policy(p, obs, key=None):
    a = jnp.clip(obs[..., 2:5] * p, -1.0, 1.0)
    if key is not None:
        a = jnp.clip(a + 0.5 * jax.random.uniform(key, a.shape, minval=-1, maxval=1), -1, 1)
    return a


def np_policy(obs):
    return np.clip(np.asarray(obs, np.float32)[..., 2:5] * GAIN, -1.0, 1.0)


def memory_act(t, obs, prev):
    """A policy with memory (what the bang-bang hysteresis rule needs): half the previous action."""
    a = np_policy(obs)
    return a if prev is None else (0.5 * (a + prev)).astype(np.float32)


def one_episode(seed, time_limit, max_steps):
    """The reference: one env, stepped until it terminates, is cut by its TimeLimit or max_steps."""
    env = make_gym_env("hopper", max_episode_steps=time_limit)
    obs = np.asarray(env.reset(seed=seed)[0], np.float32)
    prev, total, rows = None, 0.0, []
    for t in range(max_steps):
        a = memory_act(t, obs[None], None if prev is None else prev[None])[0]
        nxt, r, terminated, truncated, _ = env.step(a)
        nxt = np.asarray(nxt, np.float32)
        rows.append((obs, a, r, nxt, terminated))
        total += r
        obs, prev = nxt, a
        if terminated or truncated:
            break
    env.close()
    return total, rows


@pytest.mark.parametrize("time_limit, max_steps", [(30, 50), (60, 32)])  # cut by TimeLimit / max_steps
def test_gym_episodes_matches_one_episode_at_a_time(time_limit, max_steps):
    seeds = [0, 1, 2, 3]
    envs = [make_gym_env("hopper", max_episode_steps=time_limit) for _ in seeds]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, seeds)])
    returns, lengths, trace = ev.gym_episodes(envs, obs, memory_act, max_steps, record=True)
    assert trace.obs.shape == (4, max_steps, 11) and trace.act.shape == (4, max_steps, 3)
    ends = set()
    for i, s in enumerate(seeds):
        total, rows = one_episode(s, time_limit, max_steps)
        assert returns[i] == total and lengths[i] == len(rows)
        np.testing.assert_array_equal(trace.alive[i], np.arange(max_steps) < len(rows))
        for t, (o, a, r, nxt, term) in enumerate(rows):
            np.testing.assert_array_equal(trace.obs[i, t], o)
            np.testing.assert_array_equal(trace.act[i, t], a)
            np.testing.assert_array_equal(trace.next_obs[i, t], nxt)
            assert trace.rew[i, t] == r and trace.term[i, t] == term
        ends.add("terminal" if rows[-1][4] else "cut")
    assert ends == {"terminal", "cut"}  # both ways an episode ends are exercised
    # without record: the same returns and lengths, no trace
    envs = [make_gym_env("hopper", max_episode_steps=time_limit) for _ in seeds]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, seeds)])
    r2, l2, none = ev.gym_episodes(envs, obs, memory_act, max_steps)
    assert none is None and np.array_equal(r2, returns) and np.array_equal(l2, lengths)


# What each caller's own loop returned before they shared gym_episodes (same seeds and policy).
BEFORE = {
    "evaluate": ([25.023276654526796, 25.618059487063572, 24.91118822217347], [25, 25, 25]),
    "evaluate stochastic": ([17.359273522880976, 29.02115245162764, 23.027743661262882], [24, 25, 21]),
    "rollouts_gym": ([9.01513558280464, 12.733756119333318, 7.435293096485367], [18, 19, 11]),
    "gym_trace_rollout": ([19.08780288696289, 18.767250061035156, 19.953704833984375], [20, 20, 20]),
}


def test_callers_keep_the_numbers_of_their_former_loops():
    from cac_jax.bangbang.corners import gym_trace_rollout
    from cac_jax.coverage.returns import rollouts_gym

    got = {}
    for name, det in (("evaluate", True), ("evaluate stochastic", False)):
        r = ev.evaluate(policy, GAIN, "hopper", 3, jax.random.PRNGKey(0), backend="gym", max_steps=25,
                        deterministic=det)
        got[name] = (r.returns, r.lengths)
    stats = normalization.identity(11)
    roll = rollouts_gym("hopper", policy, GAIN, stats, 3, 25, 1, None, True)
    got["rollouts_gym"] = (np.where(roll["alive"], roll["rew"], 0.0).sum(1), roll["alive"].sum(1))
    assert roll["term"][roll["alive"]].sum() == 3  # every episode ends in a terminal (no time limit inside)

    def act(obs, prev, first):
        a = np.asarray(policy(GAIN, jnp.asarray(obs)))
        return a if first else 0.5 * (a + prev)

    tr = gym_trace_rollout(lambda: make_gym_env("hopper", max_episode_steps=20), act, 1, 3, 25, 3, seed=4)
    got["gym_trace_rollout"] = (tr.returns[0], tr.lengths[0])
    for name, (returns, lengths) in BEFORE.items():
        np.testing.assert_allclose(got[name][0], returns, rtol=1e-6, err_msg=name)
        np.testing.assert_array_equal(got[name][1], lengths, err_msg=name)
