"""A scripted ego that reads only the observation: IDM car following plus lane keeping.

It runs unchanged on every backend, as a TorchRL policy (``IDMLaneKeeper.as_policy()``), and is the
reference driver of the adversary's tests and benchmarks.
"""

from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_frm.envs.observation import OBSERVATION_LAYOUT, SPEED_SCALE
from torchrl_frm.envs.scenarios import LANE_WIDTH
from torchrl_frm.envs.specs import ACCELERATION_RANGE, STEERING_RANGE

WHEELBASE_HALF = 2.5
"""Half the vehicle length [m], the bicycle model's lever arm."""


class IDMLaneKeeper(nn.Module):
    """IDM car following and proportional lane keeping, from the 101-dim observation.

    The IDM leader is the nearest observed vehicle ahead within half a lane width.

    Args:
        target_speed: IDM desired speed [m/s].
        time_gap: IDM desired time headway [s].
        min_gap: IDM jam distance [m].
        max_accel: IDM maximum acceleration a [m/s^2].
        comfort_decel: IDM comfortable deceleration b [m/s^2].
        lateral_gain: lane keeping gain on the lateral offset [1/s].
        heading_gain: lane keeping gain on the heading error [1/s].

    Shapes: ``observation [..., 101] -> action [..., 2]`` (acceleration, steering) in [-1, 1].
    """

    def __init__(
        self,
        target_speed: float = 25.0,
        time_gap: float = 1.5,
        min_gap: float = 5.0,
        max_accel: float = 3.0,
        comfort_decel: float = 5.0,
        lateral_gain: float = 0.4,
        heading_gain: float = 1.0,
    ) -> None:
        super().__init__()
        self.target_speed, self.time_gap, self.min_gap = target_speed, time_gap, min_gap
        self.max_accel, self.comfort_decel = max_accel, comfort_decel
        self.lateral_gain, self.heading_gain = lateral_gain, heading_gain

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        """Action for each observation."""
        speed = observation[..., 0] * SPEED_SCALE
        heading = (observation[..., 1] - 0.5) * math.pi
        lane_offset = (observation[..., 9] - 0.5) * LANE_WIDTH
        near = observation[..., OBSERVATION_LAYOUT["nearest_vehicles"]].unflatten(-1, (-1, 4))
        dx = (near[..., 0] - 0.5) * 100.0
        dy = (near[..., 1] - 0.5) * 100.0
        dvx = (near[..., 2] - 0.5) * SPEED_SCALE
        ahead = (dx > 0) & (dy.abs() < LANE_WIDTH / 2) & (near[..., 0] < 1.0)
        gap = torch.where(ahead, dx - 5.0, torch.full_like(dx, torch.inf)).clamp(min=0.1)
        gap, leader = gap.min(-1)
        approach = -dvx.gather(-1, leader.unsqueeze(-1)).squeeze(-1)  # closing speed on the leader
        desired = (
            self.min_gap
            + speed * self.time_gap
            + speed * approach / (2 * math.sqrt(self.max_accel * self.comfort_decel))
        )
        interaction = torch.where(
            gap.isfinite(), (desired.clamp(min=0) / gap) ** 2, torch.zeros_like(gap)
        )
        squared = (speed.clamp(min=0) / self.target_speed) ** 2  # squares round the same anywhere
        accel = self.max_accel * (1 - squared * squared - interaction)
        heading_ref = torch.atan(-self.lateral_gain * lane_offset / speed.clamp(min=1.0))
        heading_rate = self.heading_gain * (heading_ref - heading)
        # Kinematic bicycle: heading rate = v sin(beta) / (L/2), tan(beta) = tan(steer) / 2.
        sin_beta = (heading_rate * WHEELBASE_HALF / speed.clamp(min=1.0)).clamp(-1, 1)
        steering = torch.atan(2 * torch.tan(torch.asin(sin_beta)))
        return torch.stack(
            [(accel / ACCELERATION_RANGE).clamp(-1, 1), (steering / STEERING_RANGE).clamp(-1, 1)],
            -1,
        )

    def as_policy(self) -> TensorDictModule:
        """The driver as a TorchRL policy: ``observation -> action``."""
        return TensorDictModule(self, in_keys=["observation"], out_keys=["action"])
