import math

import numpy as np
import pytest
import torch
from highway_env import utils

from torchrl_frm.envs.geometry import box_collisions, boxes_overlap, ray_to_boxes, ray_to_lines


def pose(x, y, h):
    return torch.tensor([x, y, h], dtype=torch.float64)


@pytest.mark.parametrize(
    ("dx", "dy", "h", "expected"),
    [
        (4.9, 0.0, 0.0, True),
        (5.1, 0.0, 0.0, False),
        (0.0, 1.9, 0.0, True),
        (0.0, 2.1, 0.0, False),
        (3.4, 0.0, math.pi / 2, True),
        (3.6, 0.0, math.pi / 2, False),
    ],
)
def test_boxes_overlap_hand_cases(dx, dy, h, expected):
    assert bool(boxes_overlap(pose(0, 0, 0), pose(dx, dy, h))) is expected


def _polygon(x, y, h, length=5.0, width=2.0):
    points = np.array(
        [
            [-length / 2, -width / 2],
            [-length / 2, width / 2],
            [length / 2, width / 2],
            [length / 2, -width / 2],
        ]
    ).T
    rotation = np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])
    points = (rotation @ points).T + np.array([x, y])
    return np.vstack([points, points[:1]])


def test_boxes_overlap_matches_highway_env_polygons():
    rng = np.random.default_rng(0)
    a = np.column_stack(
        [rng.uniform(-6, 6, 3000), rng.uniform(-4, 4, 3000), rng.uniform(-np.pi, np.pi, 3000)]
    )
    b = np.zeros_like(a)
    ours = boxes_overlap(torch.as_tensor(a), torch.as_tensor(b)).numpy()
    theirs = [
        utils.are_polygons_intersecting(_polygon(*p), _polygon(*q), np.zeros(2), np.zeros(2))[0]
        for p, q in zip(a, b, strict=True)
    ]
    assert 0.2 < ours.mean() < 0.8  # both outcomes are exercised
    np.testing.assert_array_equal(ours, np.asarray(theirs))


@pytest.mark.parametrize("dense", [False, True])
def test_ray_to_boxes_distances(dense):
    origin = torch.zeros(1, 2, dtype=torch.float64)
    angles = torch.tensor([[0.0, math.pi, math.pi / 2]], dtype=torch.float64)
    boxes = torch.tensor([[[20.0, 0.0, 0.0], [0.0, 10.0, math.pi / 2]]], dtype=torch.float64)
    present = torch.tensor([[True, True]])
    d = ray_to_boxes(origin, angles, boxes, present, 50.0, dense=dense)
    torch.testing.assert_close(d, torch.tensor([[17.5, 50.0, 7.5]], dtype=torch.float64))
    # An absent box is not seen; the origin inside a box reads 0.
    d = ray_to_boxes(origin, angles, boxes, torch.tensor([[False, True]]), 50.0, dense=dense)
    assert d[0, 0] == 50.0
    inside = ray_to_boxes(
        torch.tensor([[20.5, 0.3]], dtype=torch.float64), angles, boxes, present, 50.0, dense=dense
    )
    torch.testing.assert_close(inside, torch.zeros(1, 3, dtype=torch.float64))


def _ray_to_box_dense(origin, angle, box, max_range, steps=20001):
    # Brute force: march along the ray and test the box at every point.
    t = torch.linspace(0, max_range, steps, dtype=torch.float64)
    points = origin + t[:, None] * torch.tensor([math.cos(angle), math.sin(angle)])
    rel = points - box[:2]
    c, s = math.cos(box[2]), math.sin(box[2])
    inside = ((rel[:, 0] * c + rel[:, 1] * s).abs() <= 2.5) & (
        (-rel[:, 0] * s + rel[:, 1] * c).abs() <= 1.0
    )
    return t[inside][0].item() if inside.any() else max_range


