"""Evaluation: scores, both backends on policies with known behaviour, the seed axis, caching.

Every MJX test evaluates the same three stacked policies (SEED_PARAMS, in some order) with the same
(env, N, max_steps, options), so the module compiles one MJX program, for speed (xla_cpu.py).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cac_jax import evaluate as ev
from cac_jax.envs import REF_SCORES, normalized_score
from xla_cpu import LONG_RUNNING

ENV, N, MAX_STEPS = "hopper", 2, 100
OBS_DIM, ACT_DIM = 11, 3
NO_NOISE = {"reset_noise_scale": 0.0}  # both backends start exactly at qpos0, qvel 0
# At the suite's level 0 (conftest.py) each further call of this module's MJX rollout runs for
# 5.4 s, at xla_cpu.LONG_RUNNING for 1.4 s (xla_cpu.py).
MJX = dict(backend="mjx", max_steps=MAX_STEPS, env_options=NO_NOISE, compiler_options=LONG_RUNNING)


def linear_policy(params, obs, key=None):
    """tanh(obs @ w + b): [..., 11] -> [..., 3]. w = 0 makes it a constant-action policy."""
    del key
    return jnp.tanh(obs @ params["w"] + params["b"])


def noisy_linear_policy(params, obs, key=None):
    """linear_policy plus N(0, 0.3^2) action noise when a key is given."""
    mean = obs @ params["w"] + params["b"]
    if key is None:
        return jnp.tanh(mean)
    return jnp.tanh(mean + 0.3 * jax.random.normal(key, mean.shape))


def constant(action: float):
    return {"w": jnp.zeros((OBS_DIM, ACT_DIM)), "b": jnp.full((ACT_DIM,), np.arctanh(action))}


def random_linear(seed: int, scale: float = 0.05):
    w = jax.random.normal(jax.random.PRNGKey(seed), (OBS_DIM, ACT_DIM)) * scale
    return {"w": w, "b": jnp.zeros((ACT_DIM,))}


def gym_reference(action: float, max_steps: int = MAX_STEPS):
    """(return, length) of a constant action in Gymnasium's Hopper-v5 from the noise-free start."""
    import gymnasium

    env = gymnasium.make("Hopper-v5", reset_noise_scale=0.0, max_episode_steps=max_steps)
    env.reset(seed=0)
    total, length = 0.0, 0
    for _ in range(max_steps):
        _, reward, terminated, truncated, _ = env.step(np.full(ACT_DIM, action, np.float32))
        total, length = total + reward, length + 1
        if terminated or truncated:
            break
    return total, length


# --- normalized score -------------------------------------------------------------------------

def test_normalized_score_golden_values():
    assert normalized_score("hopper", 3234.3) == pytest.approx(100.0, abs=1e-9)
    assert normalized_score("hopper", -20.272305) == pytest.approx(0.0, abs=1e-9)
    # Halfway between the references is 50 (hand: (-280.178953 + 12135.0) / 2 = 5927.4105235).
    assert normalized_score("halfcheetah", 5927.4105235) == pytest.approx(50.0, abs=1e-9)
    # walker2d: 100 * (1000 - 1.629008) / (4592.3 - 1.629008) = 99837.0992 / 4590.670992
    assert normalized_score("walker2d", 1000.0) == pytest.approx(21.747823, abs=1e-5)
    scores = normalized_score("hopper-medium-replay", np.array([[3234.3, -20.272305]]))
    assert scores.shape == (1, 2)
    np.testing.assert_allclose(scores, [[100.0, 0.0]], atol=1e-9)
    assert REF_SCORES["walker2d"] == (1.629008, 4592.3)
    with pytest.raises(ValueError, match="known environments"):
        normalized_score("ant", 1.0)


# --- backends agree on policies with known behaviour -------------------------------------------

