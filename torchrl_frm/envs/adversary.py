"""CAT's factorized safety-critical resampling, in batched torch, independent of any simulator.

At every adversarial reset, for each scenario in a batch:

1. the opponent (``Scenario.opponent``) gets ``J`` candidate trajectories from a motion prior:
   the manoeuvre library below (lane keep / change left / change right at several start times,
   times six speed profiles including hard braking), each with prior weight ``P1`` (a softmax of
   minus its comfort cost; candidates that would leave the road get weight 0);
2. the ego side is the per-scenario memory of the ego's last 5 executed trajectories (``P2 = 1``
   each, as in CAT), seeded with a reference rollout (lane keeping at the initial speed);
3. both are sampled every 0.5 s (sample ``k`` at ``t = 0.5 (k + 1)`` s) and compared as oriented
   boxes; at the first overlap, sample ``k``, the collision term is ``P3 = 0.99 ** (k + 1)``;
4. candidate score = ``sum over stored ego trajectories of P1 * P2 * P3``; the argmax is chosen; if
   no candidate overlaps any stored trajectory, the one passing closest (centre distance) is;
5. the simulator replays the chosen plan (``OpponentPlan.states``, one row per 0.1 s frame)
   non-reactively for the whole episode.

Both backends call [`CATAdversary.generate`][torchrl_frm.envs.adversary.CATAdversary.generate]
unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchrl_frm.envs.geometry import VEHICLE_DIAGONAL, boxes_overlap
from torchrl_frm.envs.scenarios import LANE_WIDTH, ScenarioBatch

SAMPLE_PERIOD = 0.5
"""Seconds between the samples that the adversary compares."""
SIM_DT = 0.1
"""Simulation frame [s] (10 Hz, both backends); plans have one row per frame."""
FRAMES_PER_SAMPLE = round(SAMPLE_PERIOD / SIM_DT)
COLLISION_DISCOUNT = 0.99
"""CAT's per-sample discount: an overlap first seen at sample k scores 0.99 ** (k + 1)."""
MEMORY_SIZE = 5
"""Ego trajectories kept per scenario."""
MAX_SAMPLES = 44
"""Samples stored per ego trajectory (22 s, beyond the bank's longest time budget)."""
PLAN_HORIZON = MAX_SAMPLES * SAMPLE_PERIOD + 1.0
"""Seconds every candidate is rolled out for (one horizon for all, so the prior, a mean over it,
does not depend on which scenarios share a batch)."""
LANE_CHANGE_DURATION = 3.0
"""Seconds for a full lane change in the manoeuvre library."""
MAX_SPEED = 40.0


@dataclass(frozen=True)
class Maneuver:
    """One opponent manoeuvre: a lateral lane shift and one acceleration phase.

    Attributes:
        lane_shift: -1 (towards lane 0, highway-env's "left"), 0 (keep) or +1.
        shift_start: when the lane change starts [s].
        accel: acceleration of the speed profile's one phase [m/s^2] (0: constant speed).
        accel_start, accel_duration: when that phase starts and how long it lasts [s].
    """

    lane_shift: int
    shift_start: float
    accel: float
    accel_start: float
    accel_duration: float


SPEED_PROFILES = (
    (0.0, 0.0, 0.0),  # constant speed
    (1.5, 0.0, 4.0),  # speed up
    (-2.0, 0.0, 3.0),  # slow down
    (-6.0, 1.0, 2.0),  # hard braking, early
    (-6.0, 3.0, 2.0),  # hard braking, mid
    (-6.0, 5.0, 2.0),  # hard braking, late
)
"""(accel [m/s^2], start [s], duration [s]) of the library's speed profiles."""
SHIFT_STARTS = (0.0, 1.0, 2.0, 3.0, 4.0)
"""Lane-change (cut-in) start times [s]; with the speed profiles they set the cut-in gap."""