def test_ray_to_boxes_matches_ray_marching_near_the_range_limit():
    """Boxes whose centre lies beyond the range but whose near face is within it are still seen."""
    rng = np.random.default_rng(1)
    count = 60
    boxes = torch.as_tensor(
        np.column_stack(
            [rng.uniform(-55, 55, count), rng.uniform(-55, 55, count), rng.uniform(-3, 3, count)]
        )
    )
    boxes[0] = torch.tensor([52.0, 0.0, 0.0], dtype=torch.float64)  # centre out, face at 49.5 m
    boxes[1] = torch.tensor([0.0, -53.0, 0.0], dtype=torch.float64)  # face at 52 m: not seen
    origin = torch.zeros(1, 2, dtype=torch.float64)
    angles = torch.tensor([[0.0, -math.pi / 2]], dtype=torch.float64)
    for index in range(count):
        box = boxes[index]
        ours = ray_to_boxes(
            origin, angles, box.view(1, 1, 3), torch.ones(1, 1, dtype=torch.bool), 50.0
        )
        for r, angle in enumerate(angles[0].tolist()):
            expected = _ray_to_box_dense(origin[0], angle, box, 50.0)
            assert ours[0, r].item() == pytest.approx(expected, abs=5e-3), (index, r)
    assert ray_to_boxes(
        origin, angles, boxes[:2].unsqueeze(0), torch.ones(1, 2, dtype=torch.bool), 50.0
    ).tolist() == [[49.5, 50.0]]


def test_ray_to_boxes_dense_equals_compacted_bit_for_bit():
    """Masking the far boxes gives the compacted list's bits, near the range limit included."""
    generator = torch.Generator().manual_seed(0)
    poses = torch.rand(32, 16, 3, generator=generator, dtype=torch.float64) * 140 - 70
    present = torch.rand(32, 16, generator=generator) < 0.7
    origin = torch.rand(32, 2, generator=generator, dtype=torch.float64) * 10
    angles = torch.rand(32, 72, generator=generator, dtype=torch.float64) * 2 * math.pi
    compacted = ray_to_boxes(origin, angles, poses, present, 50.0)
    dense = ray_to_boxes(origin, angles, poses, present, 50.0, dense=True)
    assert torch.equal(dense, compacted)
    assert 0.05 < (compacted < 50.0).double().mean() < 0.95


def test_ray_to_lines_distances():
    angles = torch.tensor([[math.pi / 2, math.pi / 6, -math.pi / 2, 0.0]], dtype=torch.float64)
    lines = torch.tensor([[6.0, torch.nan]], dtype=torch.float64)
    d = ray_to_lines(torch.zeros(1, dtype=torch.float64), angles, lines, 50.0)
    torch.testing.assert_close(d, torch.tensor([[6.0, 12.0, 50.0, 50.0]], dtype=torch.float64))


def test_swept_collisions_match_highway_env():
    rng = np.random.default_rng(1)
    n = 2000
    a = np.column_stack(
        [rng.uniform(-8, 8, n), rng.uniform(-4, 4, n), rng.uniform(-np.pi, np.pi, n)]
    )
    b = np.column_stack([np.zeros(n), np.zeros(n), rng.uniform(-0.3, 0.3, n)])
    da, db = rng.uniform(-3, 3, (n, 2)), rng.uniform(-3, 3, (n, 2))
    inter, will, trans = (
        t.numpy() for t in box_collisions(*(torch.as_tensor(x) for x in (a, b, da, db)))
    )
    ref = [
        utils.are_polygons_intersecting(_polygon(*p), _polygon(*q), u, v)
        for p, q, u, v in zip(a, b, da, db, strict=True)
    ]
    np.testing.assert_array_equal(inter, [r[0] for r in ref])
    np.testing.assert_array_equal(will, [r[1] for r in ref])
    assert 0.1 < will.mean() < 0.9 and will.sum() > inter.sum()
    expected = np.array([r[2] if r[1] else np.zeros(2) for r in ref])
    np.testing.assert_allclose(trans, expected, atol=1e-9)
