"""Walker2d (Gymnasium `Walker2d-v5` / `Walker2d-v4`) in MJX.

Model: RK4, timestep 0.002, frame_skip 4 (dt 0.008). v5 loads `walker2d_v5.xml` (both feet
friction 1.9); v4 loads `walker2d.xml` (right foot 0.9, left foot 1.9).
obs [17] = qpos[1:] [8] ++ clip(qvel, -10, 10) [9]; action [6] in [-1, 1].
reward = healthy_reward * healthy + forward_reward_weight * dx/dt - ctrl_cost_weight * |a|^2.
healthy = 0.8 < z < 2.0 and -1 < angle < 1 with (z, angle) = qpos[1:3] (no state-range check);
termination = not healthy. Reset: qpos0 + U(-5e-3, 5e-3), qvel U(-5e-3, 5e-3).

v4 also pays the healthy reward on the terminating step (see `hopper.py`).
"""
from __future__ import annotations


from cac_jax.envs.base import LocomotionEnv, inside, upright_reward_terms


class Walker2d(LocomotionEnv):
    """MJX Walker2d; see the module docstring. Keyword arguments mirror Gymnasium's."""

    frame_skip = 4

    def __init__(self, version: str = "v5", *, forward_reward_weight: float = 1.0,
                 ctrl_cost_weight: float = 1e-3, healthy_reward: float = 1.0,
                 terminate_when_unhealthy: bool = True,
                 healthy_z_range: tuple[float, float] = (0.8, 2.0),
                 healthy_angle_range: tuple[float, float] = (-1.0, 1.0),
                 reset_noise_scale: float = 5e-3, **options):
        # The XML is the one real v4/v5 physics difference (foot friction).
        self.xml_file = "walker2d.xml" if version == "v4" else "walker2d_v5.xml"
        super().__init__(version, **options)
        self.forward_reward_weight = forward_reward_weight
        self.ctrl_cost_weight = ctrl_cost_weight
        self.healthy_reward = healthy_reward
        self.terminate_when_unhealthy = terminate_when_unhealthy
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
        return inside(z, *self.healthy_z_range) & inside(angle, *self.healthy_angle_range)

    def _reward_terms(self, x_velocity, action, healthy):
        return upright_reward_terms(self, x_velocity, action, healthy)

    def _reset_noise(self, key):
        return self._uniform_reset(key, self.reset_noise_scale)
