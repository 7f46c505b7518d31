"""The shared MJX locomotion environment: Gymnasium's XML, Gymnasium's formulas, Brax's interface.

`LocomotionEnv` implements `brax.envs.base.Env` on top of an `mjx.Model` built with
`mujoco.mjx.put_model` from the XML file that Gymnasium itself loads, so one step here is one
`gymnasium.make("<Name>-<version>").step` there (same `frame_skip`, same integrator, same
observation / reward / termination formulas). Subclasses (`hopper.py`, `walker2d.py`,
`halfcheetah.py`) only supply those formulas.

The Brax `State` it returns:
  pipeline_state: the `mjx.Data` after the step; `pipeline_state.qpos` [nq] and
                  `pipeline_state.qvel` [nv] are what D4RL stores as `infos/qpos`, `infos/qvel`.
  obs:            [obs_dim] float32
  reward, done:   [] float32 (done = 1.0 on a true termination; time limits are the
                  `EpisodeWrapper`'s business, as in Brax)
  metrics:        dict of [] float32 reward terms and x position / velocity (Gymnasium's `info`)
  info:           {} (the Brax wrappers add their own keys)

Everything is a pure function of its inputs, so `jax.vmap`/`jax.jit` and Brax's `VmapWrapper`,
`EpisodeWrapper`, `AutoResetWrapper` apply unchanged.
"""
from __future__ import annotations

import abc
import contextlib
import io
import os
from typing import Dict

import jax
import jax.numpy as jnp
import mujoco

# Importing mujoco.mjx (brax imports it too) prints "Failed to import warp: ..." to stdout when the
# optional NVIDIA Warp backend is not installed; this project never uses that backend, and the line
# reads like an error on every command. Anything else printed at import still gets through.
with contextlib.redirect_stdout(io.StringIO()) as _import_output:
    from brax.envs.base import Env, State
    from mujoco import mjx
for _line in _import_output.getvalue().splitlines():
    if not _line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:")):
        print(_line)

# Solver caps used when the caller does not choose: see `cac_jax.envs` for the measurements
# behind them (parity with Gymnasium still passes, 3-4x faster than MuJoCo's 100/50 under vmap).
DEFAULT_SOLVER_ITERATIONS = 8
DEFAULT_LS_ITERATIONS = 8


def gymnasium_asset_path(xml_file: str) -> str:
    """Absolute path of one of the MuJoCo XML files shipped inside the installed gymnasium.

    A bare file name ("hopper.xml") is looked up in `gymnasium/envs/mujoco/assets/`; an
    absolute or relative path that exists is returned as is (Gymnasium v5's `xml_file` rule).
    """
    if os.path.exists(xml_file):
        return os.path.abspath(xml_file)
    import gymnasium  # local: only needed to locate the assets

    path = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets", xml_file)
    if not os.path.exists(path):
        raise ValueError(f"MuJoCo XML {xml_file!r} not found (looked for {path})")
    return path


def inside(x, low, high):
    """Gymnasium's open-interval health test `low < x < high` (elementwise)."""
    return jnp.logical_and(low < x, x < high)


def upright_reward_terms(env, x_velocity, action, healthy) -> Dict[str, jax.Array]:
    """Hopper's and Walker2d's reward terms (forward, control cost, survive), shared by both.

    v4 pays the healthy reward on the terminating step too (when terminate_when_unhealthy);
    v5 pays it only while healthy.
    """
    if env.version == "v4":
        survive = jnp.where(healthy | env.terminate_when_unhealthy, env.healthy_reward, 0.0)
    else:
        survive = jnp.where(healthy, env.healthy_reward, 0.0)
    return {
        "reward_forward": env.forward_reward_weight * x_velocity,
        "reward_ctrl": -env.ctrl_cost_weight * jnp.sum(jnp.square(action)),
        "reward_survive": survive,
    }


def _check_version(version: str, known=("v4", "v5")) -> str:
    if version not in known:
        raise ValueError(f"unknown env version {version!r}; known versions: {list(known)}")
    return version


