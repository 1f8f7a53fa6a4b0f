"""The scenario bank: 500 deterministic highway scenes, ids 0-399 for training, 400-499 for testing.

A scenario fixes the road (lane count), the ego's start (lane, speed) and route (a distance to
cover along the road within a time budget), the background traffic (lane, position, speed and IDM
target speed of every vehicle) and the adversary's opponent. Scenario ``i`` is drawn from
``numpy.random.default_rng([bank_seed, i])``, so the same id always gives the same traffic, on any
machine and in any order of access.

Coordinates: x along the road [m], lane ``l`` centred at ``y = LANE_WIDTH * l``; the ego starts at
``x = EGO_START_X``. Both backends (highway-env and the batched simulator) build their scene from
``ScenarioBank.batch``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from functools import lru_cache

import numpy as np
import torch

LANE_WIDTH = 4.0
"""Lane width [m] (highway-env's ``StraightLane.DEFAULT_WIDTH``)."""
EGO_START_X = 100.0
"""Ego's initial x [m]; the road starts at 0 so traffic can spawn behind the ego."""
ROAD_LENGTH = 3000.0
"""Road length [m]: far beyond any route, so no vehicle reaches the end within an episode."""
SPEED_LIMIT = 30.0
"""Lane speed limit [m/s]; highway-env's IDM clips target speeds to it."""
MAX_LANES = 4
MAX_BACKGROUND = 16
"""Most background vehicles in a scenario (the batched simulator pads to this many)."""
NUM_SCENARIOS = 500
TRAIN_IDS = range(0, 400)
TEST_IDS = range(400, 500)
EGO_CLEARANCE = (25.0, 15.0)
"""Free distance [m] along the road around the ego's start: in its own lane, in the other lanes.
The second was 0 before: a vehicle could start beside the ego, and the adversary, which prefers
early collisions (CAT's 0.99^k), then cut into it within 1.5 s, too soon to react (7.7% of the
IDM keeper's adversarial test crashes, crash attribution in ``docs/driving.md``)."""
OPPONENT_LOOKAHEAD = 8.0
"""Horizon [s] of the opponent-selection rule (CAT's futures are 8 s long)."""


@dataclass(frozen=True)
class Scenario:
    """One highway scene.

    Attributes:
        scenario_id: its id in the bank.
        lanes: number of lanes (2-4).
        ego_lane, ego_speed: the ego's start lane and speed [m/s] (it starts at ``EGO_START_X``).
        route_length: distance [m] to cover along the road to arrive.
        time_budget: seconds allowed; the episode is truncated when it runs out.
        vehicles: ``[V, 4]`` background ``(x [m], lane, speed [m/s], target speed [m/s])``.
        opponent: row of ``vehicles`` that the adversary controls in adversarial episodes.
    """

    scenario_id: int
    lanes: int
    ego_lane: int
    ego_speed: float
    route_length: float
    time_budget: float
    vehicles: np.ndarray
    opponent: int


def choose_opponent(
    ego_lane: int, ego_speed: float, vehicles: np.ndarray, horizon: float = OPPONENT_LOOKAHEAD
) -> int:
    """The background vehicle most likely to interact with the ego's route.

    Rule: predict the ego (lane keeping at its initial speed) and every vehicle (constant speed in
    its lane) over ``horizon`` seconds, sampled every 0.5 s; among vehicles at most one lane from
    the ego, take the one whose predicted centre comes closest to the ego's; if none is that near,
    take the closest of all.
    """
    times = np.arange(0.5, horizon + 1e-9, 0.5)
    ego_x = EGO_START_X + ego_speed * times
    veh_x = vehicles[:, :1] + vehicles[:, 2:3] * times
    dy = (vehicles[:, 1] - ego_lane) * LANE_WIDTH
    closest = np.sqrt((veh_x - ego_x) ** 2 + dy[:, None] ** 2).min(axis=1)
    near = np.abs(vehicles[:, 1] - ego_lane) <= 1
    candidates = np.where(near, closest, np.inf) if near.any() else closest
    return int(np.argmin(candidates))


def _draw_scenario(bank_seed: int, scenario_id: int) -> Scenario:
    rng = np.random.default_rng([bank_seed, scenario_id])
    lanes = int(rng.choice([2, 3, 4], p=[0.3, 0.4, 0.3]))
    ego_lane = int(rng.integers(lanes))
    ego_speed = float(rng.uniform(20.0, 26.0))
    route_length = float(rng.uniform(200.0, 320.0))
    # Budget for an average of 15 m/s, in whole 0.5 s decision steps.
    time_budget = float(np.ceil(route_length / 15.0 / 0.5) * 0.5)
    mean_gap = rng.uniform(30.0, 70.0)  # traffic density: mean spacing along a lane [m]
    rows = []
    for lane in range(lanes):
        x = EGO_START_X - 60.0 + rng.uniform(0.0, mean_gap)
        while x < EGO_START_X + 200.0:
            clear_of_ego = abs(x - EGO_START_X) > EGO_CLEARANCE[int(lane != ego_lane)]
            if clear_of_ego:
                speed = rng.uniform(17.0, 27.0)
                target = min(speed + rng.uniform(-1.0, 3.0), SPEED_LIMIT)
                rows.append((x, lane, speed, target))
            x += max(15.0, rng.normal(mean_gap, 0.3 * mean_gap))
    vehicles = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
    if len(vehicles) > MAX_BACKGROUND:  # keep the vehicles nearest the ego's start
        keep = np.argsort(np.abs(vehicles[:, 0] - EGO_START_X), kind="stable")[:MAX_BACKGROUND]
        vehicles = vehicles[np.sort(keep)]
    return Scenario(
        scenario_id=scenario_id,
        lanes=lanes,
        ego_lane=ego_lane,
        ego_speed=ego_speed,
        route_length=route_length,
        time_budget=time_budget,
        vehicles=vehicles,
        opponent=choose_opponent(ego_lane, ego_speed, vehicles),
    )


@dataclass
class ScenarioBatch:
    """Scenarios as padded tensors, ``B`` scenarios by ``MAX_BACKGROUND`` vehicles.

    Attributes:
        ids: ``[B]`` int64 scenario ids.
        lanes: ``[B]`` int64 lane counts.
        ego: ``[B, 4]`` ego start ``(x, y, heading, speed)``.
        route_length, time_budget: ``[B]`` metres and seconds.
        vehicles: ``[B, MAX_BACKGROUND, 4]`` background ``(x, y, heading, speed)``; padding rows 0.
        target_speed: ``[B, MAX_BACKGROUND]`` IDM target speeds [m/s].
        present: ``[B, MAX_BACKGROUND]`` bool, which rows are real vehicles.
        opponent: ``[B]`` int64 row of the opponent in ``vehicles``.
    """

    ids: torch.Tensor
    lanes: torch.Tensor
    ego: torch.Tensor
    route_length: torch.Tensor
    time_budget: torch.Tensor
    vehicles: torch.Tensor
    target_speed: torch.Tensor
    present: torch.Tensor
    opponent: torch.Tensor

    def index(self, rows: torch.Tensor) -> ScenarioBatch:
        """The scenarios at ``rows`` (any index a tensor accepts)."""
        return ScenarioBatch(**{f.name: getattr(self, f.name)[rows] for f in fields(self)})


class ScenarioBank:
    """The 500 scenarios, drawn once from ``bank_seed``.

    Example:
        >>> bank = ScenarioBank()
        >>> bank[412].lanes in (2, 3, 4)
        True
        >>> batch = bank.batch([0, 1, 2])  # padded tensors for the batched backends
    """

    def __init__(self, bank_seed: int = 0, size: int = NUM_SCENARIOS) -> None:
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size}")
        self.bank_seed = int(bank_seed)
        self.size = int(size)
        self._scenarios = [_draw_scenario(self.bank_seed, i) for i in range(self.size)]

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, scenario_id: int) -> Scenario:
        return self._scenarios[self.check_ids([scenario_id])[0]]

    def check_ids(self, scenario_ids: Sequence[int] | torch.Tensor) -> list[int]:
        """Validate scenario ids; raises ``ValueError`` naming the first unknown one."""
        ids = [
            int(i)
            for i in (scenario_ids.tolist() if torch.is_tensor(scenario_ids) else scenario_ids)
        ]
        for i in ids:
            if not 0 <= i < self.size:
                raise ValueError(f"unknown scenario id {i}: the bank has ids 0..{self.size - 1}")
        return ids

    def batch(
        self,
        scenario_ids: Sequence[int] | torch.Tensor,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> ScenarioBatch:
        """The given scenarios as padded tensors on ``device``."""
        scenarios = [self._scenarios[i] for i in self.check_ids(scenario_ids)]
        count = len(scenarios)
        vehicles = np.zeros((count, MAX_BACKGROUND, 4))
        target = np.zeros((count, MAX_BACKGROUND))
        present = np.zeros((count, MAX_BACKGROUND), dtype=bool)
        for row, scenario in enumerate(scenarios):
            n = len(scenario.vehicles)
            vehicles[row, :n, 0] = scenario.vehicles[:, 0]
            vehicles[row, :n, 1] = scenario.vehicles[:, 1] * LANE_WIDTH
            vehicles[row, :n, 3] = scenario.vehicles[:, 2]
            target[row, :n] = scenario.vehicles[:, 3]
            present[row, :n] = True
        ego = [(EGO_START_X, s.ego_lane * LANE_WIDTH, 0.0, s.ego_speed) for s in scenarios]

        def as_tensor(values, tensor_dtype=dtype):
            return torch.as_tensor(np.asarray(values), dtype=tensor_dtype, device=device)

        return ScenarioBatch(
            ids=as_tensor([s.scenario_id for s in scenarios], torch.int64),
            lanes=as_tensor([s.lanes for s in scenarios], torch.int64),
            ego=as_tensor(ego),
            route_length=as_tensor([s.route_length for s in scenarios]),
            time_budget=as_tensor([s.time_budget for s in scenarios]),
            vehicles=as_tensor(vehicles),
            target_speed=as_tensor(target),
            present=as_tensor(present, torch.bool),
            opponent=as_tensor([s.opponent for s in scenarios], torch.int64),
        )


@lru_cache(maxsize=4)
def scenario_bank(bank_seed: int = 0) -> ScenarioBank:
    """The bank of ``bank_seed``, built once per process."""
    return ScenarioBank(bank_seed)
