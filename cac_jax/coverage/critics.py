"""A csac-layout agent's critic as plain functions: Q1(s, a), the target value V(s'), the held-out
residual scores |Q1 - (r + gamma (1 - d) V(s'))| and the groups the coverage checks use."""
from __future__ import annotations

import jax
import numpy as np

from cac_jax import conformal, groups as grp
from cac_jax.coverage.runs import RunArtifacts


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