def maneuver_library() -> list[Maneuver]:
    """The 66 candidate manoeuvres: (keep + 2 directions x 5 start times) x 6 speed profiles.

    Even with one lane direction blocked (an edge lane), 36 remain feasible.
    """
    laterals = [(0, 0.0)] + [(shift, start) for shift in (-1, 1) for start in SHIFT_STARTS]
    return [
        Maneuver(shift, start, *profile) for shift, start in laterals for profile in SPEED_PROFILES
    ]


@dataclass
class Candidates:
    """Candidate opponent trajectories of a batch of scenarios.

    Attributes:
        states: ``[B, J, T + 1, 4]`` ``(x, y, heading, speed)`` at ``t = i * SIM_DT``.
        prior: ``[B, J]`` prior weights ``P1`` (sum to 1 over feasible candidates).
        feasible: ``[B, J]`` bool, candidates that stay on the road.
    """

    states: torch.Tensor
    prior: torch.Tensor
    feasible: torch.Tensor

    def samples(self) -> torch.Tensor:
        """``[B, J, K, 3]`` poses at the adversary's sample times ``0.5 (k + 1)`` s."""
        return self.states[:, :, FRAMES_PER_SAMPLE::FRAMES_PER_SAMPLE, :3]

    def sampled(self) -> CandidateSamples:
        """What the scoring reads (`CandidateSamples`), without the per-frame states."""
        return CandidateSamples(self.samples(), self.prior, self.feasible)


@dataclass
class CandidateSamples:
    """The candidates as the scoring sees them.

    They depend on the scenario only, so a simulator may keep them per scenario and pass them to
    [`CATAdversary.generate`][torchrl_frm.envs.adversary.CATAdversary.generate].

    Attributes:
        poses: ``[B, J, K, 3]`` poses at the sample times ``0.5 (k + 1)`` s.
        prior: ``[B, J]`` ``P1``.
        feasible: ``[B, J]`` bool.
    """

    poses: torch.Tensor
    prior: torch.Tensor
    feasible: torch.Tensor


