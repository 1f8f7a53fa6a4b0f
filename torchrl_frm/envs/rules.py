"""Episode rules shared by every backend: road edges, route completion, reward, termination.

All functions take batched ``[B]`` tensors, so the highway-env backend (B = 1) and the batched
simulator compute the same numbers from the same states.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from torchrl_frm.envs.scenarios import LANE_WIDTH


@dataclass(frozen=True)
class RewardConfig:
    """Reward in CAT's spirit: route progress, an arrival bonus, crash and off-road penalties.

    Attributes:
        progress: reward per metre of route progress (negative when moving backwards).
        arrival: bonus on arrival.
        off_road: reward on leaving the road (the episode ends).
        crash: reward on the step of the first vehicle-vehicle collision.
    """

    progress: float = 0.1
    arrival: float = 10.0
    off_road: float = -10.0
    crash: float = -5.0

    @classmethod
    def from_dict(cls, values: dict | RewardConfig | None) -> RewardConfig:
        """Build from a dict with any subset of the fields; unknown keys raise ``ValueError``."""
        if values is None:
            return cls()
        if isinstance(values, cls):
            return values
        unknown = set(values) - set(asdict(cls()))
        if unknown:
            raise ValueError(
                f"unknown reward terms {sorted(unknown)}; known: {sorted(asdict(cls()))}"
            )
        return cls(**{key: float(value) for key, value in values.items()})


def road_edges(lanes: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """``(left, right)`` road-edge ordinates [m] of ``[B]`` lane counts (lane 0 at y = 0)."""
    left = torch.full(lanes.shape, -LANE_WIDTH / 2, dtype=dtype, device=lanes.device)
    return left, (lanes.to(dtype) - 0.5) * LANE_WIDTH


def is_off_road(y: torch.Tensor, lanes: torch.Tensor) -> torch.Tensor:
    """Whether the ego's centre ``y`` lies outside the road (highway-env's ``not on_road``)."""
    left, right = road_edges(lanes, y.dtype)
    return (y < left) | (y > right)


def route_completion(
    x: torch.Tensor, start_x: torch.Tensor, route_length: torch.Tensor
) -> torch.Tensor:
    """Fraction of the route covered, in [0, 1]."""
    return ((x - start_x) / route_length).clamp(0.0, 1.0)


@dataclass
class StepOutcome:
    """What one decision step led to, ``[B]`` tensors."""

    reward: torch.Tensor
    route_completion: torch.Tensor
    arrived: torch.Tensor
    off_road: torch.Tensor
    crashed: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor


def step_outcome(
    *,
    x: torch.Tensor,
    prev_x: torch.Tensor,
    y: torch.Tensor,
    start_x: torch.Tensor,
    route_length: torch.Tensor,
    lanes: torch.Tensor,
    crashed: torch.Tensor,
    was_crashed: torch.Tensor,
    time: torch.Tensor,
    time_budget: torch.Tensor,
    terminate_on_crash: bool,
    reward: RewardConfig,
) -> StepOutcome:
    """Reward and episode end after a step.

    Arrival (the route's distance covered) and leaving the road terminate; a crash terminates
    only if ``terminate_on_crash`` (CAT: in evaluation, not in training); running out of time
    truncates (a time limit is not a terminal state).
    """
    completion = route_completion(x, start_x, route_length)
    arrived = (x - start_x) >= route_length
    off_road = is_off_road(y, lanes)
    new_crash = crashed & ~was_crashed
    value = (
        reward.progress * (x - prev_x)
        + reward.arrival * arrived.to(x.dtype)
        + reward.off_road * off_road.to(x.dtype)
        + reward.crash * new_crash.to(x.dtype)
    )
    terminated = arrived | off_road | (crashed & terminate_on_crash)
    truncated = ~terminated & (time >= time_budget - 1e-6)
    return StepOutcome(value, completion, arrived, off_road, crashed, terminated, truncated)
