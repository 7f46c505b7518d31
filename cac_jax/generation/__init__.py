"""Dataset generation: behavior policies, their rollouts, and the project's D4RL-style files.

Above agents, envs and evaluate in the dependency order (it trains SAC behavior policies and
evaluates their snapshots); `cac_jax.data` is below it and never imports it. A caller that wants
a missing project dataset made on demand says so:

    from cac_jax.data import load_dataset
    from cac_jax.generation.make import make_missing
    dataset = load_dataset("hopper-medium", make_missing=make_missing)

Modules, import each one directly (this package imports none of them, so that a rollout worker
process importing the JAX-free `rollout` does not load JAX):
  rollout   the exact numpy float64 Gymnasium rollout (the same bytes on every machine); no JAX
  policies  the committed behavior policies (datasets/policies/) and rolling them out
  behavior  online SAC behavior training (MJX or Gymnasium), snapshots, the level choice
  cards     writing a dataset's file, content hash and card
  make      make a named dataset (rollout / medium-expert / medium-replay), `make_missing`
"""
