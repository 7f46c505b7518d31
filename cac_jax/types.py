"""Data containers shared by every module.

All containers are `typing.NamedTuple`s, hence JAX pytrees: they pass through `jit`, `vmap` and
`lax.scan` unchanged and are updated with `._replace`.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax

from cac_jax import conformal

Params = Any  # a pytree of arrays
Metrics = dict  # flat dict of scalar arrays


class Transition(NamedTuple):
    """A batch of transitions; every field has leading shape [B].

    observations:      [B, obs_dim] float32
    actions:           [B, act_dim] float32, in [-1, 1]
    rewards:           [B] float32
    next_observations: [B, obs_dim] float32
    terminals:         [B] float32, 1.0 where the episode truly terminated (no bootstrap)
    next_actions:      [B, act_dim] float32 or None: the data's action at the next row of the same
                       episode (a_{t+1}; the row's own action where the episode ends there). Filled by
                       `cac_jax.agents.common.sample_batch`; None where a batch was built without it.
                       Only ReBRAC's critic penalty reads it; a default, so 5-field construction works.
    """

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    next_observations: jax.Array
    terminals: jax.Array
    next_actions: Optional[jax.Array] = None


class Dataset(NamedTuple):
    """A whole offline dataset (or one split of it); every field has leading shape [N].

    The first five fields are a `Transition`; `timeouts` marks time-limit cuts (not terminals: the
    critic bootstraps through them) and `episode_ids` numbers episodes 0..E-1 so splits can be made
    by episode.
    """

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    next_observations: jax.Array
    terminals: jax.Array
    timeouts: jax.Array
    episode_ids: jax.Array

    @property
    def size(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[-1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[-1])


class OfflineData(NamedTuple):
    """The two disjoint splits a run consumes: `train` is sampled for updates, `calib` only for
    conformal calibration (never for gradient steps)."""

    train: Dataset
    calib: Dataset


class Requirements(NamedTuple):
    """What the driver must do for an agent, read from its config alone (before any data is split or
    an agent is built, because the normalisation statistics feed the data the agent is built on).

    miscoverage: the conformal miscoverage level the agent calibrates at (coverage 1 - miscoverage);
        None for an agent with no conformal calibration. Under a traced grid it is a traced scalar.
    normalizes_states: standardise observations with training-split statistics
        (`cac_jax.normalization`); the policy then needs `normalization.wrap_policy` on raw inputs.
    normalizes_rewards: multiply both splits' rewards by the training split's return-range scale
        (`cac_jax.agents.common.return_range_reward_scale`).
    """

    miscoverage: Optional[float]
    normalizes_states: bool
    normalizes_rewards: bool

    @property
    def min_calibration_size(self) -> int:
        """The smallest calibration split with a finite conformal threshold at `miscoverage` (0 when
        there is none). A property, not a field: computed only when read, so a grid whose
        miscoverage is traced (its concrete values are checked before compiling) can still build."""
        return 0 if self.miscoverage is None else conformal.min_calibration_size(self.miscoverage)


class ConformalCritic(NamedTuple):
    """What coverage checks need of a conformal agent (`Agent.conformal`), whatever its state layout.

    center(state, obs [n, O], act [n, A]) -> [n]      the critic's point estimate the interval is
                                                      centred on (csac: Q1; csac-lcb: the ensemble mean)
    target(state, rows: Transition, key) -> [n]       what the interval is calibrated to cover: the
                                                      one-step target of each row (no gradient)
    scores(state, rows: Transition, key) -> [n]       the nonconformity score of every row, as the
                                                      agent's calibration computes it (no subsampling)
    interval(state, obs, act) -> (lower [n], upper [n])  the interval at the state's calibrated
                                                      threshold (what the agent acts on)

    Rows are anything with observations/actions/rewards/next_observations/terminals fields (a
    Dataset split, normalised as the agent sees it). A key matters only where the target samples a
    next action (csac-lcb); pass any key otherwise.
    """

    center: Callable
    target: Callable
    scores: Callable
    interval: Callable


class Agent(NamedTuple):
    """The contract every algorithm in `cac_jax.agents` satisfies.

    init(key) -> state
    update(state, batch: Transition, key) -> (state, metrics)       one gradient step
    calibrate(state, calib: Dataset, key) -> (state, metrics)       periodic work (identity for
                                                                    algorithms without conformal)
    policy(params, obs [..., obs_dim], key=None) -> action [..., act_dim]   deterministic if no key
    policy_params(state) -> params                                  what `policy` takes
    requirements: Requirements                                      what the driver does for it
    traceable_fields: tuple                                         numeric config fields a grid may
                                                                    trace (the config class's
                                                                    `traceable_fields`; learning
                                                                    rates are always sweepable)
    conformal: ConformalCritic or None                              scores and intervals, for agents
                                                                    that calibrate (None otherwise)

    Metrics. `update` returns a flat dict of scalars; every loss among them is named `loss` or
    `<something>_loss` (`is_loss_metric`): the drivers' divergence check reads those names, so a
    non-finite loss of any agent stops its run.

    Building one. Every algorithm module has `make(config, obs_dim, act_dim, *, train_data=None)
    -> Agent` (through `cac_jax.agents.make_agent`), `PRESETS` (registry name -> config) and
    `LABELS` (registry name -> the name tables print), and every config has `validate()`,
    `requirements() -> Requirements` (the same value the built agent carries) and the class
    attribute `traceable_fields`. `make` validates its config unless a grid traces it
    (`cac_jax.agents.common.checked`). The driver (`cac_jax.training.run.build_run`) reads
    `config.requirements()` to normalise the split data, then calls make with `train_data=` the
    training split as the agent will see it (after normalisation): the one optional fit step. An
    agent that fits something on data (csac-group's k-means groups) fits it there; the others
    ignore it. A module whose make also takes an `obs_stats` keyword gets the
    `normalization.ObsStats` that split was normalised with (identity when not normalised), so
    what it fits on raw observations (csac-rebrac's committed behaviour policy) can be mapped to
    the agent's inputs; `agents.make_agent` passes it only to such a make.
    `cac_jax.training.train.validate_data` refuses a calibration split smaller than
    `agent.requirements.min_calibration_size`.
    """

    name: str
    config: Any
    init: Callable
    update: Callable
    calibrate: Callable
    policy: Callable
    policy_params: Callable
    obs_dim: int
    act_dim: int
    requirements: Requirements
    traceable_fields: tuple = ()
    conformal: Optional[ConformalCritic] = None


def is_loss_metric(name: str) -> bool:
    """Whether metric `name` is a loss (`loss` or `*_loss`), whose non-finiteness means divergence."""
    return name == "loss" or name.endswith("_loss")


def no_calibration(state, calib, key):
    """`Agent.calibrate` for algorithms with no periodic work."""
    del calib, key
    return state, {}

