"""Conservative critic terms shared by CQL and Conformal SAC's alpha_q reading."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from cac_jax.networks import sample_tanh_gaussian


def cql_logsumexp(key, q_fn, q_params, actor_fn, actor_params, obs, next_obs, num_actions: int,
                  act_dim: int, temperature: float = 1.0):
    """CQL(H)'s soft maximum over actions, with importance-sampling correction.

    Samples `num_actions` actions per state from Uniform[-1, 1]^A, from pi(.|s) and from pi(.|s'),
    evaluates Q(s, .) on each and returns
        temperature * logsumexp_j ( Q(s, a_j) / temperature - log mu(a_j) ) - log(3 N)
    per critic, i.e. a Monte-Carlo estimate of temperature * log integral exp(Q/temperature) da.

    q_fn(params, obs [M, O], act [M, A]) -> [C, M]; actor_fn(params, obs) -> (mean, log_std).
    Returns [C, B].
    """
    batch = obs.shape[0]
    uniform_key, pi_key, next_pi_key = jax.random.split(key, 3)

    def policy_samples(k, states):
        mean, log_std = actor_fn(actor_params, states)
        rep = lambda x: jnp.repeat(x[:, None], num_actions, axis=1)  # [B, N, A]
        acts, logp = sample_tanh_gaussian(k, rep(mean), rep(log_std))
        return jax.lax.stop_gradient(acts), jax.lax.stop_gradient(logp)

    uniform = jax.random.uniform(uniform_key, (batch, num_actions, act_dim), minval=-1.0, maxval=1.0)
    uniform_logp = jnp.full((batch, num_actions), -act_dim * jnp.log(2.0))
    pi_act, pi_logp = policy_samples(pi_key, obs)
    next_pi_act, next_pi_logp = policy_samples(next_pi_key, next_obs)

    actions = jnp.concatenate([uniform, pi_act, next_pi_act], axis=1)  # [B, 3N, A]
    log_mu = jnp.concatenate([uniform_logp, pi_logp, next_pi_logp], axis=1)  # [B, 3N]
    rep_obs = jnp.repeat(obs[:, None], actions.shape[1], axis=1)
    q = q_fn(q_params, rep_obs.reshape(-1, obs.shape[-1]), actions.reshape(-1, act_dim))
    q = q.reshape(q.shape[0], batch, actions.shape[1])  # [C, B, 3N]
    return temperature * jax.nn.logsumexp(q / temperature - log_mu[None], axis=-1) - temperature * jnp.log(actions.shape[1])


def cql_gap(logsumexp_q, data_q):
    """CQL(H) penalty per critic and sample: soft-max over actions minus the data action's Q. [C, B]."""
    return logsumexp_q - data_q
