"""ReBRAC: actor and critic losses against a numpy forward pass of the same parameters, the target
policy noise clip, the delayed actor step, next actions from the sampler, vmap == solo, per-dataset
BC weights, and a short run through the trainer."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cac_jax import agents

from cac_jax.training import sharding
from cac_jax.agents import common, rebrac
from cac_jax.training.train import TrainConfig, make_trainer
from cac_jax.types import Dataset, Transition
from synthetic import random_dataset, split

OBS, ACT, B = 3, 2, 8
CFG = rebrac.ReBRACConfig(hidden=(5, 4), critic_hidden=(6, 5), actor_bc=0.3, critic_bc=0.7, gamma=0.9)


# --- an independent numpy forward pass of the project's MLP (Dense -> [LayerNorm] -> ReLU, linear last) --


def np_mlp(params, x, layer_norm):
    p = params["params"]
    dense = sorted((k for k in p if k.startswith("Dense_")), key=lambda k: int(k.split("_")[1]))
    x = np.asarray(x, np.float64)
    for i, name in enumerate(dense):
        x = x @ np.asarray(p[name]["kernel"], np.float64) + np.asarray(p[name]["bias"], np.float64)
        if i < len(dense) - 1:
            if layer_norm:
                ln = p[f"LayerNorm_{i}"]
                mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
                x = (x - mu) / np.sqrt(var + 1e-6) * np.asarray(ln["scale"]) + np.asarray(ln["bias"])
            x = np.maximum(x, 0.0)
    return x


def np_actor(params, obs):
    return np.tanh(np_mlp(params, obs, False))


def np_critics(params, obs, act):
    """[N, B] from params stacked on a leading [N] axis."""
    n = jax.tree.leaves(params)[0].shape[0]
    x = np.concatenate([np.asarray(obs), np.asarray(act)], -1)
    return np.stack([np_mlp(jax.tree.map(lambda v: v[i], params), x, True)[:, 0] for i in range(n)])


def batch_of(seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 6)
    return Transition(jax.random.normal(k[0], (B, OBS)), jax.random.uniform(k[1], (B, ACT), minval=-1, maxval=1),
                      jax.random.normal(k[2], (B,)), jax.random.normal(k[3], (B, OBS)),
                      (jnp.arange(B) % 3 == 0).astype(jnp.float32),
                      jax.random.uniform(k[4], (B, ACT), minval=-1, maxval=1))


def state_with_distinct_targets(cfg, nets, key):
    """An init state whose target networks differ from the online ones (so a test can tell them apart)."""
    s = rebrac.init_state(cfg, nets, key)
    k1, k2 = jax.random.split(jax.random.fold_in(key, 7))
    return s._replace(actor_target=nets.actor.init(k1), critic_target=nets.critic.init(k2))


@pytest.fixture(scope="module")
def setup():
    nets = rebrac.make_networks(CFG, OBS, ACT)
    return nets, state_with_distinct_targets(CFG, nets, jax.random.PRNGKey(0)), batch_of()


def test_critic_target_and_loss_by_hand(setup):
    nets, state, batch = setup
    key = jax.random.PRNGKey(5)
    new_state, m = rebrac.critic_update(CFG, nets, state, batch, key)
    # by hand: a'' = clip(mu'(s') + clip(0.2 z, -0.5, 0.5), -1, 1) with z the draw the key gives
    z = np.asarray(jax.random.normal(key, (B, ACT)), np.float64)
    a2 = np.clip(np_actor(state.actor_target, batch.next_observations) + np.clip(0.2 * z, -0.5, 0.5), -1, 1)
    q_next = np_critics(state.critic_target, batch.next_observations, a2).min(0)
    pen = ((a2 - np.asarray(batch.next_actions)) ** 2).sum(-1)
    y = np.asarray(batch.rewards) + 0.9 * (1 - np.asarray(batch.terminals)) * (q_next - 0.7 * pen)
    q = np_critics(state.critic.params, batch.observations, batch.actions)
    loss = ((q - y[None]) ** 2).mean(1).sum()
    np.testing.assert_allclose(float(m["target_mean"]), y.mean(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(m["critic_loss"]), loss, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(rebrac.critic_target(CFG, nets, state, batch, key)), y, rtol=1e-5, atol=1e-6)
    # only the critic moved
    assert not np.allclose(np.asarray(jax.tree.leaves(new_state.critic.params)[0]),
                           np.asarray(jax.tree.leaves(state.critic.params)[0]))
    for a, b in zip(jax.tree.leaves(new_state.actor), jax.tree.leaves(state.actor)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_actor_loss_by_hand_and_normaliser_without_gradient(setup):
    nets, state, batch = setup
    _, m = rebrac.actor_update(CFG, nets, state, batch)
    pi = np_actor(state.actor.params, batch.observations)
    q = np_critics(state.critic.params, batch.observations, pi).min(0)  # min over the twin critics
    bc = ((pi - np.asarray(batch.actions)) ** 2).sum(-1)  # summed over action dims
    loss = np.mean(0.3 * bc - q / np.abs(q).mean())
    np.testing.assert_allclose(float(m["actor_loss"]), loss, rtol=1e-5)
    np.testing.assert_allclose(float(m["bc_mse"]), bc.mean(), rtol=1e-5)
    # d loss / d value_b = -1 / (B mean|value|): the normaliser carries no gradient
    v = jnp.array([1.0, -3.0, 2.0, 6.0])
    grad = jax.grad(lambda v: rebrac.actor_loss_terms(v, jnp.zeros((4, 1)), jnp.zeros((4, 1)), 0.3)[0])(v)
    np.testing.assert_allclose(np.asarray(grad), np.full(4, -1.0 / (4 * 3.0)), rtol=1e-6)


def test_policy_noise_is_clipped_and_target_actions_stay_in_range(setup):
    nets, state, _ = setup
    key = jax.random.PRNGKey(1)
    noise = np.asarray(rebrac.smoothing_noise(CFG, key, (4000, ACT)))
    z = np.asarray(jax.random.normal(key, (4000, ACT)))
    np.testing.assert_allclose(noise, np.clip(0.2 * z, -0.5, 0.5), rtol=1e-6)
    assert noise.max() == pytest.approx(0.5) and noise.min() == pytest.approx(-0.5)  # |0.2 z| > 0.5 happens
    assert 0.0 < np.mean(np.abs(noise) == 0.5) < 0.03  # P(|z| > 2.5) = 1.2%
    a2 = np.asarray(rebrac.target_actions(CFG, nets, state.actor_target,
                                          10 * jax.random.normal(key, (500, OBS)), key))
    assert a2.min() >= -1.0 and a2.max() <= 1.0


def test_next_row_actions_follow_the_episode():
    ids = np.array([0, 0, 0, 1, 1, 2], np.int32)
    act = np.arange(6, dtype=np.float32)[:, None]
    z = np.zeros(6, np.float32)
    data = Dataset(np.zeros((6, 1), np.float32), act, z, np.zeros((6, 1), np.float32), z, z, ids)
    got = np.asarray(common.next_row_actions(data, jnp.arange(6)))[:, 0]
    np.testing.assert_array_equal(got, [1, 2, 2, 4, 4, 5])  # an episode's last row keeps its own action
    batch = common.sample_batch(data, jax.random.PRNGKey(0), 64)
    idx = np.asarray(batch.actions)[:, 0].astype(int)
    np.testing.assert_array_equal(np.asarray(batch.next_actions)[:, 0], np.asarray([1, 2, 2, 4, 4, 5])[idx])


def test_delayed_actor_and_vmap_equals_solo():
    cfg = rebrac.ReBRACConfig(hidden=(8, 8), critic_hidden=(8, 8))
    nets = rebrac.make_networks(cfg, OBS, ACT)
    batches = jax.tree.map(lambda *x: jnp.stack(x), *[batch_of(s) for s in range(4)])

    def run(key):
        def one(state, xs):
            i, b = xs
            state, _ = rebrac.update(cfg, nets, state, b, jax.random.fold_in(key, i))
            return state, state

        state = rebrac.init_state(cfg, nets, key)
        _, states = jax.lax.scan(one, state, (jnp.arange(4), batches))  # the state after each update
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), state, states)

    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    vm = jax.jit(jax.vmap(run))(keys)
    solo = [jax.jit(run)(k) for k in keys]
    for r in range(2):
        for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x: x[r], vm)), jax.tree.leaves(solo[r])):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    s = [jax.tree.map(lambda x: x[t], solo[0]) for t in range(5)]
    leaf = lambda t: np.asarray(jax.tree.leaves(t)[0])
    # update 1 is critic-only: actor, its Adam count and both targets unchanged; update 2 moves them
    np.testing.assert_array_equal(leaf(s[1].actor.params), leaf(s[0].actor.params))
    np.testing.assert_array_equal(leaf(s[1].critic_target), leaf(s[0].critic_target))
    assert not np.array_equal(leaf(s[1].critic.params), leaf(s[0].critic.params))
    assert not np.array_equal(leaf(s[2].actor.params), leaf(s[1].actor.params))
    assert not np.array_equal(leaf(s[2].actor_target), leaf(s[1].actor_target))
    np.testing.assert_array_equal(leaf(s[3].actor.params), leaf(s[2].actor.params))


def test_bc_weights_by_dataset_name_and_set_wins():
    assert rebrac.dataset_key("hopper-medium") == "hopper-medium"
    assert rebrac.dataset_key("/data/walker2d-medium-replay-v2.hdf5") == "walker2d-medium-replay"
    assert rebrac.dataset_key("mujoco/halfcheetah/medium-v0") == "halfcheetah-medium"
    assert rebrac.dataset_key("toy.hdf5") is None
    cfg = agents.get_config("rebrac", dataset="hopper-medium")
    assert (cfg.actor_bc, cfg.critic_bc) == (0.01, 0.001)
    cfg = agents.get_config("rebrac", dataset="halfcheetah-medium", actor_bc=0.2)
    assert (cfg.actor_bc, cfg.critic_bc) == (0.2, 0.5)  # --set overrides the dataset's value
    assert agents.get_config("rebrac", dataset="toy.hdf5") == agents.get_config("rebrac")
    assert agents.get_config("td3bc", dataset="hopper-medium") == agents.get_config("td3bc")  # no hook
    sharding.check_grid("rebrac", None, sharding.grid(actor_bc=[0.003, 0.01, 0.03]), 1000)
    with pytest.raises(ValueError, match="actor_bc"):
        sharding.check_grid("rebrac", None, sharding.grid(actor_bc=[0.01, -1.0]), 1000)
    with pytest.raises(ValueError, match="policy_freq"):
        agents.get_config("rebrac", policy_freq=0).validate()


def test_short_run_through_the_trainer():
    data = split(random_dataset(num_episodes=24, episode_len=20), calib_episodes=4)
    agent = agents.make_agent("rebrac", 11, 3, hidden=(16, 16), critic_hidden=(16, 16))
    trainer = make_trainer(agent, TrainConfig(steps=200, batch_size=64, calib_every=50, log_every=100))
    state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0), data)
    # the first logged block replayed by hand: agent.update on the trainer's keys and batches, one
    # update at a time; each logged metric is the mean over the block's 100 updates
    _, run_key = jax.random.split(jax.random.PRNGKey(0))
    replay = agent.init(jax.random.split(jax.random.PRNGKey(0))[0])
    update = jax.jit(agent.update)
    per_update = []
    for period_key in jax.random.split(jax.random.fold_in(run_key, 0), 2):  # 2 calibration periods
        for update_key in jax.random.split(period_key, 51)[:-1]:  # 50 updates, then calibration's key
            batch_key, step_key = jax.random.split(update_key)
            replay, m = update(replay, common.sample_batch(data.train, batch_key, 64), step_key)
            per_update.append(m)
    for name in ("critic_loss", "actor_loss", "bc_mse", "target_mean", "actor_updated"):
        np.testing.assert_allclose(float(np.asarray(metrics[name])[0]),
                                   np.mean([float(m[name]) for m in per_update]), rtol=1e-5, err_msg=name)
    np.testing.assert_allclose(np.asarray(metrics["actor_updated"]), 0.5)  # every second update
    assert int(state.agent.step) == 200
    obs = np.asarray(data.calib.observations[:5])
    action = agent.policy(agent.policy_params(state.agent), jnp.asarray(obs))
    np.testing.assert_allclose(np.asarray(action), np_actor(state.agent.actor.params, obs), atol=1e-5)
