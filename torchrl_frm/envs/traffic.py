"""Batched highway traffic: highway-env's vehicle models as tensor operations over ``[B, N]``.

Vehicle 0 of every env is the ego (a kinematic bicycle driven by the policy's action); the others
are IDM + MOBIL vehicles (highway-env's ``IDMVehicle``) or the adversary's replayed opponent.
Each function mirrors one highway-env method, with the same constants; differences are listed in
``docs/driving.md`` ("Batched backend: what differs").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch

from torchrl_frm.envs.geometry import VEHICLE_LENGTH, VEHICLE_WIDTH, box_collisions
from torchrl_frm.envs.scenarios import LANE_WIDTH, MAX_LANES, SPEED_LIMIT

# highway-env 1.12.1 constants (IDMVehicle, ControlledVehicle, Vehicle).
ACC_MAX = 6.0
COMFORT_ACC_MAX = 3.0
COMFORT_ACC_MIN = -5.0
DISTANCE_WANTED = 5.0 + VEHICLE_LENGTH
TIME_WANTED = 1.5
DELTA = 4.0
LANE_CHANGE_MIN_ACC_GAIN = 0.2
LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0
LANE_CHANGE_DELAY = 1.0
KP_LATERAL = 1 / 0.6
KP_HEADING = 1 / 0.2
MAX_STEERING_ANGLE = math.pi / 3
MAX_SPEED = 40.0
ON_LANE_MARGIN = LANE_WIDTH / 2 + 1.0  # highway-env's lane.on_lane(..., margin=1)
DIAGONAL = math.hypot(VEHICLE_LENGTH, VEHICLE_WIDTH)


class RowState:
    """Mixin of the batched simulator's state dataclasses: per-env rows of tensors."""

    def assign(self, rows: torch.Tensor, other: RowState) -> None:
        """Overwrite the envs at ``rows`` with ``other``'s (a partial reset)."""
        for field in fields(self):
            getattr(self, field.name)[rows] = getattr(other, field.name)


@dataclass
class Traffic(RowState):
    """The vehicles of ``B`` envs, ``N`` slots each (slot 0 = ego).

    Attributes:
        state: ``[B, N, 4]`` ``(x, y, heading, speed)``.
        action: ``[B, N, 2]`` ``(acceleration [m/s^2], steering [rad])`` being applied.
        present, is_idm, is_replay, crashed, has_impact: ``[B, N]`` bool.
        impact: ``[B, N, 2]`` displacement applied at the next frame (highway-env's ``impact``).
        target_speed: ``[B, N]`` IDM target speed; 0 for the ego and the replayed opponent, as
            highway-env's IDM reads ``getattr(vehicle, "target_speed", 0)`` for plain vehicles.
        lane, target_lane: ``[B, N]`` int64 lane indices.
        timer: ``[B, N]`` MOBIL decision timer [s].
        lanes: ``[B]`` int64 lane counts.
        plan: ``[B, T + 1, 4]`` the opponent's replayed states per frame; ``plan_frame`` ``[B]``.
    """

    state: torch.Tensor
    action: torch.Tensor
    present: torch.Tensor
    is_idm: torch.Tensor
    is_replay: torch.Tensor
    crashed: torch.Tensor
    has_impact: torch.Tensor
    impact: torch.Tensor
    target_speed: torch.Tensor
    lane: torch.Tensor
    target_lane: torch.Tensor
    timer: torch.Tensor
    lanes: torch.Tensor
    plan: torch.Tensor
    plan_frame: torch.Tensor


def not_zero(x: torch.Tensor, eps: float = 1e-2) -> torch.Tensor:
    """highway-env's ``utils.not_zero``: ``x`` if ``|x| > eps``, else ``+-eps`` (sign of ``x``)."""
    return torch.copysign(x.abs().clamp(min=eps), x)


def closest_lane(y: torch.Tensor, lanes: torch.Tensor) -> torch.Tensor:
    """Index of the lane whose centre is nearest ``y`` (ties to the lower index, as argmin)."""
    index = torch.ceil(y / LANE_WIDTH - 0.5).long()
    return torch.minimum(index.clamp(min=0), (lanes - 1).unsqueeze(-1).expand_as(index))


