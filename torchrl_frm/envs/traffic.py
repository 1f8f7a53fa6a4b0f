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

from torchrl_frm.envs.dynamics import EgoDynamics
from torchrl_frm.envs.geometry import VEHICLE_DIAGONAL, VEHICLE_LENGTH, box_collisions
from torchrl_frm.envs.scenarios import LANE_WIDTH, MAX_LANES, SPEED_LIMIT
from torchrl_frm.envs.specs import ACCELERATION_RANGE, STEERING_RANGE

# highway-env 1.12.1 constants (IDMVehicle, ControlledVehicle, Vehicle).
ACC_MAX = 6.0
COMFORT_ACC_MAX = 3.0
COMFORT_ACC_MIN = -5.0
DISTANCE_WANTED = 5.0 + VEHICLE_LENGTH
TIME_WANTED = 1.5
LANE_CHANGE_MIN_ACC_GAIN = 0.2
LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0
LANE_CHANGE_DELAY = 1.0
KP_LATERAL = 1 / 0.6
KP_HEADING = 1 / 0.2
MAX_STEERING_ANGLE = math.pi / 3
MAX_SPEED = 40.0
ON_LANE_MARGIN = LANE_WIDTH / 2 + 1.0  # highway-env's lane.on_lane(..., margin=1)


# torch's CPU kernels for a general ``pow``, ``atan2`` and ``hypot`` round differently in their
# vectorised body and their scalar tail, so their last bit depends on where an element sits in a
# tensor. Everything here uses ops that round the same anywhere (products, squares, ``atan`` of a
# ratio, ``sqrt``), so an env's trajectory does not depend on the batch size or on which rows an
# operation was compacted to.