@pytest.mark.parametrize("action", [0.0, 0.5])
def test_backends_agree_on_constant_actions(action, mjx_seeds):
    """From the same (noise-free) start: zero action keeps the hopper up for all 100 steps; 0.5
    topples it (Gymnasium terminates it at step 27). Both backends give Gymnasium's return and
    length, so the MJX scan stops counting at the terminal step."""
    ref_return, ref_length = gym_reference(action)
    gym = ev.evaluate(linear_policy, constant(action), ENV, N, jax.random.PRNGKey(0), backend="gym",
                      max_steps=MAX_STEPS, env_options=NO_NOISE)
    assert gym.returns.shape == gym.lengths.shape == (N,)
    assert gym.mean_return == pytest.approx(float(np.mean(gym.returns)))
    assert gym.normalized_mean == pytest.approx(normalized_score(ENV, gym.mean_return))
    row = SEED_ACTIONS.index(action)
    mjx = ev.EvalResult(*(np.asarray(field)[row] for field in mjx_seeds["in order"]))
    for backend, result in (("gym", gym), ("mjx", mjx)):
        np.testing.assert_array_equal(result.lengths, ref_length, err_msg=backend)
        np.testing.assert_allclose(result.returns, ref_return, rtol=2e-3, err_msg=backend)
        assert result.std_return == pytest.approx(0.0, abs=1e-3)  # identical starts
    if action == 0.0:
        assert ref_length == MAX_STEPS  # truncated, never terminated
    else:
        assert ref_length < MAX_STEPS


def test_gym_returns_and_lengths_are_gymnasiums_own_episodes():
    """Gym backend with reset noise and a random linear policy: each episode's return and length are
    those of a plain Gymnasium loop here, from the start seeds the key draws (`_gym_rollout`: the first
    half of split(key), randint in [0, 2^31 - 1)) and the policy in numpy float32."""
    import gymnasium
    params = random_linear(0, scale=0.5)
    result = ev.evaluate(linear_policy, params, ENV, 5, jax.random.PRNGKey(1), backend="gym", max_steps=40)
    w, b = np.asarray(params["w"], np.float32), np.asarray(params["b"], np.float32)
    seeds = np.asarray(jax.random.randint(jax.random.split(jax.random.PRNGKey(1))[0], (5,), 0, 2**31 - 1))
    want_returns, want_lengths = [], []
    for seed in seeds:
        env = gymnasium.make("Hopper-v5", max_episode_steps=40)
        obs, _ = env.reset(seed=int(seed))
        total, length, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(np.tanh(obs.astype(np.float32) @ w + b))
            total, length, done = total + reward, length + 1, terminated or truncated
        env.close()
        want_returns.append(total)
        want_lengths.append(length)
    np.testing.assert_array_equal(result.lengths, want_lengths)
    np.testing.assert_allclose(result.returns, want_returns, rtol=1e-4)
    assert len(set(want_lengths)) > 1  # some episodes terminate early: the length is the episode's own
    assert result.normalized_std == pytest.approx(np.std(normalized_score(ENV, np.asarray(want_returns))), rel=1e-4)
    assert result.normalized_std == pytest.approx(
        np.std(normalized_score(ENV, result.returns)), rel=1e-9)


def test_gym_backend_deterministic_given_key():
    params = random_linear(2, scale=0.3)
    a = ev.evaluate(linear_policy, params, ENV, 3, jax.random.PRNGKey(5), backend="gym",
                    max_steps=30)
    b = ev.evaluate(linear_policy, params, ENV, 3, jax.random.key(5), backend="gym", max_steps=30)
    c = ev.evaluate(linear_policy, params, ENV, 3, jax.random.PRNGKey(6), backend="gym",
                    max_steps=30)
    np.testing.assert_array_equal(a.returns, b.returns)  # typed and raw keys agree
    assert not np.allclose(a.returns, c.returns)  # another key, other start states
    assert len(set(np.round(a.returns, 6))) == 3  # independent start states per episode
    # Stochastic actions: reproducible given the key, and not the deterministic result.
    stochastic = [ev.evaluate(noisy_linear_policy, params, ENV, 3, jax.random.PRNGKey(5),
                              backend="gym", max_steps=30, deterministic=False)
                  for _ in range(2)]
    np.testing.assert_array_equal(stochastic[0].returns, stochastic[1].returns)
    assert not np.allclose(stochastic[0].returns, a.returns)


# --- seed axis --------------------------------------------------------------------------------

def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


# The MJX module's three policies: constant actions with known episodes, then a random linear one.
SEED_ACTIONS = (0.0, 0.5)
SEED_PARAMS = [constant(0.0), constant(0.5), random_linear(4, scale=0.2)]


@pytest.fixture(scope="module")
def mjx_seeds():
    """evaluate_seeds of SEED_PARAMS on MJX, in order and rotated by one (one compiled program)."""
    run = lambda params: ev.evaluate_seeds(linear_policy, _stack(params), ENV, N, jax.random.PRNGKey(7), **MJX)
    return {"in order": run(SEED_PARAMS), "rotated": run(SEED_PARAMS[1:] + SEED_PARAMS[:1])}


