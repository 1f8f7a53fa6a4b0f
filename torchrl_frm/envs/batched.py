"""The batched backend: the bank's scenarios simulated as tensor operations, ``N`` envs at once.

Same scenarios, observation, reward, episode rules, adversary and output keys as the highway-env
backend ([`torchrl_frm.envs.highway`][torchrl_frm.envs.highway]); traffic follows highway-env's
models
(`torchrl_frm.envs.traffic`). Runs on any device; no Python loop over envs or vehicles in
``_step`` (only over the 5 frames of a decision).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from torchrl_frm.envs.adversary import (
    MAX_SAMPLES,
    PLAN_HORIZON,
    SAMPLE_PERIOD,
    SIM_DT,
    CandidateSamples,
    CATAdversary,
    EgoMemory,
    reference_trajectory,
)
from torchrl_frm.envs.dynamics import ego_dynamics, sample_factors
from torchrl_frm.envs.faults import FaultySensors, SensorFaults
from torchrl_frm.envs.observation import OBS_DIM, observe
from torchrl_frm.envs.rules import RewardConfig, step_outcome
from torchrl_frm.envs.scenarios import MAX_BACKGROUND, TRAIN_IDS, ScenarioBatch, scenario_bank
from torchrl_frm.envs.specs import ACCELERATION_RANGE, ACTION_DIM, STEERING_RANGE, set_driving_specs
from torchrl_frm.envs.traffic import RowState, Traffic, closest_lane, simulate_frame

FRAMES_PER_STEP = round(SAMPLE_PERIOD / SIM_DT)
VEHICLE_SEED = 7919  # offsets the vehicle factors' stream from the scene draws' seed
NUM_SLOTS = 1 + MAX_BACKGROUND
PLAN_FRAMES = round(PLAN_HORIZON / SIM_DT) + 1
CANDIDATE_CHUNK = 128  # scenarios whose adversary candidates are rolled out at once


@dataclass
class Episode(RowState):
    """Per-env episode bookkeeping, ``[B]`` unless stated."""

    scenario_id: torch.Tensor
    adversarial: torch.Tensor
    start_x: torch.Tensor
    route_length: torch.Tensor
    time_budget: torch.Tensor
    time: torch.Tensor
    steps: torch.Tensor
    prev_x: torch.Tensor
    was_crashed: torch.Tensor
    over: torch.Tensor
    last_action: torch.Tensor  # [B, 2] in [-1, 1]
    executed: torch.Tensor  # [B, MAX_SAMPLES, 3]
    executed_valid: torch.Tensor  # [B, MAX_SAMPLES]


def _tensors(samples: CandidateSamples) -> list[torch.Tensor]:
    # The fields themselves (dataclasses.astuple would copy them).
    return [getattr(samples, field.name) for field in fields(samples)]


class BatchedDrivingEnv(EnvBase):
    """``num_envs`` driving envs simulated together (TorchRL ``batch_size=[num_envs]``).

    Args:
        num_envs: number of envs (>= 1).
        scenario_ids: scenarios that automatic resets draw from (default: training ids 0-399).
        scenario_order: ``"random"`` (a seeded torch generator) or ``"cycle"``.
        adversarial_probability: chance that an automatic reset is adversarial.
        terminate_on_crash: end the episode at a crash.
        reward: [`RewardConfig`][torchrl_frm.envs.rules.RewardConfig] fields to override.
        bank_seed: which scenario bank.
        device: where every tensor lives (envs, adversary, memory).
        dtype: float dtype of the simulation (float64 for parity checks).
        lane_changes: MOBIL lane changes for the traffic (highway-env's default: on).
        dense: step without ops whose output shape depends on the data, so that a step on a GPU
            waits for no host sync (`torchrl_frm.envs.traffic.Selection`): the same bits,
            more arithmetic. None (default): dense on every device but the CPU, where compacting
            the few vehicles and pairs that need work is faster.
        faults: sensor faults ([`SensorFaults`][torchrl_frm.envs.faults.SensorFaults] or a
            mapping of its fields; per-env severities allowed): what the ego perceives. None or
            every severity 0: the fault-free observation.
        dynamics: the ego's model (`torchrl_frm.envs.dynamics.DYNAMICS`): ``"kinematic"``
            (highway-env's bicycle, as every other vehicle), ``"metadrive"`` (MetaDrive's car,
            measured: `torchrl_frm.envs.dynamics`), ``"metadrive_random"`` (that car scaled
            per episode over MetaDrive's vehicle types, drawn from a stream of its own) or
            ``"metadrive_lag"`` (that car with its yaw-rate transient, reset per episode).

    Partial resets follow TorchRL's ``"_reset"`` mask; reset requests as in
    `torchrl_frm.envs.specs`.
    """

    def __init__(
        self,
        num_envs: int,
        *,
        scenario_ids: Sequence[int] = TRAIN_IDS,
        scenario_order: str = "random",
        adversarial_probability: float = 0.0,
        terminate_on_crash: bool = False,
        reward: dict | RewardConfig | None = None,
        bank_seed: int = 0,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        lane_changes: bool = True,
        dense: bool | None = None,
        faults: SensorFaults | Mapping | None = None,
        dynamics: str = "kinematic",
    ) -> None:
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if scenario_order not in ("random", "cycle"):
            raise ValueError(f"scenario_order must be 'random' or 'cycle', got {scenario_order!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be float32 or float64, got {dtype}")
        super().__init__(device=device, batch_size=torch.Size([int(num_envs)]))
        self.bank = scenario_bank(int(bank_seed))
        self.scenario_ids = torch.as_tensor(self.bank.check_ids(scenario_ids), device=self.device)
        if self.scenario_ids.numel() == 0:
            raise ValueError("scenario_ids is empty")
        self.scenario_order = scenario_order
        self.set_adversarial_probability(adversarial_probability)
        self.terminate_on_crash = bool(terminate_on_crash)
        self.reward_config = RewardConfig.from_dict(reward)
        self.dtype = dtype
        self.lane_changes = bool(lane_changes)
        self.ego_dynamics = ego_dynamics(dynamics)
        # per-episode vehicle factors of "metadrive_random": a stream of their own, so the
        # scene and adversary draws are those of the other models
        self._vehicles = (
            torch.Generator(device="cpu").manual_seed(VEHICLE_SEED)
            if dynamics == "metadrive_random"
            else None
        )
        self.dense = self.device.type != "cpu" if dense is None else bool(dense)
        self.adversary = CATAdversary()
        self._all = self.bank.batch(range(len(self.bank)), device=self.device, dtype=dtype)
        self.memory = EgoMemory(len(self.bank), device=self.device)
        self.memory.push(self._all.ids, *reference_trajectory(self._all))
        self._generator = torch.Generator(device="cpu").manual_seed(0)
        self._cycle = 0
        self.traffic: Traffic | None = None
        self.episode: Episode | None = None
        self._observation: torch.Tensor | None = None  # [N, OBS_DIM], the last one returned
        self._candidate_cache: CandidateSamples | None = None  # per bank scenario, filled lazily
        self._cached: torch.Tensor | None = None
        self._bank_cached = False  # dense: every scenario's candidates are in the cache
        if faults is not None and not isinstance(faults, SensorFaults):
            faults = SensorFaults.from_dict(faults)
        self.sensors = (
            FaultySensors(faults, int(num_envs), self.device)
            if faults is not None and faults.active
            else None
        )
        set_driving_specs(self, self.batch_size, self.device)

    @property
    def num_envs(self) -> int:
        """Number of envs."""
        return self.batch_size[0]

    def set_adversarial_probability(self, probability: float) -> None:
        """Chance that later automatic resets are adversarial (CAT's schedule)."""
        if not 0.0 <= float(probability) <= 1.0:
            raise ValueError(f"adversarial_probability must be in [0, 1], got {probability}")
        self.adversarial_probability = float(probability)

    def set_scenarios(self, scenario_ids: Sequence[int], order: str = "random") -> None:
        """Draw later automatic resets from ``scenario_ids``."""
        if order not in ("random", "cycle"):
            raise ValueError(f"order must be 'random' or 'cycle', got {order!r}")
        ids = self.bank.check_ids(scenario_ids)
        if not ids:
            raise ValueError("scenario_ids is empty")
        self.scenario_ids = torch.as_tensor(ids, device=self.device)
        self.scenario_order, self._cycle = order, 0

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))
        if self._vehicles is not None:
            self._vehicles.manual_seed(VEHICLE_SEED + (0 if seed is None else int(seed)))
        if self.sensors is not None:
            self.sensors.seed(seed)

    def draw_state(self) -> dict:
        """What the env's next scenario and adversary draws depend on, for a checkpoint.

        ``{"generator": bytes, "cycle": int}`` (and ``"faults": bytes``, the sensor faults'
        draws, when there are faults; ``"vehicles": bytes``, the vehicle factors' draws of
        ``dynamics="metadrive_random"``): plain Python values, so loading a checkpoint with
        ``map_location`` onto any device leaves them as they were.
        """
        state = {"generator": self._generator.get_state().numpy().tobytes(), "cycle": self._cycle}
        if self.sensors is not None:
            state["faults"] = self.sensors.get_state()
        if self._vehicles is not None:
            state["vehicles"] = self._vehicles.get_state().numpy().tobytes()
        return state

    def set_draw_state(self, state: dict) -> None:
        """Continue the draws from `draw_state`'s ``state``."""
        generator = torch.frombuffer(bytearray(state["generator"]), dtype=torch.uint8)
        self._generator.set_state(generator)
        self._cycle = int(state["cycle"])
        if self.sensors is not None and "faults" in state:
            self.sensors.set_state(state["faults"])
        if self._vehicles is not None and "vehicles" in state:
            vehicles = torch.frombuffer(bytearray(state["vehicles"]), dtype=torch.uint8)
            self._vehicles.set_state(vehicles)

    # ----------------------------------------------------------------------------------- reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.num_envs
        mask = torch.ones(n, dtype=torch.bool, device=self.device)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(n).to(self.device)
        if self.traffic is None:
            mask = torch.ones_like(mask)
        rows = mask.nonzero().squeeze(-1)
        if len(rows):
            ids, adversarial, targets = self._requests(tensordict, rows)
            traffic, episode = self._initial_state(ids, adversarial, targets)
            if self.traffic is None:
                self.traffic, self.episode = traffic, episode
            else:
                self.traffic.assign(rows, traffic)
                self.episode.assign(rows, episode)
            if self._vehicles is not None:
                self._draw_vehicles(rows)
        out = self._output(rows=rows)
        out.update(self.full_done_spec.zero())
        return out

    def _draw_vehicles(self, rows: torch.Tensor) -> None:
        """New vehicle factors for the episodes of ``rows`` (``dynamics="metadrive_random"``)."""
        drawn = sample_factors(len(rows), self._vehicles).to(self.device, self.dtype)
        factors = self.ego_dynamics.factors
        if factors is None:
            factors = torch.ones(
                self.num_envs, drawn.shape[-1], device=self.device, dtype=self.dtype
            )
        factors = factors.index_copy(0, rows, drawn)
        self.ego_dynamics = self.ego_dynamics.with_factors(factors)

    def _reset_check_done(self, tensordict, tensordict_reset) -> None:
        # TorchRL's check that no done entry is set after a reset reads one ``any()`` back per
        # done key. ``_reset`` returns every done entry zero by construction, so the dense path
        # (no host syncs) skips it; the CPU path keeps TorchRL's check.
        if not self.dense:
            super()._reset_check_done(tensordict, tensordict_reset)

    def _requests(self, tensordict: TensorDictBase | None, rows: torch.Tensor):
        count = len(rows)

        def requested(key: str) -> torch.Tensor:
            if tensordict is None or key not in tensordict.keys():
                return torch.full((count,), -1, dtype=torch.int64, device=self.device)
            return tensordict[key].reshape(self.num_envs)[rows].to(self.device).long()

        if tensordict is None or "reset_scenario_id" not in tensordict.keys():
            ids = self._draw_ids(count)  # from the checked pool: nothing to read back
        else:  # requested ids (evaluation): checked on the host, once per reset
            ids = requested("reset_scenario_id")
            choose = ids < 0
            if choose.any():
                ids = torch.where(choose, self._draw_ids(count), ids)
            self.bank.check_ids(ids)
        adversarial = requested("reset_adversarial")
        draw = (
            torch.rand(count, generator=self._generator).to(self.device)
            < self.adversarial_probability
        )
        adversarial = torch.where(adversarial < 0, draw, adversarial > 0)
        targets = None
        if tensordict is not None and "reset_ego_poses" in tensordict.keys():
            poses = tensordict["reset_ego_poses"].to(self.device)[rows]
            valid = tensordict["reset_ego_valid"].to(self.device)[rows]
            targets = (poses, valid)
        return ids, adversarial, targets

    def _draw_ids(self, count: int) -> torch.Tensor:
        pool = self.scenario_ids
        if self.scenario_order == "cycle":
            picks = (torch.arange(count) + self._cycle) % len(pool)
            self._cycle += count
        else:
            picks = torch.randint(len(pool), (count,), generator=self._generator)
        return pool[picks.to(pool.device)]

    def _initial_state(
        self, ids: torch.Tensor, adversarial: torch.Tensor, targets
    ) -> tuple[Traffic, Episode]:
        batch = self._all.index(ids)
        count, dtype, device = len(ids), self.dtype, self.device
        state = torch.cat([batch.ego.unsqueeze(1), batch.vehicles], 1)  # [n, N, 4]
        present = torch.cat(
            [torch.ones(count, 1, dtype=torch.bool, device=device), batch.present], 1
        )
        slots = torch.arange(NUM_SLOTS, device=device)
        opponent_slot = (batch.opponent + 1).unsqueeze(-1)
        is_replay = (slots == opponent_slot) & adversarial.unsqueeze(-1)
        is_idm = present & (slots > 0) & ~is_replay
        plan = (
            state[torch.arange(count), opponent_slot.squeeze(-1)]
            .unsqueeze(1)
            .expand(count, PLAN_FRAMES, 4)
            .clone()
        )
        if self.dense:  # every row's plan, kept where adversarial: no data-dependent shape
            plans = self._plans(batch, ids, targets, None)
            plan = torch.where(adversarial.view(-1, 1, 1), plans, plan)
        elif adversarial.any():
            plan[adversarial] = self._plans(
                batch.index(adversarial), ids[adversarial], targets, adversarial
            )
        target_speed = torch.cat(
            [torch.zeros(count, 1, dtype=dtype, device=device), batch.target_speed], 1
        )
        lane = closest_lane(state[..., 1], batch.lanes)
        traffic = Traffic(
            state=state,
            action=torch.zeros(count, NUM_SLOTS, 2, dtype=dtype, device=device),
            present=present,
            is_idm=is_idm,
            is_replay=is_replay,
            crashed=torch.zeros_like(present),
            has_impact=torch.zeros_like(present),
            impact=torch.zeros(count, NUM_SLOTS, 2, dtype=dtype, device=device),
            target_speed=torch.where(is_idm, target_speed, torch.zeros_like(target_speed)),
            lane=lane,
            target_lane=lane.clone(),
            # highway-env's IDMVehicle: timer = (x + y) * pi % LANE_CHANGE_DELAY.
            timer=torch.where(is_idm, (state[..., 0] + state[..., 1]) * torch.pi % 1.0, 0.0),
            lanes=batch.lanes,
            plan=plan,
            plan_frame=torch.zeros(count, dtype=torch.int64, device=device),
            ego_yaw=torch.zeros(count, 2, dtype=dtype, device=device),
        )
        zeros = torch.zeros(count, dtype=dtype, device=device)
        episode = Episode(
            scenario_id=ids,
            adversarial=adversarial,
            start_x=batch.ego[:, 0],
            route_length=batch.route_length,
            time_budget=batch.time_budget,
            time=zeros,
            steps=torch.zeros(count, dtype=torch.int64, device=device),
            prev_x=batch.ego[:, 0].clone(),
            was_crashed=torch.zeros(count, dtype=torch.bool, device=device),
            over=torch.zeros(count, dtype=torch.bool, device=device),
            last_action=torch.zeros(count, ACTION_DIM, dtype=dtype, device=device),
            executed=torch.zeros(count, MAX_SAMPLES, 3, dtype=dtype, device=device),
            executed_valid=torch.zeros(count, MAX_SAMPLES, dtype=torch.bool, device=device),
        )
        return traffic, episode

    def _plans(
        self, batch: ScenarioBatch, ids: torch.Tensor, targets, adversarial: torch.Tensor | None
    ) -> torch.Tensor:
        """The opponents' plans of ``batch`` (the reset rows where ``adversarial``; None: all)."""
        if targets is None:
            poses, valid = self.memory.get(ids)
        elif adversarial is None:
            poses, valid = targets
        else:
            poses, valid = targets[0][adversarial], targets[1][adversarial]
        return self.adversary.generate(
            batch, poses.to(self.dtype), valid, self._candidates(ids), dense=self.dense
        ).states

    def _candidates(self, ids: torch.Tensor) -> CandidateSamples:
        """The adversary's candidates of scenarios ``ids``, rolled out once per scenario."""
        if self._cached is None:
            self._cached = torch.zeros(len(self.bank), dtype=torch.bool, device=self.device)
        if not self.dense:
            self._fill_candidates(ids[~self._cached[ids]].unique())
        elif not self._bank_cached:  # the whole bank once, so that later resets read back nothing
            self._fill_candidates(torch.arange(len(self.bank), device=self.device))
            self._bank_cached = True
        return CandidateSamples(*(t[ids] for t in _tensors(self._candidate_cache)))

    def _fill_candidates(self, missing: torch.Tensor) -> None:
        """Roll out and keep the candidates of the scenarios ``missing`` (unique ids)."""
        if len(missing) == 0:
            return
        for chunk in missing.split(CANDIDATE_CHUNK):
            fresh = self.adversary.candidates(self._all.index(chunk)).sampled()
            if self._candidate_cache is None:
                self._candidate_cache = CandidateSamples(
                    *(t.new_zeros(len(self.bank), *t.shape[1:]) for t in _tensors(fresh))
                )
            for kept, new in zip(_tensors(self._candidate_cache), _tensors(fresh), strict=True):
                kept[chunk] = new
            self._cached[chunk] = True

    # ------------------------------------------------------------------------------------ step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["action"]
        if action.shape != (self.num_envs, ACTION_DIM):
            raise ValueError(
                f"action must have shape ({self.num_envs}, {ACTION_DIM}), got {tuple(action.shape)}"
            )
        action = action.to(self.device, self.dtype)
        if self.dense:  # checked on the device, raised at the next sync
            torch._assert_async(torch.isfinite(action).all(), "action has non-finite entries")
        elif not torch.isfinite(action).all():
            raise ValueError("action has non-finite entries")
        action = action.clamp(-1.0, 1.0)
        traffic, episode = self.traffic, self.episode
        ego_action = torch.stack(
            [action[:, 0] * ACCELERATION_RANGE, action[:, 1] * STEERING_RANGE], -1
        )
        traffic.action = torch.cat([ego_action.unsqueeze(1), traffic.action[:, 1:]], 1)
        frames = []  # the world after each frame but the last, for a sub-decision latency
        for frame in range(FRAMES_PER_STEP):
            self._simulate_frame(traffic)
            if self.sensors is not None and self.sensors.needs_frames:
                if frame < FRAMES_PER_STEP - 1:
                    state, present = traffic.state, traffic.present
                    frames.append((state[:, 0].clone(), state[:, 1:].clone(), present[:, 1:]))
        episode.last_action = action
        episode.time = episode.time + SAMPLE_PERIOD
        episode.steps = episode.steps + 1
        ego = traffic.state[:, 0]
        crashed = traffic.crashed[:, 0]
        outcome = step_outcome(
            x=ego[:, 0],
            prev_x=episode.prev_x,
            y=ego[:, 1],
            start_x=episode.start_x,
            route_length=episode.route_length,
            lanes=traffic.lanes,
            crashed=crashed,
            was_crashed=episode.was_crashed,
            time=episode.time,
            time_budget=episode.time_budget,
            terminate_on_crash=self.terminate_on_crash,
            reward=self.reward_config,
        )
        episode.prev_x, episode.was_crashed = ego[:, 0], crashed
        self._record(outcome.terminated | outcome.truncated)
        out = self._output(outcome, frames=frames)
        out["reward"] = outcome.reward.float().unsqueeze(-1)
        out["terminated"] = outcome.terminated.unsqueeze(-1)
        out["truncated"] = outcome.truncated.unsqueeze(-1)
        out["done"] = (outcome.terminated | outcome.truncated).unsqueeze(-1)
        return out

    def _simulate_frame(self, traffic: Traffic) -> None:
        """One 0.1 s frame of every env, in place (the MetaDrive backend moves the ego itself)."""
        simulate_frame(traffic, SIM_DT, self.lane_changes, self.dense, self.ego_dynamics)

    def _record(self, ends: torch.Tensor) -> None:
        episode, ego = self.episode, self.traffic.state[:, 0, :3]
        live = ~episode.over
        k = (episode.steps - 1).clamp(0, MAX_SAMPLES - 1)
        rows = torch.arange(self.num_envs, device=self.device)
        writable = (live & (episode.steps - 1 < MAX_SAMPLES)).unsqueeze(-1)
        episode.executed[rows, k] = torch.where(writable, ego, episode.executed[rows, k])
        episode.executed_valid[rows, k] |= writable.squeeze(-1)
        finished = live & ends
        if self.dense:
            self.memory.push(
                episode.scenario_id, episode.executed, episode.executed_valid, finished
            )
        elif finished.any():
            self.memory.push(
                episode.scenario_id[finished],
                episode.executed[finished],
                episode.executed_valid[finished],
            )
        episode.over = episode.over | ends

    def _output(
        self, outcome=None, rows: torch.Tensor | None = None, frames: list | None = None
    ) -> TensorDict:
        """The output TensorDict of every env.

        With ``rows``, only those envs' observations are recomputed: the others have not moved
        since the last output. ``frames``: the step's intermediate worlds, for sensor latency.
        """
        traffic, episode = self.traffic, self.episode
        ego = traffic.state[:, 0]
        if rows is None or self._observation is None:
            rows = slice(None)
            self._observation = torch.empty(self.num_envs, OBS_DIM, device=self.device)
        world = {
            "ego": ego[rows],
            "last_action": episode.last_action[rows],
            "others": traffic.state[rows, 1:],
            "present": traffic.present[rows, 1:],
            "lanes": traffic.lanes[rows],
            "start_x": episode.start_x[rows],
            "route_length": episode.route_length[rows],
            "time": episode.time[rows],
            "time_budget": episode.time_budget[rows],
            "dense": self.dense,
        }
        if self.sensors is None:
            observation = observe(**world)
        else:  # an output without an outcome is a reset's
            observation = self.sensors.observe(
                rows, reset=outcome is None, frames=frames or (), **world
            )
        self._observation[rows] = observation.float()
        n = self.num_envs
        false = torch.zeros(n, dtype=torch.bool, device=self.device)
        completion = (
            outcome.route_completion
            if outcome is not None
            else torch.zeros(n, dtype=self.dtype, device=self.device)
        )
        return TensorDict(
            observation=self._observation.clone(),
            crashed=traffic.crashed[:, 0].unsqueeze(-1),
            out_of_road=(outcome.off_road if outcome is not None else false).unsqueeze(-1),
            arrived=(outcome.arrived if outcome is not None else false).unsqueeze(-1),
            adversarial=episode.adversarial.unsqueeze(-1),
            route_completion=completion.float().unsqueeze(-1),
            scenario_id=episode.scenario_id.unsqueeze(-1),
            ego_pose=ego[:, :3].float(),
            batch_size=self.batch_size,
            device=self.device,
        )