def _smoothstep(u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Quintic 0->1 ramp on [0, 1] (flat at both ends) and its first two derivatives.

    Outside [0, 1] ``u`` is clamped: both derivatives vanish at 0 and 1, so they are 0 there.
    """
    u = u.clamp(0, 1)
    s = u**3 * (10 - 15 * u + 6 * u**2)
    ds = 30 * u**2 * (1 - u) ** 2
    dds = 60 * u * (1 - u) * (1 - 2 * u)
    return s, ds, dds


def maneuver_parameters(
    library: list[Maneuver],
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """``[J, 5]`` (lane shift, shift start, accel, accel start, accel duration) per manoeuvre."""
    return torch.tensor(
        [[m.lane_shift, m.shift_start, m.accel, m.accel_start, m.accel_duration] for m in library],
        dtype=dtype,
        device=device,
    )


def rollout_maneuvers(
    start: torch.Tensor, params: torch.Tensor, horizon: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Roll out manoeuvres from each opponent's start, every 0.1 s frame.

    Args:
        start: ``[B, 4]`` opponent start ``(x, y, heading, speed)``; heading is taken as 0 (along
            the road), as the bank spawns every vehicle.
        params: ``[J, 5]`` (the same manoeuvres for every row) or ``[B, J, 5]``, see
            [`maneuver_parameters`][torchrl_frm.envs.adversary.maneuver_parameters].
        horizon: seconds to roll out.

    Returns:
        ``(states [B, J, T + 1, 4], lateral_accel, speed [B, J, T + 1])``; ``lateral_accel`` is
        ``[J, T + 1]`` for ``[J, 5]`` params and ``[B, J, T + 1]`` for ``[B, J, 5]``.
    """
    dtype, device = start.dtype, start.device
    steps = math.ceil(horizon / SIM_DT - 1e-9)
    t = torch.arange(steps + 1, dtype=dtype, device=device) * SIM_DT  # [T + 1]
    shift, shift_start, accel, accel_start, accel_duration = (
        p.unsqueeze(-1) for p in params.to(dtype).unbind(-1)
    )  # [(B,) J, 1]
    # Longitudinal: one constant-acceleration phase, integrated exactly (trapezoid of a ramp).
    active = (t >= accel_start) & (t < accel_start + accel_duration)
    a = torch.where(active, accel, torch.zeros_like(active, dtype=dtype))  # [(B,) J, T + 1]
    dv = torch.cat([torch.zeros_like(a[..., :1]), a[..., :-1] * SIM_DT], -1).cumsum(-1)
    speed = (start[:, 3, None, None] + dv).clamp(0.0, MAX_SPEED)  # [B, J, T + 1]
    step_dx = (speed[..., 1:] + speed[..., :-1]) * (SIM_DT / 2)
    x = start[:, 0, None, None] + torch.cat(
        [torch.zeros_like(step_dx[..., :1]), step_dx.cumsum(-1)], -1
    )
    # Lateral: a quintic lane change of one lane width.
    u = (t - shift_start) / LANE_CHANGE_DURATION
    s, ds, dds = _smoothstep(u)
    y = start[:, 1, None, None] + (shift * LANE_WIDTH * s)
    y_rate = shift * LANE_WIDTH * ds / LANE_CHANGE_DURATION
    # atan(y / x) for x > 0: atan2's rounding depends on the tensor layout, atan's does not.
    heading = torch.atan(y_rate.expand_as(speed) / speed.clamp(min=0.1))
    states = torch.stack([x, y.expand_as(x), heading, speed], -1)
    lateral_accel = shift * LANE_WIDTH * dds / LANE_CHANGE_DURATION**2
    return states, lateral_accel, speed


def opponent_candidates(
    start: torch.Tensor,
    lanes: torch.Tensor,
    horizon: float,
    library: list[Maneuver],
    temperature: float = 2.0,
) -> Candidates:
    """Roll out every manoeuvre of ``library`` from each opponent's start.

    Args:
        start: ``[B, 4]`` opponent start ``(x, y, heading, speed)``, see
            [`rollout_maneuvers`][torchrl_frm.envs.adversary.rollout_maneuvers].
        lanes: ``[B]`` lane counts (to mark lane changes off the road infeasible).
        horizon: seconds to roll out.
        library: the manoeuvres.
        temperature: prior softness: ``P1 = softmax(-cost / temperature)``, cost = mean squared
            longitudinal plus lateral acceleration [m^2/s^4] over the horizon.
    """
    dtype = start.dtype
    params = maneuver_parameters(library, dtype, start.device)
    states, lateral_accel, speed = rollout_maneuvers(start, params, horizon)
    # Prior: comfort cost; feasibility: the target lane exists.
    longitudinal_accel = torch.diff(speed, dim=-1) / SIM_DT
    cost = longitudinal_accel.pow(2).mean(-1) + lateral_accel.pow(2).mean(-1)  # [B, J]
    lane = torch.round(start[:, 1] / LANE_WIDTH)
    target_lane = lane[:, None] + params[:, 0]
    feasible = (target_lane >= 0) & (target_lane < lanes[:, None].to(dtype))
    logits = torch.where(feasible, -cost / temperature, torch.full_like(cost, -torch.inf))
    return Candidates(states=states, prior=torch.softmax(logits, -1), feasible=feasible)


@dataclass
class CandidateScores:
    """What the scoring rule saw, per candidate.

    Attributes:
        score: ``[B, J]`` sum of ``P1 * P2 * P3`` over the stored trajectories (-inf: infeasible).
        first_overlap: ``[B, J, M]`` first overlapping sample index ``k``, -1 where none.
        closest: ``[B, J]`` closest centre distance to any stored ego pose [m] (inf if infeasible).
    """

    score: torch.Tensor
    first_overlap: torch.Tensor
    closest: torch.Tensor


def score_candidates(
    opponent: torch.Tensor,
    prior: torch.Tensor,
    feasible: torch.Tensor,
    ego: torch.Tensor,
    ego_valid: torch.Tensor,
    dense: bool = False,
) -> CandidateScores:
    """CAT's score of each candidate against the stored ego trajectories.

    Args:
        opponent: ``[B, J, K, 3]`` candidate poses at the sample times.
        prior: ``[B, J]`` ``P1``.
        feasible: ``[B, J]`` bool.
        ego: ``[B, M, K, 3]`` stored ego poses at the same sample times.
        ego_valid: ``[B, M, K]`` bool; a trajectory with no valid sample has ``P2 = 0``.
        dense: box-test every pose pair and mask the far ones (no data-dependent shape: no host
            sync on a GPU) instead of compacting the near ones; the same result.
    """
    samples = min(opponent.shape[2], ego.shape[2])
    opponent, ego, ego_valid = (
        opponent[:, :, :samples],
        ego[:, :, :samples],
        ego_valid[:, :, :samples],
    )
    distance = (opponent[..., :2].unsqueeze(2) - ego[..., :2].unsqueeze(1)).norm(dim=-1)
    distance = torch.where(ego_valid.unsqueeze(1), distance, torch.full_like(distance, torch.inf))
    # Boxes further apart than their diagonal cannot overlap: only the near pairs (a few percent)
    # go through the box test. The margin only admits more pairs, so the result is exact.
    near = distance <= VEHICLE_DIAGONAL + 1e-3
    if dense:
        overlap = near & boxes_overlap(opponent.unsqueeze(2), ego.unsqueeze(1))  # [B, J, M, K]
    else:
        overlap = torch.zeros_like(near)
        b, j, m, k = near = near.nonzero(as_tuple=True)
        overlap[near] = boxes_overlap(opponent[b, j, k], ego[b, m, k])
    hit = overlap.any(-1)
    first = torch.where(hit, overlap.int().argmax(-1), torch.full_like(hit, -1, dtype=torch.int64))
    # 0.99 ** (k + 1) from a fixed table: a tensor power's rounding depends on the layout.
    discount = COLLISION_DISCOUNT ** torch.arange(
        1, samples + 1, dtype=opponent.dtype, device=opponent.device
    )
    p3 = torch.where(hit, discount[first.clamp(min=0)], torch.zeros_like(prior[..., None]))
    p2 = ego_valid.any(-1).to(opponent.dtype)  # [B, M]
    score = (prior.unsqueeze(-1) * p2.unsqueeze(1) * p3).sum(-1)
    closest = distance.flatten(2).amin(-1)  # [B, J]
    return CandidateScores(
        score=torch.where(feasible, score, torch.full_like(score, -torch.inf)),
        first_overlap=first,
        closest=torch.where(feasible, closest, torch.full_like(closest, torch.inf)),
    )


def select_candidate(scores: CandidateScores) -> tuple[torch.Tensor, torch.Tensor]:
    """Argmax of the score, or the closest approach where no candidate overlaps.

    Returns:
        ``(index [B], collides [B] bool)``.
    """
    best = scores.score.argmax(-1)
    collides = scores.score.gather(-1, best[:, None]).squeeze(-1) > 0
    return torch.where(collides, best, scores.closest.argmin(-1)), collides


@dataclass
class OpponentPlan:
    """The chosen opponent trajectory of each scenario.

    Attributes:
        states: ``[B, T + 1, 4]`` ``(x, y, heading, speed)`` per 0.1 s frame, from the start.
        choice: ``[B]`` index of the chosen manoeuvre in the library.
        score: ``[B]`` its score (0 when chosen by the closest-approach fallback).
        collides: ``[B]`` bool, whether it overlaps a stored ego trajectory.
    """

    states: torch.Tensor
    choice: torch.Tensor
    score: torch.Tensor
    collides: torch.Tensor


def reference_trajectory(
    batch: ScenarioBatch, num_samples: int = MAX_SAMPLES
) -> tuple[torch.Tensor, torch.Tensor]:
    """The memory's seed: the ego keeping its lane at its initial speed (CAT: the logged route).

    Returns:
        ``(poses [B, num_samples, 3], valid [B, num_samples])``, valid up to the time budget.
    """
    t = (
        torch.arange(1, num_samples + 1, dtype=batch.ego.dtype, device=batch.ego.device)
        * SAMPLE_PERIOD
    )
    x = batch.ego[:, :1] + batch.ego[:, 3:4] * t
    poses = torch.stack([x, batch.ego[:, 1:2].expand_as(x), torch.zeros_like(x)], -1)
    return poses, t <= batch.time_budget[:, None] + 1e-6


class EgoMemory:
    """Per-scenario ring buffer of the ego's last ``capacity`` executed trajectories.

    Trajectories are poses at the sample times ``0.5 (k + 1)`` s, ``[K, 3]`` with a ``[K]`` valid
    mask (samples after the episode ended are invalid). ``poses [S, capacity, K, 3]`` and
    ``valid [S, capacity, K]`` are views of storage with one scratch scenario more, where
    `push` sends the rows it does not store, so that no shape depends on the data.
    """

    def __init__(
        self,
        num_scenarios: int,
        capacity: int = MEMORY_SIZE,
        num_samples: int = MAX_SAMPLES,
        device: torch.device | str | None = None,
    ) -> None:
        if capacity < 1 or num_samples < 1 or num_scenarios < 1:
            raise ValueError("num_scenarios, capacity and num_samples must all be >= 1")
        self.capacity, self.num_samples = capacity, num_samples
        self._poses = torch.zeros(num_scenarios + 1, capacity, num_samples, 3, device=device)
        self._valid = torch.zeros(
            num_scenarios + 1, capacity, num_samples, dtype=torch.bool, device=device
        )
        self.next_slot = torch.zeros(num_scenarios, dtype=torch.int64, device=device)

    @property
    def poses(self) -> torch.Tensor:
        """``[S, capacity, K, 3]`` stored poses."""
        return self._poses[:-1]

    @property
    def valid(self) -> torch.Tensor:
        """``[S, capacity, K]`` bool, which stored samples are valid."""
        return self._valid[:-1]

    def push(
        self,
        scenario_ids: torch.Tensor,
        poses: torch.Tensor,
        valid: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> None:
        """Store one trajectory per id (``poses [B, K, 3]``, ``valid [B, K]``), evicting the oldest.

        Only the rows where ``mask [B]`` is true are stored (default: all). An id repeated in one
        call stores each of its trajectories, in order (the last ``capacity`` of them stay).
        """
        device = self.next_slot.device
        ids = scenario_ids.to(device).long()
        keep = torch.ones_like(ids, dtype=torch.bool) if mask is None else mask.to(device)
        same = (ids[:, None] == ids[None, :]) & keep[:, None] & keep[None, :]  # [B, B]
        rank = same.tril(diagonal=-1).sum(-1)  # earlier kept rows with the same id
        stored = keep & (rank >= same.sum(-1) - self.capacity)
        slot = (self.next_slot[ids] + rank) % self.capacity
        row = torch.where(stored, ids, len(self.next_slot))  # the rest go to the scratch row
        k = min(poses.shape[1], self.num_samples)
        self._poses[row, slot] = 0.0
        self._valid[row, slot] = False
        self._poses[row, slot, :k] = poses[:, :k].to(self._poses)
        self._valid[row, slot, :k] = valid[:, :k].to(device)
        counts = torch.zeros_like(self.next_slot).index_add_(0, ids, keep.long())
        self.next_slot.add_(counts).remainder_(self.capacity)

    def get(self, scenario_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(poses [B, capacity, K, 3], valid [B, capacity, K])``; empty slots are all invalid."""
        ids = scenario_ids.to(self.next_slot.device).long()
        return self.poses[ids], self.valid[ids]

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The stored trajectories (for checkpoints)."""
        return {"poses": self.poses, "valid": self.valid, "next_slot": self.next_slot}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore `state_dict`'s output (shapes must match)."""
        for name in ("poses", "valid", "next_slot"):
            if state[name].shape != getattr(self, name).shape:
                raise ValueError(
                    f"memory {name} has shape {tuple(state[name].shape)}, expected "
                    f"{tuple(getattr(self, name).shape)}"
                )
            getattr(self, name).copy_(state[name])

    def clear(self) -> None:
        """Forget every trajectory."""
        self.valid.zero_()
        self.next_slot.zero_()


class CATAdversary:
    """Generates the opponent's plan for a batch of scenarios (see the module docstring).

    Args:
        library: the manoeuvres (default
            [`maneuver_library`][torchrl_frm.envs.adversary.maneuver_library], 66 of them).
        temperature: prior softness, see
            [`opponent_candidates`][torchrl_frm.envs.adversary.opponent_candidates].
    """

    def __init__(self, library: list[Maneuver] | None = None, temperature: float = 2.0) -> None:
        self.library = maneuver_library() if library is None else list(library)
        if len(self.library) < 1:
            raise ValueError("the manoeuvre library is empty")
        if temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        self.temperature = temperature

    def candidates(self, batch: ScenarioBatch, horizon: float | None = None) -> Candidates:
        """All candidate opponent trajectories of ``batch`` over ``horizon`` s (default 23 s)."""
        if horizon is None:
            horizon = PLAN_HORIZON
        rows = torch.arange(len(batch.ids), device=batch.vehicles.device)
        start = batch.vehicles[rows, batch.opponent]
        return opponent_candidates(start, batch.lanes, horizon, self.library, self.temperature)

    def generate(
        self,
        batch: ScenarioBatch,
        ego_poses: torch.Tensor,
        ego_valid: torch.Tensor,
        candidates: CandidateSamples | None = None,
        dense: bool = False,
    ) -> OpponentPlan:
        """Choose each scenario's opponent plan against its stored ego trajectories.

        Args:
            batch: the scenarios.
            ego_poses: ``[B, M, K, 3]`` stored ego trajectories (e.g.
                [`EgoMemory.get`][torchrl_frm.envs.adversary.EgoMemory.get]).
            ego_valid: ``[B, M, K]``.
            candidates: ``batch``'s candidates as ``self.candidates(batch).sampled()`` gives them
                (kept from an earlier call); computed here when ``None``.
            dense: score without data-dependent shapes
                ([`score_candidates`][torchrl_frm.envs.adversary.score_candidates]).
        """
        if candidates is None:
            candidates = self.candidates(batch).sampled()
        scores = score_candidates(
            candidates.poses,
            candidates.prior,
            candidates.feasible,
            ego_poses.to(candidates.poses),
            ego_valid.to(candidates.poses.device),
            dense,
        )
        choice, collides = select_candidate(scores)
        rows = torch.arange(len(choice), device=choice.device)
        start = batch.vehicles[rows, batch.opponent]
        params = maneuver_parameters(self.library, start.dtype, start.device)[choice]
        return OpponentPlan(
            states=rollout_maneuvers(start, params.unsqueeze(1), PLAN_HORIZON)[0][:, 0],
            choice=choice,
            score=scores.score[rows, choice].clamp(min=0.0),
            collides=collides,
        )


def adversarial_probability(
    step: int, total_steps: int, slope: float = 1.8, cap: float = 0.9
) -> float:
    """CAT's schedule: the chance that an episode is adversarial, ``min(slope t / T, cap)``."""
    if total_steps <= 0:
        raise ValueError(f"total_steps must be > 0, got {total_steps}")
    if step < 0 or slope < 0 or not 0 <= cap <= 1:
        raise ValueError(f"need step >= 0, slope >= 0, 0 <= cap <= 1; got {step}, {slope}, {cap}")
    return min(slope * step / total_steps, cap)
