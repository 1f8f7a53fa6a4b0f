"""Batched 2-D geometry of vehicles on a straight highway: oriented boxes and range sensors.

One implementation, shared by the adversary's overlap test, the observation's lidar and the batched
simulator's collision check. Poses are ``[..., 3]`` tensors ``(x, y, heading)`` in metres and
radians, world frame (x along the road, y across it, lane ``i`` centred at ``y = 4 i``).
"""

from __future__ import annotations

import math

import torch

VEHICLE_LENGTH = 5.0
"""Vehicle length [m] (highway-env's ``Vehicle.LENGTH``)."""
VEHICLE_WIDTH = 2.0
"""Vehicle width [m] (highway-env's ``Vehicle.WIDTH``)."""
VEHICLE_DIAGONAL = math.hypot(VEHICLE_LENGTH, VEHICLE_WIDTH)
"""Two vehicle boxes can only overlap when their centres are at most this far apart [m]."""


def _box_axes(pose: torch.Tensor) -> torch.Tensor:
    """``[..., 2, 2]`` unit vectors of a box's length and width directions."""
    cos, sin = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    return torch.stack([torch.stack([cos, sin], -1), torch.stack([-sin, cos], -1)], -2)


def _dot(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    # Two-component dot product without a reduction kernel (much faster on small trailing dims).
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1]