def take(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``values[b, index[b, i]]`` for ``values [B, N, ...]`` and ``index [B, N]``."""
    expanded = index.reshape(*index.shape, *([1] * (values.dim() - 2))).expand(
        *index.shape, *values.shape[2:]
    )
    return values.gather(1, expanded)


def idm_acceleration(
    follower: torch.Tensor,
    target_speed: torch.Tensor,
    leader: torch.Tensor,
    has_leader: torch.Tensor,
) -> torch.Tensor:
    """IDM acceleration (``IDMVehicle.acceleration``) of ``follower [..., 4]`` behind ``leader``."""
    x, _, heading, speed = follower.unbind(-1)
    desired = target_speed.clamp(0.0, SPEED_LIMIT)
    accel = COMFORT_ACC_MAX * (1 - (speed.clamp(min=0) / not_zero(desired).abs()) ** DELTA)
    gap = leader[..., 0] - x
    cos, sin = torch.cos(heading), torch.sin(heading)
    leader_cos, leader_sin = torch.cos(leader[..., 2]), torch.sin(leader[..., 2])
    closing = (speed * cos - leader[..., 3] * leader_cos) * cos + (
        speed * sin - leader[..., 3] * leader_sin
    ) * sin
    desired_gap = (
        DISTANCE_WANTED
        + speed * TIME_WANTED
        + speed * closing / (2 * math.sqrt(-COMFORT_ACC_MAX * COMFORT_ACC_MIN))
    )
    interaction = COMFORT_ACC_MAX * (desired_gap / not_zero(gap)) ** 2
    return accel - torch.where(has_leader, interaction, torch.zeros_like(interaction))


def desired_gap(follower: torch.Tensor, leader: torch.Tensor) -> torch.Tensor:
    """IDM desired gap [m] (``IDMVehicle.desired_gap``, projected)."""
    heading, speed = follower[..., 2], follower[..., 3]
    cos, sin = torch.cos(heading), torch.sin(heading)
    closing = (speed * cos - leader[..., 3] * torch.cos(leader[..., 2])) * cos + (
        speed * sin - leader[..., 3] * torch.sin(leader[..., 2])
    ) * sin
    return (
        DISTANCE_WANTED
        + speed * TIME_WANTED
        + speed * closing / (2 * math.sqrt(-COMFORT_ACC_MAX * COMFORT_ACC_MIN))
    )


@dataclass
class LaneNeighbours:
    """Preceding and following vehicle of every vehicle in every lane (``Road.neighbour_vehicles``).

    Attributes:
        front, rear: ``[B, N, L]`` slot index of the nearest vehicle ahead (``x_j >= x_i``) and
            behind in lane ``l``; a vehicle is in a lane when its centre is within 3 m of the
            lane's centre line (highway-env's ``on_lane`` with margin 1).
        has_front, has_rear: ``[B, N, L]`` whether they exist.
    """

    front: torch.Tensor
    rear: torch.Tensor
    has_front: torch.Tensor
    has_rear: torch.Tensor

    def query(
        self, lane: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(front, has_front, rear, has_rear)`` of each vehicle in ``lane [B, N]``."""
        index = lane.clamp(0, self.front.shape[-1] - 1).unsqueeze(-1)
        return tuple(
            t.gather(-1, index).squeeze(-1)
            for t in (self.front, self.has_front, self.rear, self.has_rear)
        )