class RowState:
    """Mixin of the batched simulator's state dataclasses: per-env rows of tensors."""

    def assign(self, rows: torch.Tensor, other: RowState) -> None:
        """Overwrite the envs at ``rows`` with ``other``'s (a partial reset)."""
        for field in fields(self):
            if getattr(self, field.name) is not None:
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
        ego_yaw: ``[B, 2]`` the ego's last yaw rate [rad/s] and the lookup's, for an ego model
            with a transient (`EgoDynamics.lagged_yaw_rate`); zeros at a reset. None where no
            such model drives (highway-env's scenes read into this state).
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
    ego_yaw: torch.Tensor | None = None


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


@dataclass
class Selection:
    """The ``(env, slot)`` pairs a rare per-vehicle computation runs on, and how to write back.

    Compacted (``dense=False``): ``rows, slots`` are ``[P]`` indices of the selected vehicles, one
    ``nonzero`` (a host sync on a GPU) sizes them. Dense: ``rows [B, 1]``, ``slots [1, N]`` index
    every vehicle and ``mask [B, N]`` says which are selected, so no shape depends on the data.
    Code indexed with ``(rows, slots)`` runs unchanged either way, and every op here rounds alike
    wherever an element sits, so both give the same bits.
    """

    rows: torch.Tensor
    slots: torch.Tensor
    mask: torch.Tensor | None = None

    @classmethod
    def of(cls, mask: torch.Tensor, dense: bool) -> Selection:
        """The vehicles where ``mask [B, N]`` is true."""
        if not dense:
            rows, slots = mask.nonzero(as_tuple=True)
            return cls(rows, slots)
        batch, n = mask.shape
        rows = torch.arange(batch, device=mask.device).unsqueeze(-1)
        return cls(rows, torch.arange(n, device=mask.device).unsqueeze(0), mask)

    def empty(self) -> bool:
        """True when nothing is selected (known without a sync only when compacted)."""
        return self.mask is None and len(self.rows) == 0

    def put(self, target: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """``target [B, N, ...]`` with the selected vehicles' entries replaced by ``values``."""
        if self.mask is None:
            return target.index_put((self.rows, self.slots), values)
        mask = self.mask.reshape(*self.mask.shape, *([1] * (target.dim() - 2)))
        return torch.where(mask, values, target)


def idm_acceleration(
    follower: torch.Tensor,
    target_speed: torch.Tensor,
    leader: torch.Tensor,
    has_leader: torch.Tensor,
) -> torch.Tensor:
    """IDM acceleration (``IDMVehicle.acceleration``) of ``follower [..., 4]`` behind ``leader``."""
    x, _, heading, speed = follower.unbind(-1)
    desired = target_speed.clamp(0.0, SPEED_LIMIT)
    squared = (speed.clamp(min=0) / not_zero(desired).abs()) ** 2
    accel = COMFORT_ACC_MAX * (1 - squared * squared)  # highway-env's DELTA = 4, as two squares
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
    """Preceding and following vehicles in each lane (``Road.neighbour_vehicles``), as bit sets.

    A vehicle is in lane ``l`` when its centre is within 3 m of the lane's centre line
    (highway-env's ``on_lane`` with margin 1); the vehicle ahead of ``i`` in a lane is the lane
    member next after ``i`` in x order (``x_j >= x_i``), the one behind the member just before it.

    Attributes:
        members: ``[B, L]`` int64 bit sets: bit ``r`` of lane ``l`` is set when the vehicle at
            sorted position ``r`` is in lane ``l``.
        order: ``[B, N]`` slot at each sorted position (by x, absent slots last).
        rank: ``[B, N]`` sorted position of each slot.
    """

    members: torch.Tensor
    order: torch.Tensor
    rank: torch.Tensor

    def ahead(self, lane: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(front, has_front)`` ``[B, N]`` of every vehicle in ``lane [B, N]`` (a valid lane)."""
        after = self.members.gather(1, lane) & ~_low_bits(self.rank + 1)
        return self.order.gather(1, _lowest_bit(after)), after != 0

    def at(
        self, rows: torch.Tensor, slots: torch.Tensor, lane: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(front, has_front, rear, has_rear)`` of vehicles ``(rows, slots)`` in ``lane``.

        ``rows``, ``slots`` and ``lane`` broadcast together (``[P]`` compacted, or a
        `Selection`'s dense ``[B, 1]``, ``[1, N]``, ``[..., B, N]``); the outputs have
        their broadcast shape. Lanes outside the table have neither.
        """
        lanes = self.members.shape[1]
        inside = (lane >= 0) & (lane < lanes)
        members = torch.where(inside, self.members[rows, lane.clamp(0, lanes - 1)], 0)
        rank = self.rank[rows, slots]
        after = members & ~_low_bits(rank + 1)
        before = members & _low_bits(rank)
        return (
            self.order[rows, _lowest_bit(after)],
            after != 0,
            self.order[rows, _highest_bit(before)],
            before != 0,
        )


def _low_bits(count: torch.Tensor) -> torch.Tensor:
    """The bit set ``{0, ..., count - 1}``."""
    return torch.bitwise_left_shift(torch.ones_like(count), count) - 1


def _highest_bit(bits: torch.Tensor) -> torch.Tensor:
    """Index of the highest set bit (0 where none): ``frexp``'s exponent, exact below 2^53."""
    return (torch.frexp(bits.double()).exponent.long() - 1).clamp(min=0)


def _lowest_bit(bits: torch.Tensor) -> torch.Tensor:
    """Index of the lowest set bit (0 where none)."""
    return _highest_bit(bits & -bits)


def lane_neighbours(traffic: Traffic) -> LaneNeighbours:
    """The `LaneNeighbours` of the current positions (one sort by x)."""
    x, y = traffic.state[..., 0], traffic.state[..., 1]
    batch, n = x.shape
    order = torch.where(traffic.present, x, torch.inf).argsort(-1)
    position = torch.arange(n, device=x.device)
    rank = torch.empty_like(order).scatter_(1, order, position.expand(batch, n))
    lane_y = torch.arange(MAX_LANES, dtype=y.dtype, device=y.device).view(1, -1, 1) * LANE_WIDTH
    member = traffic.present.gather(1, order).unsqueeze(1) & (
        (y.gather(1, order).unsqueeze(1) - lane_y).abs() <= ON_LANE_MARGIN
    )  # [B, L, sorted position]
    members = (member * torch.bitwise_left_shift(torch.ones_like(position), position)).sum(-1)
    return LaneNeighbours(members=members, order=order, rank=rank)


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


def act(traffic: Traffic, lane_changes: bool = True, dense: bool = False) -> None:
    """Decisions of the IDM vehicles for one frame (``IDMVehicle.act``), in place.

    Car following is evaluated for every vehicle; lane-change decisions and the braking towards a
    target lane only for the few vehicles that make or follow one this frame (a
    `Selection`: compacted rows, or every vehicle masked when ``dense``).
    """
    active = traffic.is_idm & traffic.present & ~traffic.crashed
    state, speed_target = traffic.state, traffic.target_speed
    table = lane_neighbours(traffic)
    front, has_front = table.ahead(traffic.lane)
    accel = idm_acceleration(state, speed_target, take(state, front), has_front)
    if lane_changes:
        change_lane_policy(traffic, active, table, accel, dense)
    chosen = Selection.of(active & (traffic.lane != traffic.target_lane), dense)
    if not chosen.empty():
        rows, slots = chosen.rows, chosen.slots
        lane_front, has_lane_front, _, _ = table.at(rows, slots, traffic.target_lane[rows, slots])
        toward = idm_acceleration(
            state[rows, slots], speed_target[rows, slots], state[rows, lane_front], has_lane_front
        )
        accel = chosen.put(accel, torch.minimum(accel[rows, slots], toward))
    steering = steering_control(state, traffic.target_lane)
    traffic.action = torch.where(
        active.unsqueeze(-1),
        torch.stack([accel.clamp(-ACC_MAX, ACC_MAX), steering], -1),
        traffic.action,
    )


def change_lane_policy(
    traffic: Traffic,
    active: torch.Tensor,
    table: LaneNeighbours,
    accel: torch.Tensor,
    dense: bool = False,
) -> None:
    """MOBIL (``IDMVehicle.change_lane_policy``) with politeness 0; ``accel`` = car following.

    highway-env runs the vehicles one after another: an ongoing change is aborted when another IDM
    vehicle just ahead targets the same lane, where vehicles earlier in the list already carry this
    frame's decisions. Decisions depend on positions only, so they are made first; the abort check
    then sees the earlier vehicles' new targets (two passes resolve an abort that cancels a rival).
    ``dense``: see `Selection`.
    """
    state, lane, target = traffic.state, traffic.lane, traffic.target_lane
    changing = lane != target
    decide = active & ~changing & (traffic.timer > LANE_CHANGE_DELAY)
    traffic.timer = torch.where(decide, torch.zeros_like(traffic.timer), traffic.timer)
    decided = target
    chosen = Selection.of(decide, dense)
    if not chosen.empty():
        rows, slots = chosen.rows, chosen.slots
        # Both side lanes at once: [2, ...] (left = lane - 1, right = lane + 1).
        my_lane = lane[rows, slots]
        candidate = torch.stack([my_lane - 1, my_lane + 1])
        new_front, has_new_front, new_rear, has_new_rear = table.at(rows, slots, candidate)
        me = state[rows, slots].expand(2, *my_lane.shape, 4)
        # What the new follower would brake behind us; what we would get behind the new leader.
        imposed, predicted = idm_acceleration(
            torch.stack([state[rows, new_rear], me]),
            torch.stack(
                [
                    traffic.target_speed[rows, new_rear],
                    traffic.target_speed[rows, slots].expand_as(new_rear),
                ]
            ),
            torch.stack([me, state[rows, new_front]]),
            torch.stack([torch.ones_like(has_new_front), has_new_front]),
        )
        passes = (
            (candidate >= 0)
            & (candidate < traffic.lanes[rows])
            & (me[..., 3].abs() >= 1)
            & ~(has_new_rear & (imposed < -LANE_CHANGE_MAX_BRAKING_IMPOSED))
            & ~(predicted - accel[rows, slots] < LANE_CHANGE_MIN_ACC_GAIN)
        )
        # highway-env tries the left lane, then the right one: the right one wins if both pass.
        choice = torch.where(passes[1], candidate[1], torch.where(passes[0], candidate[0], my_lane))
        decided = chosen.put(target, choice)
    final = decided
    chosen = Selection.of(changing & active, dense)
    if not chosen.empty():
        rows, slots = chosen.rows, chosen.slots
        me, my_target = state[rows, slots], target[rows, slots]
        others = state[rows]  # [..., N, 4]: every vehicle of each changing vehicle's env
        gap = others[..., 0] - me[..., None, 0]
        near = (gap > 0) & (gap < desired_gap(me.unsqueeze(-2), others))
        index = torch.arange(state.shape[1], device=state.device)
        rival = (
            traffic.is_idm[rows]
            & traffic.present[rows]
            & (index != slots[..., None])
            & (lane[rows] != my_target[..., None])
            & near
        )
        earlier = index < slots[..., None]
        for _ in range(2):
            seen = torch.where(earlier, final[rows], target[rows])  # targets as i sees them
            abort = (rival & (seen == my_target[..., None])).any(-1)
            final = chosen.put(decided, torch.where(abort, lane[rows, slots], my_target))
    traffic.target_lane = final


def move(traffic: Traffic, dt: float, ego: EgoDynamics | None = None) -> None:
    """One frame of motion: ``Vehicle.step`` for the ego and IDM vehicles; the opponent replays.

    ``ego``: another model of the ego's (slot 0's) response (`torchrl_frm.envs.dynamics`; its
    yaw rate and acceleration from the action, moving along its heading); None: the bicycle.
    """
    state = traffic.state
    accel, steering = traffic.action.unbind(-1)
    x, y, heading, speed = state.unbind(-1)
    # clip_actions, kept in the stored action as highway-env does (the replayed opponent's and
    # absent slots' actions are never read).
    crashed = traffic.crashed
    steering = torch.where(crashed, 0.0, steering)
    accel = torch.where(crashed, -speed, accel)
    accel = torch.minimum(accel, MAX_SPEED - speed).where(speed > MAX_SPEED, accel)
    accel = torch.maximum(accel, -MAX_SPEED - speed).where(speed < -MAX_SPEED, accel)
    traffic.action = torch.stack([accel, steering], -1)
    beta = torch.atan(0.5 * torch.tan(steering))
    course = heading + beta
    # The impact is zero wherever has_impact is False (collide sets both, move clears both).
    driven = torch.stack(
        [
            x + speed * torch.cos(course) * dt + traffic.impact[..., 0],
            y + speed * torch.sin(course) * dt + traffic.impact[..., 1],
            heading + speed * torch.sin(beta) / (VEHICLE_LENGTH / 2) * dt,
            speed + accel * dt,
        ],
        -1,
    )
    if ego is not None:
        driven = _ego_driven(driven, traffic, crashed[:, 0], ego, dt)
    new_state = torch.where((traffic.present & ~traffic.is_replay).unsqueeze(-1), driven, state)
    traffic.plan_frame = (traffic.plan_frame + 1).clamp(max=traffic.plan.shape[1] - 1)
    frame = traffic.plan_frame.reshape(-1, 1, 1).expand(-1, 1, 4)
    replayed = traffic.plan.gather(1, frame)  # [B, 1, 4]
    traffic.state = torch.where(traffic.is_replay.unsqueeze(-1), replayed, new_state)
    traffic.crashed = crashed | (traffic.has_impact & traffic.present)
    traffic.has_impact = torch.zeros_like(traffic.has_impact)
    traffic.impact = torch.zeros_like(traffic.impact)
    traffic.timer = torch.where(traffic.is_idm, traffic.timer + dt, traffic.timer)
    traffic.lane = closest_lane(traffic.state[..., 1], traffic.lanes)


def _ego_driven(
    driven: torch.Tensor,
    traffic: Traffic,
    crashed: torch.Tensor,
    ego: EgoDynamics,
    dt: float,
) -> torch.Tensor:
    """``driven`` with the ego's row moved by ``ego`` unless it crashed (then the bicycle's).

    A model with a transient (``ego.yaw_lag``) reads and advances ``traffic.ego_yaw``.
    """
    x, y, heading, speed = traffic.state[:, 0].unbind(-1)
    command = traffic.action[:, 0]
    pedal = command[:, 0] / ACCELERATION_RANGE
    steer = command[:, 1] / STEERING_RANGE
    if ego.yaw_lag is None:
        rate = ego.yaw_rate(speed, steer)
    elif traffic.ego_yaw is None:
        raise ValueError("an ego model with a transient needs the traffic's ego_yaw state")
    else:
        rate, traffic.ego_yaw = ego.lagged_yaw_rate(speed, steer, traffic.ego_yaw)
    new_speed = (speed + ego.acceleration(pedal) * dt).clamp(0.0, MAX_SPEED)
    moved = torch.stack(
        [
            x + speed * torch.cos(heading) * dt,
            y + speed * torch.sin(heading) * dt,
            heading + rate * dt,
            new_speed,
        ],
        -1,
    )
    row = torch.where(crashed.unsqueeze(-1), driven[:, 0], moved)
    return torch.cat([row.unsqueeze(1), driven[:, 1:]], 1)


@dataclass
class Pairs:
    """Vehicle pairs ``i < j`` of the same env: ``env``, ``first`` (i), ``second`` (j) indices.

    Compacted: ``[P]`` each, the pairs that pass the pre-check, ``passed`` None. Dense: every
    pair of every env, ``env [B, 1]``, ``first`` and ``second`` ``[1, N (N - 1) / 2]`` in
    highway-env's ``(i, j)`` order, and ``passed [B, N (N - 1) / 2]`` the pre-check's verdict.
    """

    env: torch.Tensor
    first: torch.Tensor
    second: torch.Tensor
    passed: torch.Tensor | None = None


def precheck_pairs(traffic: Traffic, dt: float, dense: bool = False) -> Pairs:
    """The pairs ``i < j`` that pass highway-env's spherical pre-check.

    A pair passes when the centres are at most ``VEHICLE_DIAGONAL + speed_i dt`` apart (the
    speed of the pair's earlier vehicle in highway-env's list). Compacted, vehicles are sorted by
    x and compared with the vehicle ``k`` places further, ``k = 1, 2, ...``, until no such pair
    is within the largest reach in x (the x gap only grows with ``k``); dense, every pair is
    tested and none is dropped (`Pairs`).
    """
    state, present = traffic.state, traffic.present
    reach = VEHICLE_DIAGONAL + state[..., 3] * dt
    if dense:
        batch, n = present.shape
        first, second = torch.triu_indices(n, n, 1, device=state.device)
        a, b = state[:, first], state[:, second]
        # |x_j - x_i| and |y_j - y_i| are the compacted path's sorted differences, bit for bit.
        distance = torch.stack([b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]], -1).norm(dim=-1)
        passed = present[:, first] & present[:, second] & (distance <= reach[:, first])
        rows = torch.arange(batch, device=state.device).unsqueeze(-1)
        return Pairs(rows, first.unsqueeze(0), second.unsqueeze(0), passed)
    x, order = torch.where(present, state[..., 0], torch.inf).sort(-1)  # absent last, at inf
    ranked = state.gather(1, order.unsqueeze(-1).expand_as(state))
    ranked_present = present.gather(1, order)
    ranked_reach = reach.gather(1, order)
    farthest = torch.where(ranked_present, ranked_reach, -torch.inf).max()
    found = []
    for k in range(1, state.shape[1]):
        dx = x[:, k:] - x[:, :-k]  # >= 0; inf or NaN next to absent vehicles
        if not (dx <= farthest).any():
            break
        low, high = order[:, :-k], order[:, k:]
        pair_reach = torch.where(low < high, ranked_reach[:, :-k], ranked_reach[:, k:])
        dy = ranked[:, k:, 1] - ranked[:, :-k, 1]
        distance = torch.stack([dx, dy], -1).norm(dim=-1)  # as highway-env: norm vs reach
        near = ranked_present[:, :-k] & ranked_present[:, k:] & (distance <= pair_reach)
        rows, position = near.nonzero(as_tuple=True)
        low, high = low[rows, position], high[rows, position]
        found.append((rows, torch.minimum(low, high), torch.maximum(low, high)))
    if not found:
        empty = order.new_zeros(0)
        return Pairs(empty, empty, empty)
    return Pairs(*(torch.cat(parts) for parts in zip(*found, strict=True)))


def collide(traffic: Traffic, dt: float, dense: bool = False) -> None:
    """Pairwise collision checks (``Road.step``'s ``handle_collisions``), in place.

    Pairs run in highway-env's ``(i, j)`` order: both boxes are flagged crashed when they overlap,
    and each pair that will overlap sets (overwrites) both impacts, so the last pair wins. Only the
    pairs that pass highway-env's spherical pre-check count (`precheck_pairs`; ``dense``
    box-tests every pair and masks the rest, with no data-dependent shape).
    """
    state = traffic.state
    batch, n = traffic.present.shape
    pairs = precheck_pairs(traffic, dt, dense)
    if pairs.passed is None and len(pairs.env) == 0:
        return
    env, i, j = pairs.env, pairs.first, pairs.second
    first, second = state[env, i], state[env, j]
    heading = torch.stack([first[..., 2], second[..., 2]], -1)
    speed = torch.stack([first[..., 3], second[..., 3]], -1)
    velocity = speed.unsqueeze(-1) * torch.stack([torch.cos(heading), torch.sin(heading)], -1) * dt
    intersecting, will, translation = box_collisions(
        first[..., :3], second[..., :3], velocity[..., 0, :], velocity[..., 1, :]
    )
    if pairs.passed is not None:
        intersecting, will = intersecting & pairs.passed, will & pairs.passed
    # Per slot (env * n + slot) of both vehicles of every pair, flattened.
    slots = torch.cat(
        [(env * n + i).expand_as(will).reshape(-1), (env * n + j).expand_as(will).reshape(-1)]
    )
    hits = torch.cat([intersecting.reshape(-1), intersecting.reshape(-1)]).long()
    hit = torch.zeros(batch * n, dtype=torch.long, device=state.device).index_add_(0, slots, hits)
    traffic.crashed = traffic.crashed | (hit > 0).reshape(batch, n)
    order = torch.where(will, i * n + j, -1).reshape(-1)
    order = torch.cat([order, order])
    last = torch.full((batch * n,), -1, dtype=order.dtype, device=state.device)
    last = last.scatter_reduce(0, slots, order, "amax")
    wins = (order >= 0) & (order == last[slots])
    half = (translation / 2).reshape(-1, 2)
    pushed = torch.where(wins.unsqueeze(-1), torch.cat([half, -half]), 0.0)
    impact = torch.zeros(batch * n, 2, dtype=state.dtype, device=state.device)
    impact = impact.index_add_(0, slots, pushed).reshape(batch, n, 2)
    struck = (last >= 0).reshape(batch, n)
    traffic.impact = torch.where(struck.unsqueeze(-1), impact, traffic.impact)
    traffic.has_impact = traffic.has_impact | struck


def simulate_frame(
    traffic: Traffic,
    dt: float,
    lane_changes: bool = True,
    dense: bool = False,
    ego: EgoDynamics | None = None,
) -> None:
    """One frame of ``AbstractEnv._simulate``: act, integrate, check collisions (in place).

    ``dense``: no op whose output shape depends on the data (no host sync on a GPU); the same
    bits as the compacted default (`Selection`, `Pairs`). ``ego``: `move`'s.
    """
    act(traffic, lane_changes, dense)
    move(traffic, dt, ego)
    collide(traffic, dt, dense)