def _projections(
    delta: torch.Tensor,
    axes_a: torch.Tensor,
    axes_b: torch.Tensor,
    normals: torch.Tensor,
    half: tuple[float, float],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Both boxes projected on ``normals [..., K, 2]``: a's radius, b's interval, centred on a."""
    x_a, y_a = axes_a[..., 0, :].unsqueeze(-2), axes_a[..., 1, :].unsqueeze(-2)
    x_b, y_b = axes_b[..., 0, :].unsqueeze(-2), axes_b[..., 1, :].unsqueeze(-2)
    radius_a = half[0] * _dot(x_a, normals).abs() + half[1] * _dot(y_a, normals).abs()
    radius_b = half[0] * _dot(x_b, normals).abs() + half[1] * _dot(y_b, normals).abs()
    centre_b = _dot(delta.unsqueeze(-2), normals)
    return radius_a, centre_b - radius_b, centre_b + radius_b


def _interval_distance(lo_a, hi_a, lo_b, hi_b):
    # highway-env's utils.interval_distance: > 0 when the intervals are apart.
    return torch.where(lo_a < lo_b, lo_b - hi_a, lo_a - hi_b)


def box_collisions(
    pose_a: torch.Tensor,
    pose_b: torch.Tensor,
    displacement_a: torch.Tensor,
    displacement_b: torch.Tensor,
    length: float = VEHICLE_LENGTH,
    width: float = VEHICLE_WIDTH,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Separating-axis test of two oriented rectangles, now and after a displacement.

    The same test as highway-env's ``utils.are_polygons_intersecting`` (touching counts as
    intersecting), over the eight polygon edge normals in its order.

    Args:
        pose_a: ``[..., 3]`` pose (box centre and heading).
        pose_b: ``[..., 3]`` pose, broadcastable with ``pose_a``.
        displacement_a: ``[..., 2]`` displacement of box a over the next frame.
        displacement_b: ``[..., 2]`` displacement of box b.
        length: box length [m], the same for both boxes.
        width: box width [m].

    Returns:
        ``(intersecting [...], will_intersect [...], translation [..., 2])``: whether the boxes
        overlap, whether they will once a moves by its displacement relative to b, and the
        shortest translation of a that separates them then (zero if they will not overlap).
    """
    delta = pose_b[..., :2] - pose_a[..., :2]
    axes_a, axes_b = _box_axes(pose_a), _box_axes(pose_b)
    axes_a, axes_b = torch.broadcast_tensors(axes_a, axes_b)
    x_a, y_a = axes_a.unbind(-2)
    x_b, y_b = axes_b.unbind(-2)
    # highway-env's outward edge normals, in its order: the interval distance of overlapping
    # intervals depends on the normal's sign, and so does the chosen translation.
    normals = torch.stack([-x_a, y_a, x_a, -y_a, -x_b, y_b, x_b, -y_b], -2)  # [..., 8, 2]
    half = (length / 2, width / 2)
    radius_a, lo_b, hi_b = _projections(delta, axes_a, axes_b, normals, half)
    intersecting = ~(_interval_distance(-radius_a, radius_a, lo_b, hi_b) > 0).any(-1)
    sweep = _dot((displacement_a - displacement_b).unsqueeze(-2), normals)
    distance = _interval_distance(
        -radius_a + sweep.clamp(max=0), radius_a + sweep.clamp(min=0), lo_b, hi_b
    )
    will = ~(distance > 0).any(-1)
    smallest = distance.abs().argmin(-1, keepdim=True)  # first minimum, as highway-env's strict <
    axis = normals.gather(-2, smallest.unsqueeze(-1).expand(*smallest.shape, 2)).squeeze(-2)
    away = torch.where((_dot(-delta, axis) > 0).unsqueeze(-1), axis, -axis)
    translation = distance.abs().gather(-1, smallest) * away
    return (
        intersecting,
        will,
        torch.where(will.unsqueeze(-1), translation, torch.zeros_like(translation)),
    )


def boxes_overlap(
    pose_a: torch.Tensor,
    pose_b: torch.Tensor,
    length: float = VEHICLE_LENGTH,
    width: float = VEHICLE_WIDTH,
) -> torch.Tensor:
    """Whether two oriented rectangles overlap (separating axes; touching counts as overlap).

    The same test as `box_collisions`' first output, one axis at a time, so that large
    broadcasts (the adversary's ``[B, J, M, K]``) do not grow by the axis count.

    Args:
        pose_a: ``[..., 3]`` pose (box centre and heading).
        pose_b: ``[..., 3]`` pose, broadcastable with ``pose_a``.
        length: box length [m], the same for both boxes.
        width: box width [m].
    """
    delta = pose_b[..., :2] - pose_a[..., :2]
    axes_a, axes_b = _box_axes(pose_a), _box_axes(pose_b)
    half = (length / 2, width / 2)
    separated = None
    for axis in (*axes_a.unbind(-2), *axes_b.unbind(-2)):
        radius_a, lo_b, hi_b = _projections(delta, axes_a, axes_b, axis.unsqueeze(-2), half)
        apart = (_interval_distance(-radius_a, radius_a, lo_b, hi_b) > 0).squeeze(-1)
        separated = apart if separated is None else separated | apart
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
    dense: bool = False,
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
        dense: cast against every box and mask the far ones (no data-dependent shape: no host
            sync on a GPU) instead of a compacted list of the near ones; the same bits.

    Returns:
        ``[B, R]`` distances in ``[0, max_range]`` (0 if the origin lies inside a box).
    """
    # Only boxes that can reach into the range count: compacted ([P]) or masked ([B, V]).
    rel = origin.unsqueeze(1) - poses[..., :2]  # [B, V, 2]
    reach = max_range + math.hypot(length, width) / 2
    near = present & (_dot(rel, rel) <= reach * reach)
    if dense:
        b = torch.arange(len(rel), device=rel.device).unsqueeze(-1)
        v = torch.arange(rel.shape[1], device=rel.device).unsqueeze(0)
    else:
        b, v = near.nonzero(as_tuple=True)
    rel, heading, angles_b = rel[b, v], poses[b, v, 2], angles[b]  # [..., 2], [...], [..., R]
    c, s = torch.cos(heading).unsqueeze(-1), torch.sin(heading).unsqueeze(-1)
    # Ray origin and direction in each box frame: [..., R].
    ox = rel[..., :1] * c + rel[..., 1:] * s
    oy = -rel[..., :1] * s + rel[..., 1:] * c
    rel_angle = angles_b - heading.unsqueeze(-1)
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
    distance = torch.where(t_near <= t_far, t_near, torch.full_like(t_near, max_range))
    if dense:
        distance = torch.where(near.unsqueeze(-1), distance, max_range)
        return distance.amin(1).clamp(max=max_range)
    nearest = torch.full_like(angles, max_range)
    nearest = nearest.scatter_reduce(0, b.unsqueeze(-1).expand_as(distance), distance, "amin")
    return nearest.clamp(max=max_range)