def lane_neighbours(traffic: Traffic) -> LaneNeighbours:
    """The :class:`LaneNeighbours` table of the current positions.

    Vehicles are sorted by x once; in sorted order, the next (previous) vehicle in lane ``l`` is a
    reversed cumulative minimum (a cumulative maximum) of the lane members' positions.
    """
    x, y = traffic.state[..., 0], traffic.state[..., 1]
    batch, n = x.shape
    lane_y = torch.arange(MAX_LANES, dtype=y.dtype, device=y.device) * LANE_WIDTH
    in_lane = traffic.present.unsqueeze(-1) & (
        (y.unsqueeze(-1) - lane_y).abs() <= ON_LANE_MARGIN
    )  # [B, N, L]
    order = torch.where(traffic.present, x, torch.inf).argsort(-1)  # sorted slot indices
    rank = order.argsort(-1)  # sorted position of each slot
    member = in_lane.gather(1, order.unsqueeze(-1).expand_as(in_lane))  # [B, position, L]
    position = torch.arange(n, device=x.device).view(1, n, 1)
    nxt = torch.where(member, position, n).flip(1).cummin(1).values.flip(1)
    prv = torch.where(member, position, -1).cummax(1).values
    edge_n = torch.full_like(nxt[:, :1], n)
    edge_p = torch.full_like(prv[:, :1], -1)
    nxt = torch.cat([nxt[:, 1:], edge_n], 1)  # strictly after each position
    prv = torch.cat([edge_p, prv[:, :-1]], 1)  # strictly before
    index = rank.unsqueeze(-1).expand_as(nxt)
    front_pos, rear_pos = nxt.gather(1, index), prv.gather(1, index)  # [B, slot, L]
    has_front, has_rear = front_pos < n, rear_pos >= 0

    def slot_of(pos: torch.Tensor) -> torch.Tensor:
        flat = pos.clamp(0, n - 1).reshape(batch, -1)
        return order.gather(1, flat).reshape(pos.shape)

    return LaneNeighbours(
        front=slot_of(front_pos), rear=slot_of(rear_pos), has_front=has_front, has_rear=has_rear
    )


def steering_control(state: torch.Tensor, target_lane: torch.Tensor) -> torch.Tensor:
    """Lane-centre steering (``ControlledVehicle.steering_control`` on straight lanes) [rad]."""
    y, heading, speed = state[..., 1], state[..., 2], state[..., 3]
    lateral = y - target_lane.to(y.dtype) * LANE_WIDTH
    lateral_speed = -KP_LATERAL * lateral
    heading_ref = torch.asin((lateral_speed / not_zero(speed)).clamp(-1, 1)).clamp(
        -math.pi / 4, math.pi / 4
    )
    heading_rate = KP_HEADING * ((heading_ref - heading + math.pi) % (2 * math.pi) - math.pi)
    slip = torch.asin((VEHICLE_LENGTH / 2 / not_zero(speed) * heading_rate).clamp(-1, 1))
    return torch.atan(2 * torch.tan(slip)).clamp(-MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)


def act(traffic: Traffic, lane_changes: bool = True) -> None:
    """Decisions of the IDM vehicles for one frame (``IDMVehicle.act``), in place.

    The IDM accelerations that MOBIL and car following need are evaluated in one stacked call.
    """
    active = traffic.is_idm & traffic.present & ~traffic.crashed
    state, lane, speed_target = traffic.state, traffic.lane, traffic.target_speed
    table = lane_neighbours(traffic)
    front, has_front, _, _ = table.query(lane)
    followers, targets, leaders, has_leader = (
        [state],
        [speed_target],
        [take(state, front)],
        [has_front],
    )
    sides = (-1, 1) if lane_changes else ()
    for side in sides:
        new_front, has_new_front, new_rear, has_new_rear = table.query(lane + side)
        # What the new follower would brake behind us, and what we would get behind the new leader.
        followers += [take(state, new_rear), state]
        targets += [take(speed_target, new_rear), speed_target]
        leaders += [state, take(state, new_front)]
        has_leader += [torch.ones_like(has_front), has_new_front]
    accels = idm_acceleration(
        torch.stack(followers), torch.stack(targets), torch.stack(leaders), torch.stack(has_leader)
    )
    accel = accels[0]
    if lane_changes:
        _change_lane_policy(traffic, active, table, accel, accels[1:])
    changing = lane != traffic.target_lane
    if changing.any():
        target_front, has_target_front, _, _ = table.query(traffic.target_lane)
        target_accel = idm_acceleration(
            state, speed_target, take(state, target_front), has_target_front
        )
        accel = torch.where(changing, torch.minimum(accel, target_accel), accel)
    steering = steering_control(state, traffic.target_lane)
    traffic.action = torch.where(
        active.unsqueeze(-1),
        torch.stack([accel.clamp(-ACC_MAX, ACC_MAX), steering], -1),
        traffic.action,
    )


