"""Hopper (Gymnasium `Hopper-v5` / `Hopper-v4`) in MJX.

Model: Gymnasium's `hopper.xml` (both versions), RK4, timestep 0.002, frame_skip 4 (dt 0.008).
obs [11] = qpos[1:] [5] ++ clip(qvel, -10, 10) [6]; action [3] in [-1, 1].
reward = healthy_reward * healthy + forward_reward_weight * dx/dt - ctrl_cost_weight * |a|^2.
healthy = all(-100 < [qpos[2:], qvel] < 100) and 0.7 < z < inf and -0.2 < angle < 0.2, with
(z, angle) = qpos[1:3] and strict inequalities; termination = not healthy.
Reset: qpos0 + U(-5e-3, 5e-3), qvel U(-5e-3, 5e-3).

v4 differs only in the healthy reward: it is paid on every step, including the terminating one
(`float(is_healthy or terminate_when_unhealthy)`); v5 pays it only while healthy.
"""
from __future__ import annotations

import jax.numpy as jnp

from cac_jax.envs.base import LocomotionEnv, inside, upright_reward_terms


class Hopper(LocomotionEnv):
    """MJX Hopper; see the module docstring. Keyword arguments mirror Gymnasium's."""

    xml_file = "hopper.xml"
    frame_skip = 4

    def __init__(self, version: str = "v5", *, forward_reward_weight: float = 1.0,
                 ctrl_cost_weight: float = 1e-3, healthy_reward: float = 1.0,
                 terminate_when_unhealthy: bool = True,
                 healthy_state_range: tuple[float, float] = (-100.0, 100.0),
                 healthy_z_range: tuple[float, float] = (0.7, float("inf")),
                 healthy_angle_range: tuple[float, float] = (-0.2, 0.2),
                 reset_noise_scale: float = 5e-3, **options):
        super().__init__(version, **options)
        self.forward_reward_weight = forward_reward_weight
        self.ctrl_cost_weight = ctrl_cost_weight
        self.healthy_reward = healthy_reward
        self.terminate_when_unhealthy = terminate_when_unhealthy
        self.healthy_state_range = healthy_state_range
        self.healthy_z_range = healthy_z_range
        self.healthy_angle_range = healthy_angle_range
        self.reset_noise_scale = reset_noise_scale

    @property
    def terminates(self) -> bool:
        return self.terminate_when_unhealthy

    def _observation(self, data):
        return self._positions_velocities(data, clip_velocity=10.0)

    def _is_healthy(self, data):
        z, angle = data.qpos[1], data.qpos[2]
        state = jnp.concatenate([data.qpos[2:], data.qvel])  # Gymnasium: state_vector()[2:]
        return (jnp.all(inside(state, *self.healthy_state_range))
                & inside(z, *self.healthy_z_range) & inside(angle, *self.healthy_angle_range))

    def _reward_terms(self, x_velocity, action, healthy):
        return upright_reward_terms(self, x_velocity, action, healthy)

    def _reset_noise(self, key):
        return self._uniform_reset(key, self.reset_noise_scale)
