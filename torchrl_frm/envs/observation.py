"""The 101-dim observation, modelled on CAT's state vector; every entry is clipped into [0, 1].

One function, [`observe`][torchrl_frm.envs.observation.observe], computes it from batched vehicle
states, for every backend. Blocks
([`OBSERVATION_LAYOUT`][torchrl_frm.envs.observation.OBSERVATION_LAYOUT]): ego state (6), navigation
(10), side detector (30 rays to the road
edges, 50 m), lane-line detector (12 rays to the lane dividers, 20 m), lidar (30 rays to vehicle
boxes, 50 m), the 3 nearest vehicles' relative states (12), lateral road position (1). The entry
by entry table, with scales, is in ``docs/driving.md``.
"""

from __future__ import annotations

import math

import torch

from torchrl_frm.envs.geometry import ray_to_boxes, ray_to_lines
from torchrl_frm.envs.rules import road_edges, route_completion
from torchrl_frm.envs.scenarios import LANE_WIDTH, MAX_LANES

OBS_DIM = 101
SIDE_RAYS, LANE_RAYS, LIDAR_RAYS, NEAREST = 30, 12, 30, 3
SIDE_RANGE, LANE_RANGE, LIDAR_RANGE, NEAR_RANGE = 50.0, 20.0, 50.0, 50.0
SPEED_SCALE = 40.0
ROUTE_SCALE = 400.0
OBSERVATION_LAYOUT = {
    "ego": slice(0, 6),
    "navigation": slice(6, 16),
    "side_detector": slice(16, 46),
    "lane_detector": slice(46, 58),
    "lidar": slice(58, 88),
    "nearest_vehicles": slice(88, 100),
    "road_position": slice(100, 101),
}
"""Name -> slice of each block of the observation vector."""
NAVIGATION_ENTRIES = {"completion": 6, "route_left": 8, "speed_needed": 14}
"""Indices of three navigation entries (block entries 0, 2 and 8): the fraction of the route
completed, the metres of route left / ``ROUTE_SCALE``, and the speed still needed to arrive in
time / ``SPEED_SCALE``."""


def _ray_angles(heading: torch.Tensor, count: int) -> torch.Tensor:
    offsets = torch.arange(count, dtype=heading.dtype, device=heading.device) * (
        2 * math.pi / count
    )
    return heading[:, None] + offsets