def _change_lane_policy(
    traffic: Traffic,
    active: torch.Tensor,
    table: LaneNeighbours,
    self_accel: torch.Tensor,
    side_accels: torch.Tensor,
) -> None:
    """MOBIL (``IDMVehicle.change_lane_policy``); ``side_accels`` = per side (imposed, predicted).

    highway-env runs the vehicles one after another: an ongoing change is aborted when another IDM
    vehicle just ahead targets the same lane, where vehicles earlier in the list already carry this
    frame's decisions. Decisions depend on positions only, so they are made first; the abort check
    then sees the earlier vehicles' new targets (two passes resolve an abort that cancels a rival).
    """
    state, lane, target = traffic.state, traffic.lane, traffic.target_lane
    changing = lane != target
    decided = target
    decide = active & ~changing & (traffic.timer > LANE_CHANGE_DELAY)
    if decide.any():
        traffic.timer = torch.where(decide, torch.zeros_like(traffic.timer), traffic.timer)
        for k, side in enumerate((-1, 1)):  # the right lane wins if both pass
            candidate = lane + side
            valid = (
                (candidate >= 0)
                & (candidate < traffic.lanes.unsqueeze(-1))
                & (state[..., 3].abs() >= 1)
            )
            _, _, _, has_new_rear = table.query(candidate)
            imposed = torch.where(has_new_rear, side_accels[2 * k], torch.zeros_like(self_accel))
            safe = ~(imposed < -LANE_CHANGE_MAX_BRAKING_IMPOSED)
            gain = ~(side_accels[2 * k + 1] - self_accel < LANE_CHANGE_MIN_ACC_GAIN)
            decided = torch.where(decide & valid & safe & gain, candidate, decided)
    final = decided
    if (changing & active).any():
        x = state[..., 0]
        n = x.shape[-1]
        gap = x.unsqueeze(1) - x.unsqueeze(-1)  # [B, i, j] = x_j - x_i
        near = (gap > 0) & (gap < desired_gap(state.unsqueeze(2), state.unsqueeze(1)))
        rival = (
            traffic.is_idm.unsqueeze(1)
            & traffic.present.unsqueeze(1)
            & ~torch.eye(n, dtype=torch.bool, device=x.device)
            & (lane.unsqueeze(1) != target.unsqueeze(-1))
            & near
        )
        earlier = torch.ones(n, n, dtype=torch.bool, device=x.device).tril(diagonal=-1)  # j < i
        for _ in range(2):
            seen = torch.where(
                earlier, final.unsqueeze(1), target.unsqueeze(1)
            )  # target of j seen by i
            abort = changing & active & (rival & (seen == target.unsqueeze(-1))).any(-1)
            final = torch.where(abort, lane, decided)
    traffic.target_lane = final