def test_mjx_seed_axis_rows_are_independent_policies(mjx_seeds):
    """[S, N] results with [S] summaries; row i depends on params_i only: rotating the stack
    rotates the rows (up to float reassociation; a rotation, unlike a reversal, also catches rows
    coming back in reverse), and the seeds really differ."""
    seeds, rotated = mjx_seeds["in order"], mjx_seeds["rotated"]
    assert seeds.returns.shape == seeds.lengths.shape == (3, N)
    assert np.shape(seeds.mean_return) == np.shape(seeds.normalized_mean) == (3,)
    np.testing.assert_array_equal(seeds.lengths, np.roll(rotated.lengths, 1, axis=0))
    np.testing.assert_allclose(seeds.returns, np.roll(rotated.returns, 1, axis=0), rtol=1e-4)
    np.testing.assert_allclose(seeds.mean_return, np.mean(seeds.returns, axis=1), rtol=1e-12)
    assert not np.allclose(seeds.returns[0], seeds.returns[2])


def test_gym_seed_axis_matches_solo_calls():
    """evaluate_seeds on S stacked params gives [S, N]; row i equals evaluate(params_i), and with S
    keys, seed i uses key i (with reset noise, so that the keys matter)."""
    solo_params = [constant(0.5), random_linear(3), random_linear(4, scale=0.2)]
    key = jax.random.PRNGKey(7)
    options = dict(backend="gym", max_steps=MAX_STEPS)
    seeds = ev.evaluate_seeds(linear_policy, _stack(solo_params), ENV, N, key, **options)
    assert seeds.returns.shape == seeds.lengths.shape == (3, N)
    assert np.shape(seeds.mean_return) == np.shape(seeds.normalized_mean) == (3,)
    for i, params in enumerate(solo_params):
        solo = ev.evaluate(linear_policy, params, ENV, N, key, **options)
        np.testing.assert_array_equal(seeds.lengths[i], solo.lengths)
        np.testing.assert_allclose(seeds.returns[i], solo.returns, rtol=1e-4)
    assert not np.allclose(seeds.returns[0], seeds.returns[1])  # the seeds really differ
    keys = jax.random.split(key, 3)
    per_key = ev.evaluate_seeds(linear_policy, _stack(solo_params), ENV, N, keys, **options)
    solo = ev.evaluate(linear_policy, solo_params[1], ENV, N, keys[1], **options)
    np.testing.assert_allclose(per_key.returns[1], solo.returns, rtol=1e-4)
    assert not np.allclose(per_key.returns[1], seeds.returns[1])  # key 1, not the shared key


def test_mjx_rollout_compiled_once(mjx_seeds):
    """New params values (as during training) reuse the compiled rollout: no retrace."""
    for seed in (10, 11):
        ev.evaluate_seeds(linear_policy, _stack([random_linear(seed)] * 3), ENV, N, jax.random.PRNGKey(0), **MJX)
    compiled = ev._compiled_mjx_rollout(linear_policy, ENV, N, MAX_STEPS, "v5", True, NO_NOISE, LONG_RUNNING)
    assert compiled._cache_size() == 1


# --- argument checks --------------------------------------------------------------------------

def test_errors_and_auto_backend():
    params = constant(0.0)
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="known envs"):
        ev.evaluate(linear_policy, params, "ant", 1, key)
    with pytest.raises(ValueError, match="backend"):
        ev.evaluate(linear_policy, params, ENV, 1, key, backend="cuda")
    with pytest.raises(ValueError, match="num_episodes"):
        ev.evaluate(linear_policy, params, ENV, 0, key)
    with pytest.raises(ValueError, match="seed axis"):
        ev.evaluate_seeds(linear_policy, {"w": jnp.zeros((OBS_DIM, ACT_DIM)), "b": jnp.zeros(2)},
                          ENV, 1, key, backend="gym")
    # conftest runs the suite on the CPU (JAX_PLATFORMS=cpu), where "auto" is Gymnasium's C MuJoCo
    assert jax.default_backend() == "cpu" and ev.resolve_backend("auto") == "gym"
    assert ev.resolve_backend("mjx") == "mjx" and ev.resolve_backend("gym") == "gym"