def observe(
    ego: torch.Tensor,
    last_action: torch.Tensor,
    others: torch.Tensor,
    present: torch.Tensor,
    lanes: torch.Tensor,
    start_x: torch.Tensor,
    route_length: torch.Tensor,
    time: torch.Tensor,
    time_budget: torch.Tensor,
    dense: bool = False,
) -> torch.Tensor:
    """The observation of ``B`` egos.

    Args:
        ego: ``[B, 4]`` ego ``(x, y, heading, speed)``.
        last_action: ``[B, 2]`` last action in [-1, 1], ``(acceleration, steering)``.
        others: ``[B, V, 4]`` other vehicles' ``(x, y, heading, speed)``.
        present: ``[B, V]`` bool, which rows of ``others`` exist.
        lanes: ``[B]`` lane counts.
        start_x: ``[B]`` route start [m].
        route_length: ``[B]`` route length [m].
        time: ``[B]`` elapsed time [s].
        time_budget: ``[B]`` time budget [s].
        dense: the lidar without data-dependent shapes (see ``geometry.ray_to_boxes``).

    Returns:
        ``[B, 101]`` float tensor in [0, 1], laid out as in
        [`OBSERVATION_LAYOUT`][torchrl_frm.envs.observation.OBSERVATION_LAYOUT].
    """
    x, y, heading, speed = ego.unbind(-1)
    dtype = ego.dtype
    left, right = road_edges(lanes, dtype)
    road_width = right - left
    lane_index = torch.round(y / LANE_WIDTH).clamp(min=0).minimum(lanes.to(dtype) - 1)
    completion = route_completion(x, start_x, route_length)
    route_left = (route_length - (x - start_x)).clamp(min=0.0)
    time_left = (time_budget - time).clamp(min=0.0)
    ego_block = torch.stack(
        [
            speed / SPEED_SCALE,
            heading.clamp(-math.pi / 2, math.pi / 2) / math.pi + 0.5,
            (last_action[:, 0] + 1) / 2,
            (last_action[:, 1] + 1) / 2,
            (y - left) / road_width,
            (right - y) / road_width,
        ],
        -1,
    )
    navigation = torch.stack(
        [
            completion,
            time_left / time_budget,
            route_left / ROUTE_SCALE,
            (y - lane_index * LANE_WIDTH) / LANE_WIDTH + 0.5,
            lane_index / (MAX_LANES - 1),
            (lanes.to(dtype) - 1) / (MAX_LANES - 1),
            (lane_index > 0).to(dtype),
            (lane_index < lanes.to(dtype) - 1).to(dtype),
            route_left / time_left.clamp(min=0.5) / SPEED_SCALE,
            speed * torch.sin(heading) / 20.0 + 0.5,
        ],
        -1,
    )
    edges = torch.stack([left, right], -1)
    side = ray_to_lines(y, _ray_angles(heading, SIDE_RAYS), edges, SIDE_RANGE) / SIDE_RANGE
    dividers = (torch.arange(MAX_LANES - 1, dtype=dtype, device=ego.device) + 0.5) * LANE_WIDTH
    dividers = torch.where(
        dividers < right[:, None], dividers, torch.full_like(right[:, None], torch.nan)
    )
    lane_lines = ray_to_lines(y, _ray_angles(heading, LANE_RAYS), dividers, LANE_RANGE) / LANE_RANGE
    poses = others[..., :3]
    lidar = (
        ray_to_boxes(
            ego[:, :2], _ray_angles(heading, LIDAR_RAYS), poses, present, LIDAR_RANGE, dense=dense
        )
        / LIDAR_RANGE
    )
    nearest = _nearest_vehicles(ego, others, present)
    road_position = ((y - left) / road_width).unsqueeze(-1)
    obs = torch.cat([ego_block, navigation, side, lane_lines, lidar, nearest, road_position], -1)
    return obs.clamp(0.0, 1.0)


def _nearest_vehicles(
    ego: torch.Tensor, others: torch.Tensor, present: torch.Tensor
) -> torch.Tensor:
    x, y, heading, speed = ego.unbind(-1)
    c, s = torch.cos(heading)[:, None], torch.sin(heading)[:, None]
    dx_w, dy_w = others[..., 0] - x[:, None], others[..., 1] - y[:, None]
    vx = others[..., 3] * torch.cos(others[..., 2]) - (speed * torch.cos(heading))[:, None]
    vy = others[..., 3] * torch.sin(others[..., 2]) - (speed * torch.sin(heading))[:, None]
    features = torch.stack(
        [
            (dx_w * c + dy_w * s) / 100.0 + 0.5,
            (-dx_w * s + dy_w * c) / 100.0 + 0.5,
            (vx * c + vy * s) / SPEED_SCALE + 0.5,
            (-vx * s + vy * c) / SPEED_SCALE + 0.5,
        ],
        -1,
    )  # [B, V, 4]
    distance = (dx_w * dx_w + dy_w * dy_w).sqrt()  # not hypot: its rounding depends on layout
    distance = torch.where(
        present & (distance <= NEAR_RANGE), distance, torch.full_like(distance, torch.inf)
    )
    count = min(NEAREST, others.shape[1])
    order = distance.topk(count, dim=-1, largest=False).indices
    chosen = features.gather(1, order[..., None].expand(-1, -1, 4))
    found = distance.gather(1, order).isfinite().unsqueeze(-1)
    absent = torch.tensor([1.0, 0.5, 0.5, 0.5], dtype=ego.dtype, device=ego.device)
    chosen = torch.where(found, chosen, absent)
    if count < NEAREST:
        chosen = torch.cat([chosen, absent.expand(len(ego), NEAREST - count, 4)], 1)
    return chosen.flatten(1)