def move(traffic: Traffic, dt: float) -> None:
    """One frame of motion: ``Vehicle.step`` for the ego and IDM vehicles; the opponent replays."""
    state = traffic.state
    driven = traffic.present & ~traffic.is_replay
    accel, steering = traffic.action.unbind(-1)
    speed = state[..., 3]
    # clip_actions, kept in the stored action as highway-env does.
    steering = torch.where(traffic.crashed, torch.zeros_like(steering), steering)
    accel = torch.where(traffic.crashed, -speed, accel)
    accel = torch.where(speed > MAX_SPEED, torch.minimum(accel, MAX_SPEED - speed), accel)
    accel = torch.where(speed < -MAX_SPEED, torch.maximum(accel, -MAX_SPEED - speed), accel)
    traffic.action = torch.where(
        driven.unsqueeze(-1), torch.stack([accel, steering], -1), traffic.action
    )
    x, y, heading = state[..., 0], state[..., 1], state[..., 2]
    beta = torch.atan(0.5 * torch.tan(steering))
    impact = torch.where(
        traffic.has_impact.unsqueeze(-1), traffic.impact, torch.zeros_like(traffic.impact)
    )
    driven_state = torch.stack(
        [
            x + speed * torch.cos(heading + beta) * dt + impact[..., 0],
            y + speed * torch.sin(heading + beta) * dt + impact[..., 1],
            heading + speed * torch.sin(beta) / (VEHICLE_LENGTH / 2) * dt,
            speed + accel * dt,
        ],
        -1,
    )
    traffic.plan_frame = (traffic.plan_frame + 1).clamp(max=traffic.plan.shape[1] - 1)
    rows = torch.arange(len(traffic.plan_frame), device=state.device)
    replayed = traffic.plan[rows, traffic.plan_frame].unsqueeze(1).expand_as(state)
    new_state = torch.where(traffic.is_replay.unsqueeze(-1), replayed, state)
    traffic.state = torch.where(driven.unsqueeze(-1), driven_state, new_state)
    traffic.crashed = traffic.crashed | (traffic.has_impact & traffic.present)
    traffic.has_impact = torch.zeros_like(traffic.has_impact)
    traffic.impact = torch.zeros_like(traffic.impact)
    traffic.timer = torch.where(traffic.is_idm, traffic.timer + dt, traffic.timer)
    traffic.lane = closest_lane(traffic.state[..., 1], traffic.lanes)


def collide(traffic: Traffic, dt: float) -> None:
    """Pairwise collision checks (``Road.step``'s ``handle_collisions``), in place.

    Pairs run in highway-env's ``(i, j)`` order: both boxes are flagged crashed when they overlap,
    and each pair that will overlap sets (overwrites) both impacts, so the last pair wins. Only the
    pairs that pass highway-env's spherical pre-check reach the box test.
    """
    state = traffic.state
    n = state.shape[1]
    pair = traffic.present.unsqueeze(2) & traffic.present.unsqueeze(1)
    pair = pair & torch.ones(n, n, dtype=torch.bool, device=state.device).triu(diagonal=1)  # i < j
    centre_distance = (state[:, None, :, :2] - state[:, :, None, :2]).norm(dim=-1)
    pair = pair & ~(centre_distance > DIAGONAL + state[..., 3].unsqueeze(-1) * dt)
    b, i, j = pair.nonzero(as_tuple=True)
    if len(b) == 0:
        return
    first, second = state[b, i], state[b, j]
    heading = torch.stack([first[:, 2], second[:, 2]], -1)
    speed = torch.stack([first[:, 3], second[:, 3]], -1)
    velocity = speed.unsqueeze(-1) * torch.stack([torch.cos(heading), torch.sin(heading)], -1) * dt
    intersecting, will, translation = box_collisions(
        first[:, :3], second[:, :3], velocity[:, 0], velocity[:, 1]
    )
    crashed = traffic.crashed.clone()
    crashed[b[intersecting], i[intersecting]] = True
    crashed[b[intersecting], j[intersecting]] = True
    traffic.crashed = crashed
    if will.any():
        b, i, j, half = b[will], i[will], j[will], translation[will] / 2
        slots = torch.cat([b * n + i, b * n + j])
        order = torch.cat([i * n + j, i * n + j])
        last = torch.full((state.shape[0] * n,), -1, dtype=order.dtype, device=state.device)
        last = last.scatter_reduce(0, slots, order, "amax")
        wins = order == last[slots]
        impact = traffic.impact.reshape(-1, 2).clone()
        impact[slots[wins]] = torch.cat([half, -half])[wins]
        traffic.impact = impact.reshape(traffic.impact.shape)
        has_impact = traffic.has_impact.reshape(-1).clone()
        has_impact[slots] = True
        traffic.has_impact = has_impact.reshape(traffic.has_impact.shape)


def simulate_frame(traffic: Traffic, dt: float, lane_changes: bool = True) -> None:
    """One frame of ``AbstractEnv._simulate``: act, integrate, check collisions (in place)."""
    act(traffic, lane_changes)
    move(traffic, dt)
    collide(traffic, dt)
