"""HalfCheetah (Gymnasium `HalfCheetah-v5` / `HalfCheetah-v4`, identical dynamics) in MJX.

Model: Gymnasium's `half_cheetah.xml`, Euler, timestep 0.01, frame_skip 5 (dt 0.05).
obs [17] = qpos[1:] [8] ++ qvel [9] (no velocity clipping); action [6] in [-1, 1].
reward = forward_reward_weight * dx/dt - ctrl_cost_weight * |a|^2 (ctrl cost 0.1); never
terminates. Reset: qpos0 + U(-0.1, 0.1), qvel 0.1 * N(0, 1).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from cac_jax.envs.base import LocomotionEnv


class HalfCheetah(LocomotionEnv):
    """MJX HalfCheetah; see the module docstring. Keyword arguments mirror Gymnasium's."""

    xml_file = "half_cheetah.xml"
    frame_skip = 5

    def __init__(self, version: str = "v5", *, forward_reward_weight: float = 1.0,
                 ctrl_cost_weight: float = 0.1, reset_noise_scale: float = 0.1, **options):
        super().__init__(version, **options)
        self.forward_reward_weight = forward_reward_weight
        self.ctrl_cost_weight = ctrl_cost_weight
        self.reset_noise_scale = reset_noise_scale

    @property
    def terminates(self) -> bool:
        return False

    def _observation(self, data):
        return self._positions_velocities(data, clip_velocity=None)

    def _is_healthy(self, data):
        return jnp.ones((), bool)

    def _reward_terms(self, x_velocity, action, healthy):
        del healthy
        return {
            "reward_forward": self.forward_reward_weight * x_velocity,
            "reward_ctrl": -self.ctrl_cost_weight * jnp.sum(jnp.square(action)),
        }

    def _reset_noise(self, key):
        qpos_key, qvel_key = jax.random.split(key)
        scale = self.reset_noise_scale
        qpos = self.init_qpos + self._uniform_noise(qpos_key, scale, self.mj_model.nq)
        # Gymnasium draws the cheetah's initial velocity from a Gaussian, not a uniform.
        qvel = self.init_qvel + scale * jax.random.normal(qvel_key, (self.mj_model.nv,))
        return qpos, qvel
