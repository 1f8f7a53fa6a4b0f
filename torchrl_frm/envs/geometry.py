"""Batched 2-D geometry of vehicles on a straight highway: oriented boxes and range sensors.

One implementation, shared by the adversary's overlap test, the observation's lidar and the batched
simulator's collision check. Poses are ``[..., 3]`` tensors ``(x, y, heading)`` in metres and
radians, world frame (x along the road, y across it, lane ``i`` centred at ``y = 4 i``).
"""

from __future__ import annotations

import torch

VEHICLE_LENGTH = 5.0
"""Vehicle length [m] (highway-env's ``Vehicle.LENGTH``)."""
VEHICLE_WIDTH = 2.0
"""Vehicle width [m] (highway-env's ``Vehicle.WIDTH``)."""


def boxes_overlap(
    pose_a: torch.Tensor,
    pose_b: torch.Tensor,
    length: float = VEHICLE_LENGTH,
    width: float = VEHICLE_WIDTH,
) -> torch.Tensor:
    """Whether two oriented rectangles overlap (separating-axis test).

    Args:
        pose_a: ``[..., 3]`` pose (box centre and heading).
        pose_b: ``[..., 3]`` pose, broadcastable with ``pose_a``.
        length: box length [m], the same for both boxes.
        width: box width [m].

    Returns:
        bool tensor ``[...]``; touching boxes do not overlap.
    """
    delta = pose_b[..., :2] - pose_a[..., :2]
    ca, sa = torch.cos(pose_a[..., 2]), torch.sin(pose_a[..., 2])
    cb, sb = torch.cos(pose_b[..., 2]), torch.sin(pose_b[..., 2])
    axes = (
        torch.stack([torch.stack([ca, sa], -1), torch.stack([-sa, ca], -1)], -2),
        torch.stack([torch.stack([cb, sb], -1), torch.stack([-sb, cb], -1)], -2),
    )
    half = torch.tensor([length / 2, width / 2], dtype=pose_a.dtype, device=pose_a.device)
    separated = torch.zeros(
        torch.broadcast_shapes(pose_a.shape, pose_b.shape)[:-1],
        dtype=torch.bool,
        device=pose_a.device,
    )
    for axis in (*axes[0].unbind(-2), *axes[1].unbind(-2)):
        # Projection radius of a box on `axis` = sum over its own axes of half-size * |cos|.
        radius_a = (half * (axes[0] * axis.unsqueeze(-2)).sum(-1).abs()).sum(-1)
        radius_b = (half * (axes[1] * axis.unsqueeze(-2)).sum(-1).abs()).sum(-1)
        gap = (delta * axis).sum(-1).abs()
        separated = separated | (gap >= radius_a + radius_b)
    return ~separated


def ray_to_lines(
    origin_y: torch.Tensor, angles: torch.Tensor, line_y: torch.Tensor, max_range: float
) -> torch.Tensor:
    """Distance along rays to the nearest of a set of lines ``y = c`` (road edges, lane lines).

    Args:
        origin_y: ``[B]`` ray origins' y [m].
        angles: ``[B, R]`` world-frame ray angles [rad].
        line_y: ``[B, L]`` line ordinates [m]; NaN marks an absent line.
        max_range: sensor range [m], returned where no line is hit.

    Returns:
        ``[B, R]`` distances in ``[0, max_range]``.
    """
    sin = torch.sin(angles).unsqueeze(-1)
    safe_sin = torch.where(sin.abs() < 1e-9, torch.full_like(sin, 1e-9), sin)
    t = (line_y.unsqueeze(1) - origin_y[:, None, None]) / safe_sin
    t = torch.where((t >= 0) & ~torch.isnan(t), t, torch.full_like(t, max_range))
    return t.amin(-1).clamp(max=max_range)


def ray_to_boxes(
    origin: torch.Tensor,
    angles: torch.Tensor,
    poses: torch.Tensor,
    present: torch.Tensor,
    max_range: float,
    length: float = VEHICLE_LENGTH,
    width: float = VEHICLE_WIDTH,
) -> torch.Tensor:
    """Lidar: distance along rays to the nearest oriented box (slab test in each box's frame).

    Args:
        origin: ``[B, 2]`` ray origin (x, y) [m].
        angles: ``[B, R]`` world-frame ray angles [rad].
        poses: ``[B, V, 3]`` box poses.
        present: ``[B, V]`` bool, which boxes exist.
        max_range: sensor range [m], returned where no box is hit.
        length: box length [m].
        width: box width [m].

    Returns:
        ``[B, R]`` distances in ``[0, max_range]`` (0 if the origin lies inside a box).
    """
    c, s = torch.cos(poses[..., 2]), torch.sin(poses[..., 2])  # [B, V]
    rel = origin.unsqueeze(1) - poses[..., :2]  # [B, V, 2]
    # Ray origin and direction in each box frame: [B, R, V].
    ox = (rel[..., 0] * c + rel[..., 1] * s).unsqueeze(1)
    oy = (-rel[..., 0] * s + rel[..., 1] * c).unsqueeze(1)
    rel_angle = angles.unsqueeze(-1) - poses[..., 2].unsqueeze(1)
    dx, dy = torch.cos(rel_angle), torch.sin(rel_angle)
    t_near = torch.zeros_like(dx)
    t_far = torch.full_like(dx, max_range)
    for o, d, half in ((ox, dx, length / 2), (oy, dy, width / 2)):
        parallel = d.abs() < 1e-9
        safe_d = torch.where(parallel, torch.ones_like(d), d)
        t1, t2 = (-half - o) / safe_d, (half - o) / safe_d
        lo, hi = torch.minimum(t1, t2), torch.maximum(t1, t2)
        inside = o.abs() <= half
        lo = torch.where(
            parallel,
            torch.where(inside, torch.zeros_like(lo), torch.full_like(lo, 2 * max_range)),
            lo,
        )
        hi = torch.where(
            parallel, torch.where(inside, torch.full_like(hi, max_range), -torch.ones_like(hi)), hi
        )
        t_near, t_far = torch.maximum(t_near, lo), torch.minimum(t_far, hi)
    hit = (t_near <= t_far) & present.unsqueeze(1)
    distance = torch.where(hit, t_near, torch.full_like(t_near, max_range))
    return distance.amin(-1).clamp(max=max_range)
