"""MJX locomotion environments with Gymnasium v5 (or v4) semantics, and their Gymnasium twins.

    env = make_env("hopper")                      # brax.envs.base.Env on MJX (jit / vmap)
    state = env.reset(jax.random.PRNGKey(0))      # State(pipeline_state=mjx.Data, obs, ...)
    state = env.step(state, action)               # action [act_dim] in [-1, 1]
    state = env.reset_to(qpos, qvel)              # start from a given (e.g. dataset) state
    gym_env = make_env("hopper", backend="gym")   # gymnasium.make("Hopper-v5"), C MuJoCo

Models are Gymnasium's own XML files (`gymnasium/envs/mujoco/assets/`) put on the device with
`mujoco.mjx.put_model`; observation, reward, termination and reset noise are Gymnasium's
formulas written in JAX (see `hopper.py`, `walker2d.py`, `halfcheetah.py`). Gymnasium's physics
is kept (RK4 for hopper/walker2d, Euler for the cheetah, same timestep and frame_skip); the
only change is a cap on the constraint solver's iterations, because under `vmap` MJX runs its
solver loop until the slowest env of the batch is done, while C MuJoCo's 100 iterations / 50
line-search iterations are a ceiling it rarely reaches.

Chosen default: `solver_iterations=8, ls_iterations=8` for all three envs (constructor options;
None keeps the XML's 100 / 50).

Measured on the 2-core CPU (mujoco/mjx 3.17.0, jax 0.10, float32), one step from 100 states per
env (60 visited by random-action Gymnasium rollouts that ignore termination: falls, lying and
kicking on the floor; 40 perturbations of +-0.3 in qpos and +-3 in qvel), max |obs - Gymnasium|:

    caps (iter/ls)   hopper     walker2d   halfcheetah
    100/50           6.8e-6     1.0e-4     7.3e-5
    8/8 (default)    6.8e-6     1.0e-4     7.3e-5
    6/6                  -      1.0e-4     7.3e-5
    5/5                  -      8.8e-3     7.3e-5
    4/4              6.8e-6     6.2e-2     4.9e+0
    3/3              5.6e-3     1.1e+0     4.4e+0

so the smallest caps that pass the parity test (|diff| <= 5e-4 + 5e-4 |ref|) are 4 (hopper),
6 (walker2d) and 5 (halfcheetah); 8/8 leaves a margin for all three. Rewards agree to 2e-5 and
terminations exactly.

Throughput of `jit(vmap(env.step))`, 64 envs from the same kind of states, CPU env-steps/s
(best of 20 calls; the machine was shared, so take them as +-30%):

    caps (iter/ls)   hopper   walker2d   halfcheetah
    100/50             401       213          741
    8/8 (default)    1,082       843        2,691
    4/4              1,621     1,362        3,862

Gymnasium (C MuJoCo, one core, one env): hopper 5,600, walker2d 7,200, halfcheetah 9,100
steps/s, so on a CPU evaluate with the "gym" backend; MJX pays off on a GPU with thousands of
envs in parallel. Compiling one MJX step takes ~20-30 s on this CPU (RK4 holds four forward
passes), so jit once and reuse.
"""
from cac_jax.envs.base import (DEFAULT_LS_ITERATIONS, DEFAULT_SOLVER_ITERATIONS, LocomotionEnv,
                               gymnasium_asset_path)
from cac_jax.envs.gym_backend import gym_id, make_gym_env
from cac_jax.envs.halfcheetah import HalfCheetah
from cac_jax.envs.hopper import Hopper
from cac_jax.envs.registry import BACKENDS, ENV_CLASSES, ENV_NAMES, make_env
from cac_jax.envs.scores import REF_SCORES, env_name_from_dataset, normalized_score
from cac_jax.envs.walker2d import Walker2d

__all__ = [
    "BACKENDS", "DEFAULT_LS_ITERATIONS", "DEFAULT_SOLVER_ITERATIONS", "ENV_CLASSES", "ENV_NAMES",
    "HalfCheetah", "Hopper", "LocomotionEnv", "REF_SCORES", "Walker2d", "env_name_from_dataset",
    "gym_id", "gymnasium_asset_path", "make_env", "make_gym_env", "normalized_score",
]
