"""The double integrator x1' = x2, x2' = u, |u| <= 1, as a pure JAX env, minimum time to the origin.

Discretisation: exact zero-order hold with step dt, x_{t+1} = A x_t + B u_t,
    A = [[1, dt], [0, 1]],   B = [dt^2 / 2, dt]
(A = exp(A_c dt) and B = int_0^dt exp(A_c s) ds B_c, exact because A_c = [[0, 1], [0, 0]] is
nilpotent). Reward -dt per step taken (the return is minus the elapsed time); the episode terminates
when ||x|| < tol after a step, and is cut (a timeout, not a terminal) after `max_steps` steps.
Once done the state is absorbing: further steps leave it unchanged and pay 0, so vmapped rollouts of
fixed length need no branching.

Reference: the time-optimal feedback u = -sign(s), s = x1 + x2 |x2| / 2 (the switching curve s = 0
is the union of the two parabolas that reach the origin under u = -1 and u = +1). On the curve
itself u = -sign(x2) (ride the curve into the origin); at the origin u = +1 (arbitrary, the origin
is terminal). Minimum time from x: T = x2 + 2 sqrt(x1 + x2^2 / 2) when s > 0, T = -x2 + 2 sqrt(-x1
+ x2^2 / 2) when s < 0, T = |x2| on the curve; from rest at p it is 2 sqrt(|p|).
Sampled data. Applied once per dt, the plain law `analytic_control` overshoots the curve by up to one
sample, then rides a parallel parabola that misses the target and needs a second loop (from rest at
-0.5 it takes 42 steps instead of 2 sqrt(0.5) / dt = 28.3). `reference_control`, the reference used
everywhere, is the same law made sampled-data exact: it applies the corner whose next state has the
smaller continuous minimum time, u = argmin_{u = +-1} T(A x + B u). Off the curve this is -sign(s)
(T falls at rate 1 under the optimal action and rises under the other); within one sample of the
curve it picks the side that lands closer to it. From 500 random starts it reaches the target at
most 0.09 s (2 steps) after the continuous minimum time, with about 2.7 switches per episode (the
last ones a short sampled sliding mode next to the target).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cac_jax.types import Dataset


@dataclasses.dataclass(frozen=True)
class DoubleIntegratorConfig:
    """dt: sample time. tol: radius of the target ball around the origin. max_steps: time limit.
    init_position / init_velocity: start states are uniform in [-init_position, init_position] x
    [-init_velocity, init_velocity], rejecting starts already inside the target ball (resampled
    radially outward to radius >= 2 tol)."""

    dt: float = 0.05
    tol: float = 0.05
    max_steps: int = 200
    init_position: float = 1.0
    init_velocity: float = 1.0


class DIState(NamedTuple):
    x: jax.Array  # [2] position, velocity
    t: jax.Array  # [] int32 steps taken
    done: jax.Array  # [] bool (terminal or timed out)
    terminal: jax.Array  # [] bool (reached the target)


def dynamics(dt: float):
    """(A [2, 2], B [2]) of the exact zero-order-hold discretisation."""
    return (jnp.array([[1.0, dt], [0.0, 1.0]], jnp.float32),
            jnp.array([0.5 * dt * dt, dt], jnp.float32))


class DoubleIntegrator(NamedTuple):
    """reset(key) -> (state, obs [2]); step(state, action [1] or []) -> (state, obs, reward, done).
    Vmappable; obs is the state x itself."""

    config: DoubleIntegratorConfig
    reset: Callable
    reset_to: Callable
    step: Callable
    obs_dim: int = 2
    act_dim: int = 1


def make_env(config: DoubleIntegratorConfig = DoubleIntegratorConfig()) -> DoubleIntegrator:
    a_mat, b_vec = dynamics(config.dt)

    def reset_to(x):
        x = jnp.asarray(x, jnp.float32)
        state = DIState(x, jnp.zeros((), jnp.int32), jnp.zeros((), bool), jnp.zeros((), bool))
        return state, x

    def reset(key):
        box = jnp.array([config.init_position, config.init_velocity], jnp.float32)
        x = jax.random.uniform(key, (2,), jnp.float32, -box, box)
        radius = jnp.linalg.norm(x)
        # push starts that are (nearly) at the target out to radius 2 tol, keeping the direction
        direction = jnp.where(radius > 0, x / jnp.maximum(radius, 1e-12), jnp.array([1.0, 0.0]))
        x = jnp.where(radius < 2 * config.tol, 2 * config.tol * direction, x)
        return reset_to(x)

    def step(state: DIState, action):
        u = jnp.clip(jnp.reshape(jnp.asarray(action, jnp.float32), (-1,))[0], -1.0, 1.0)
        x_next = a_mat @ state.x + b_vec * u
        reached = jnp.linalg.norm(x_next) < config.tol
        t_next = state.t + 1
        done_next = reached | (t_next >= config.max_steps)
        live = ~state.done
        new = DIState(jnp.where(live, x_next, state.x), jnp.where(live, t_next, state.t),
                      state.done | done_next, state.terminal | (live & reached))
        reward = jnp.where(live, -config.dt, 0.0)
        return new, new.x, reward, new.done

    return DoubleIntegrator(config, reset, reset_to, step)


# --- the analytic reference -----------------------------------------------------------------


def switching_function(x):
    """s = x1 + x2 |x2| / 2. x [..., 2] -> [...]."""
    return x[..., 0] + 0.5 * x[..., 1] * jnp.abs(x[..., 1])


def analytic_control(x):
    """Time-optimal u in {-1, +1}: -sign(s) off the curve, -sign(x2) on it, +1 at the origin.
    x [..., 2] -> [..., 1]."""
    s = switching_function(x)
    on_curve = -jnp.sign(x[..., 1])
    u = jnp.where(s != 0, -jnp.sign(s), jnp.where(on_curve != 0, on_curve, 1.0))
    return u[..., None].astype(jnp.float32)


def reference_control(x, dt: float = DoubleIntegratorConfig.dt):
    """The sampled-data switching-curve controller (module docstring): argmin_{u=+-1} T(A x + B u),
    ties to -1. x [..., 2] -> [..., 1]."""
    a_mat, b_vec = dynamics(dt)
    next_plus = x @ a_mat.T + b_vec
    next_minus = x @ a_mat.T - b_vec
    u = jnp.where(minimum_time(next_plus) < minimum_time(next_minus), 1.0, -1.0)
    return u[..., None].astype(jnp.float32)


def minimum_time(x):
    """Continuous-time minimum time to the origin from x [..., 2] -> [...] (see module docstring)."""
    x1, x2 = x[..., 0], x[..., 1]
    s = switching_function(x)
    above = x2 + 2.0 * jnp.sqrt(jnp.maximum(x1 + 0.5 * x2 ** 2, 0.0))
    below = -x2 + 2.0 * jnp.sqrt(jnp.maximum(-x1 + 0.5 * x2 ** 2, 0.0))
    return jnp.where(s > 0, above, jnp.where(s < 0, below, jnp.abs(x2)))


# --- rollouts --------------------------------------------------------------------------------


class Rollout(NamedTuple):
    """One episode (or a batch, leading axes added by vmap) of exactly max_steps rows.

    states [T, 2] (state before each step), actions [T, 1], rewards [T], valid [T] bool (the step was
    taken before the episode ended), length [] int (steps taken), terminal [] bool (reached the
    target), final_x [2] (the state when it ended).
    """

    states: jax.Array
    actions: jax.Array
    rewards: jax.Array
    valid: jax.Array
    length: jax.Array
    terminal: jax.Array
    final_x: jax.Array


def rollout(env: DoubleIntegrator, controller: Callable, carry0, x0, key):
    """Run `controller(carry, obs [2], key) -> (carry, action [1])` from x0 [2] for max_steps steps.

    The carry lets memory policies (hysteresis) and noisy behaviour policies share one loop. The
    loop always runs max_steps steps (the env is absorbing once done), so it vmaps over x0 / keys.
    """
    state, obs = env.reset_to(x0)

    def body(loop, step_key):
        state, obs, carry = loop
        carry, action = controller(carry, obs, step_key)
        live = ~state.done
        new_state, new_obs, reward, _ = env.step(state, action)
        return (new_state, new_obs, carry), (state.x, jnp.reshape(action, (1,)), reward, live)

    keys = jax.random.split(key, env.config.max_steps)
    (final, _, _), (states, actions, rewards, valid) = jax.lax.scan(body, (state, obs, carry0), keys)
    return Rollout(states, actions.astype(jnp.float32), rewards, valid, final.t, final.terminal, final.x)


def memoryless(policy_fn: Callable) -> Callable:
    """A controller from `policy_fn(obs) -> action`."""
    return lambda carry, obs, key: (carry, policy_fn(obs))


def with_memory(first_fn: Callable, memory_fn: Callable) -> Callable:
    """A controller that applies `first_fn(obs)` at the first step and `memory_fn(obs, prev_action)`
    after it; carry = (prev_action [1], started bool)."""

    def controller(carry, obs, key):
        prev, started = carry
        action = jnp.where(started, memory_fn(obs, prev), first_fn(obs))
        return (action, jnp.ones((), bool)), action

    return controller


def memory_carry0():
    return (jnp.ones((1,), jnp.float32), jnp.zeros((), bool))


def behaviour_controller(epsilon, obs_noise: float, dt: float = DoubleIntegratorConfig.dt):
    """The noisy reference controller: u = reference(x + N(0, obs_noise^2)) and, with probability
    epsilon, a uniformly random corner instead. Carry unused."""

    def controller(carry, obs, key):
        noise_key, explore_key, random_key = jax.random.split(key, 3)
        noisy_x = obs + obs_noise * jax.random.normal(noise_key, obs.shape)
        greedy = reference_control(noisy_x, dt)
        random_u = jnp.where(jax.random.bernoulli(random_key), 1.0, -1.0)[None]
        u = jnp.where(jax.random.uniform(explore_key) < epsilon, random_u, greedy)
        return carry, u

    return controller


# --- dataset generation ---------------------------------------------------------------------


def generate_dataset(key, num_episodes: int = 400,
                     config: DoubleIntegratorConfig = DoubleIntegratorConfig(),
                     epsilons=(0.0, 0.1, 0.3, 1.0), obs_noise: float = 0.05) -> Dataset:
    """A D4RL-like dataset (numpy `Dataset`) of behaviour-policy episodes.

    Episodes are split evenly over the behaviour mixtures `epsilons` (epsilon = 1 is uniformly random
    corners; smaller epsilons are the reference controller acting on observations with Gaussian noise
    of std obs_noise, with that probability of a random corner instead). Rows are the steps actually
    taken; `terminals` marks reaching the target, `timeouts` marks the time-limit cut; episode ids are
    0..E-1 in row order.
    """
    env = make_env(config)
    eps = np.resize(np.asarray(epsilons, np.float32), num_episodes)
    start_key, act_key = jax.random.split(key)

    def one(start_key, act_key, epsilon):
        _, x0 = env.reset(start_key)
        roll = rollout(env, behaviour_controller(epsilon, obs_noise, config.dt), None, x0, act_key)
        return roll

    # epsilon enters the controller as a traced value, so one compiled rollout serves all mixtures
    rolls = jax.jit(jax.vmap(one))(jax.random.split(start_key, num_episodes),
                                   jax.random.split(act_key, num_episodes), jnp.asarray(eps))
    rolls = jax.device_get(rolls)
    obs, act, rew, next_obs, term, tout, ids = [], [], [], [], [], [], []
    for e in range(num_episodes):
        n = int(rolls.length[e])
        states = np.asarray(rolls.states[e])
        nxt = np.concatenate([states[1:n], np.asarray(rolls.final_x[e])[None]], axis=0)
        obs.append(states[:n]); next_obs.append(nxt)
        act.append(np.asarray(rolls.actions[e][:n])); rew.append(np.asarray(rolls.rewards[e][:n]))
        t = np.zeros(n, np.float32); o = np.zeros(n, np.float32)
        if bool(rolls.terminal[e]):
            t[-1] = 1.0
        else:
            o[-1] = 1.0
        term.append(t); tout.append(o); ids.append(np.full(n, e, np.int32))
    cat = lambda xs: np.concatenate(xs, axis=0)
    return Dataset(cat(obs).astype(np.float32), cat(act).astype(np.float32), cat(rew).astype(np.float32),
                   cat(next_obs).astype(np.float32), cat(term), cat(tout), cat(ids))