class LocomotionEnv(Env, abc.ABC):
    """Base class: one MuJoCo XML, `frame_skip` physics steps per env step, Gymnasium formulas.

    Subclasses set `xml_file`, `frame_skip`, and implement `_observation`, `_reward_terms`,
    `_is_healthy` and `_reset_noise`.

    Args:
      version: "v5" (default) or "v4"; subclasses document what differs.
      solver_iterations: cap on the constraint solver's iterations (MuJoCo's `opt.iterations`;
        Gymnasium keeps the XML default 100). Under `vmap` MJX runs every env to the cap, so
        this is the main speed knob. None keeps the XML value.
      ls_iterations: cap on line-search iterations (`opt.ls_iterations`, default 50 in the XML).
      exclude_current_positions_from_observation: drop qpos[0] (the x position) from obs.
      xml_file: override the model file (a path, or a file name in Gymnasium's assets).
    """

    xml_file: str
    frame_skip: int

    def __init__(
        self,
        version: str = "v5",
        *,
        solver_iterations: int | None = DEFAULT_SOLVER_ITERATIONS,
        ls_iterations: int | None = DEFAULT_LS_ITERATIONS,
        exclude_current_positions_from_observation: bool = True,
        xml_file: str | None = None,
    ):
        self.version = _check_version(version)
        if xml_file is not None:
            self.xml_file = xml_file
        self.mj_model = mujoco.MjModel.from_xml_path(gymnasium_asset_path(self.xml_file))
        for name, value in (("iterations", solver_iterations), ("ls_iterations", ls_iterations)):
            if value is not None:
                if int(value) < 1:
                    raise ValueError(f"{name} must be >= 1, got {value}")
                setattr(self.mj_model.opt, name, int(value))
        self.sys = mjx.put_model(self.mj_model)
        self._exclude_x = bool(exclude_current_positions_from_observation)
        # Gymnasium's init_qpos / init_qvel are the freshly made MjData's qpos / qvel.
        self.init_qpos = jnp.asarray(self.mj_model.qpos0, dtype=jnp.float32)
        self.init_qvel = jnp.zeros((self.mj_model.nv,), dtype=jnp.float32)

    # --- what subclasses define -------------------------------------------------------------

    @abc.abstractmethod
    def _observation(self, data: mjx.Data) -> jax.Array:
        """Gymnasium's `_get_obs` on the post-step data: [obs_dim] float32."""

    @abc.abstractmethod
    def _is_healthy(self, data: mjx.Data) -> jax.Array:
        """Gymnasium's `is_healthy`: [] bool. Environments that never terminate return True."""

    @abc.abstractmethod
    def _reward_terms(self, x_velocity: jax.Array, action: jax.Array,
                      healthy: jax.Array) -> Dict[str, jax.Array]:
        """Named reward terms (Gymnasium's `info["reward_*"]`); the reward is their sum."""

    @abc.abstractmethod
    def _reset_noise(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Gymnasium's `reset_model` noise: (qpos [nq], qvel [nv])."""

    @property
    def terminates(self) -> bool:
        """Whether unhealthy states end the episode (False for HalfCheetah)."""
        return True

    # --- Brax Env interface -----------------------------------------------------------------

    @property
    def dt(self) -> float:
        """Seconds per env step: timestep * frame_skip (Gymnasium's `env.dt`)."""
        return float(self.mj_model.opt.timestep) * self.frame_skip

    @property
    def observation_size(self) -> int:
        return self.mj_model.nq + self.mj_model.nv - int(self._exclude_x)

    @property
    def action_size(self) -> int:
        return self.mj_model.nu

    @property
    def backend(self) -> str:
        return "mjx"

    def reset(self, rng: jax.Array) -> State:
        """A Gymnasium-style noisy initial state. rng: a PRNG key (raw uint32 [2] for Brax's
        wrappers, which read `rng.shape[:-1]`)."""
        qpos, qvel = self._reset_noise(rng)
        return self.reset_to(qpos, qvel)

    def reset_to(self, qpos: jax.Array, qvel: jax.Array) -> State:
        """The state at a given (qpos [nq], qvel [nv]), as Gymnasium's `set_state` makes it
        (positions and velocities set, then `mj_forward`). vmap it for a batch."""
        qpos = jnp.asarray(qpos, jnp.float32)
        qvel = jnp.asarray(qvel, jnp.float32)
        if qpos.shape != (self.mj_model.nq,) or qvel.shape != (self.mj_model.nv,):
            raise ValueError(f"reset_to expects qpos [{self.mj_model.nq}] and qvel "
                             f"[{self.mj_model.nv}], got {qpos.shape} and {qvel.shape}")
        data = mjx.make_data(self.sys).replace(qpos=qpos, qvel=qvel)
        data = mjx.forward(self.sys, data)
        zero = jnp.zeros((), jnp.float32)
        metrics = {name: zero for name in self._metric_names()}
        metrics["x_position"] = qpos[0]
        return State(pipeline_state=data, obs=self._observation(data), reward=zero, done=zero,
                     metrics=metrics, info={})

    def step(self, state: State, action: jax.Array) -> State:
        """One env step: ctrl = action, `frame_skip` MJX steps, then Gymnasium's formulas.

        action: [act_dim]; MuJoCo clamps it to the actuator range, the control cost uses it
        unclipped (as Gymnasium does).
        """
        before = state.pipeline_state
        data = before.replace(ctrl=jnp.asarray(action, before.ctrl.dtype))
        # fori_loop, not a Python loop: one copy of the (large) RK4 step in the compiled program.
        data = jax.lax.fori_loop(0, self.frame_skip, lambda _, d: mjx.step(self.sys, d), data)
        x_velocity = (data.qpos[0] - before.qpos[0]) / self.dt
        healthy = self._is_healthy(data)
        terms = self._reward_terms(x_velocity, action, healthy)
        reward = sum(terms.values())
        done = jnp.logical_not(healthy) if self.terminates else jnp.zeros((), bool)
        metrics = dict(terms, x_position=data.qpos[0], x_velocity=x_velocity)
        return state.replace(pipeline_state=data, obs=self._observation(data),
                             reward=reward.astype(jnp.float32), done=done.astype(jnp.float32),
                             metrics={k: v.astype(jnp.float32) for k, v in metrics.items()})

    # --- helpers for subclasses -------------------------------------------------------------

    def _metric_names(self) -> tuple[str, ...]:
        names = tuple(self._reward_terms(jnp.zeros(()), jnp.zeros((self.action_size,)),
                                         jnp.ones((), bool)))
        return names + ("x_position", "x_velocity")

    def _positions_velocities(self, data: mjx.Data, clip_velocity: float | None) -> jax.Array:
        """[qpos (minus x), qvel (optionally clipped)]: every locomotion env's observation."""
        qpos = data.qpos[1:] if self._exclude_x else data.qpos
        qvel = data.qvel
        if clip_velocity is not None:
            qvel = jnp.clip(qvel, -clip_velocity, clip_velocity)
        return jnp.concatenate([qpos, qvel]).astype(jnp.float32)

    def _uniform_noise(self, key: jax.Array, scale: float, size: int) -> jax.Array:
        return jax.random.uniform(key, (size,), jnp.float32, -scale, scale)

    def _uniform_reset(self, key: jax.Array, scale: float) -> tuple[jax.Array, jax.Array]:
        """Gymnasium's usual reset: qpos0 + U(-scale, scale), qvel 0 + U(-scale, scale)."""
        qpos_key, qvel_key = jax.random.split(key)
        return (self.init_qpos + self._uniform_noise(qpos_key, scale, self.mj_model.nq),
                self.init_qvel + self._uniform_noise(qvel_key, scale, self.mj_model.nv))

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(version={self.version!r}, "
                f"iterations={self.mj_model.opt.iterations}, "
                f"ls_iterations={self.mj_model.opt.ls_iterations})")
