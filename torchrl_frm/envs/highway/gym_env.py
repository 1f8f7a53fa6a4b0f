"""``CATHighwayEnv``: a bank scenario on highway-env, the gymnasium env of this backend.

The package docstring ([`torchrl_frm.envs.highway`][torchrl_frm.envs.highway]) says what it runs and
accepts.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import action_factory
from highway_env.envs.common.observation import ObservationType
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

from torchrl_frm.envs.adversary import (
    MAX_SAMPLES,
    SAMPLE_PERIOD,
    SIM_DT,
    CATAdversary,
    EgoMemory,
    reference_trajectory,
)
from torchrl_frm.envs.faults import FaultySensors, SensorFaults
from torchrl_frm.envs.highway.vehicles import ReplayVehicle
from torchrl_frm.envs.observation import OBS_DIM, observe
from torchrl_frm.envs.rules import RewardConfig, step_outcome
from torchrl_frm.envs.scenarios import (
    LANE_WIDTH,
    ROAD_LENGTH,
    SPEED_LIMIT,
    TRAIN_IDS,
    scenario_bank,
)
from torchrl_frm.envs.specs import ACCELERATION_RANGE, STEERING_RANGE

SIMULATION_FREQUENCY = round(1 / SIM_DT)
POLICY_FREQUENCY = round(1 / SAMPLE_PERIOD)
ACTION_CONFIG = {
    "type": "ContinuousAction",
    "acceleration_range": (-ACCELERATION_RANGE, ACCELERATION_RANGE),
    "steering_range": (-STEERING_RANGE, STEERING_RANGE),
}
RESET_OPTIONS = {"scenario_id", "adversarial", "target_ego_poses", "target_ego_valid", "config"}


class _VectorObservation(ObservationType):
    """Adapter so that highway-env's reset/step return this package's observation vector."""

    def space(self) -> gymnasium.spaces.Box:
        return gymnasium.spaces.Box(0.0, 1.0, shape=(OBS_DIM,), dtype=np.float32)

    def observe(self) -> np.ndarray:
        return self.env.observation()


class CATHighwayEnv(AbstractEnv):
    """A bank scenario on highway-env, in normal or adversarial mode (see the module docstring).

    Config keys (besides highway-env's rendering ones):
        scenario_ids: ids to draw scenarios from (default: the training ids 0-399).
        scenario_order: ``"random"`` (uniform draws from ``np_random``) or ``"cycle"``.
        adversarial_probability: chance that a reset is adversarial (CAT's schedule sets it).
        terminate_on_crash: end the episode at a crash (CAT: True in evaluation, False in training).
        reward: [`RewardConfig`][torchrl_frm.envs.rules.RewardConfig] fields.
        bank_seed: which scenario bank.
        faults: [`SensorFaults`][torchrl_frm.envs.faults.SensorFaults] fields (``{}``: none).

    ``info`` after every reset and step: ``crashed`` (vehicle-vehicle), ``out_of_road``,
    ``arrived``, ``route_completion`` in [0, 1], ``adversarial``, ``scenario_id``, ``speed``
    [m/s] and ``ego_pose`` (x, y, heading).
    """

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        self._options: dict = {}
        self._cycle = 0
        self.adversary = CATAdversary()
        self.memory: EgoMemory | None = None
        super().__init__(config, render_mode)

    @classmethod
    def default_config(cls) -> dict:
        """highway-env's defaults plus this env's keys (see the class docstring)."""
        config = super().default_config()
        config.update(
            {
                "action": ACTION_CONFIG,
                "simulation_frequency": SIMULATION_FREQUENCY,
                "policy_frequency": POLICY_FREQUENCY,
                "scenario_ids": list(TRAIN_IDS),
                "scenario_order": "random",
                "adversarial_probability": 0.0,
                "terminate_on_crash": False,
                "reward": {},
                "bank_seed": 0,
                "faults": {},
            }
        )
        return config

    def configure(self, config: dict | None) -> None:
        """Update the config, then validate it (``ValueError`` on a bad value)."""
        if config:
            unknown = set(config) - set(self.default_config())
            if unknown:
                raise ValueError(f"unknown config keys {sorted(unknown)}")
        super().configure(config)
        self._validate_config()

    def _validate_config(self) -> None:
        cfg = self.config
        if (
            cfg["simulation_frequency"] != SIMULATION_FREQUENCY
            or cfg["policy_frequency"] != POLICY_FREQUENCY
        ):
            raise ValueError(
                f"simulation and policy frequency are fixed at {SIMULATION_FREQUENCY} and "
                f"{POLICY_FREQUENCY} Hz (the adversary samples every 0.5 s, plans per 0.1 s frame)"
            )
        if cfg["action"] != ACTION_CONFIG:
            raise ValueError(
                f"the action config is fixed (both backends share it): {ACTION_CONFIG}"
            )
        if cfg["scenario_order"] not in ("random", "cycle"):
            raise ValueError(
                f"scenario_order must be 'random' or 'cycle', got {cfg['scenario_order']!r}"
            )
        if not 0.0 <= float(cfg["adversarial_probability"]) <= 1.0:
            raise ValueError(
                f"adversarial_probability must be in [0, 1], got {cfg['adversarial_probability']}"
            )
        if len(cfg["scenario_ids"]) == 0:
            raise ValueError("scenario_ids is empty")
        self.bank = scenario_bank(int(cfg["bank_seed"]))
        self.bank.check_ids(cfg["scenario_ids"])
        self.reward_config = RewardConfig.from_dict(cfg["reward"])
        faults = SensorFaults.from_dict(cfg["faults"])
        if faults != getattr(self, "_faults", None):  # configure() also runs mid-episode
            self._faults = faults
            self.sensors = FaultySensors(faults, 1) if faults.active else None
            if self.sensors is not None and self.sensors.needs_frames:
                raise ValueError(
                    "the highway backend's latency is a whole number of 0.5 s decisions; "
                    "part of a decision needs the batched backend"
                )

    def define_spaces(self) -> None:
        """Continuous 2-D actions, the 101-dim observation."""
        self.observation_type = _VectorObservation(self)
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    def set_adversarial_probability(self, probability: float) -> None:
        """Set the chance that later resets are adversarial (CAT's training schedule)."""
        self.configure({"adversarial_probability": float(probability)})

    def set_scenarios(self, scenario_ids: list[int], order: str = "random") -> None:
        """Draw later scenarios from ``scenario_ids`` (``order``: ``"random"`` or ``"cycle"``)."""
        self.configure({"scenario_ids": [int(i) for i in scenario_ids], "scenario_order": order})
        self._cycle = 0

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        """Start an episode; see the module docstring for ``options``."""
        options = dict(options or {})
        unknown = set(options) - RESET_OPTIONS
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}; known: {sorted(RESET_OPTIONS)}"
            )
        self._options = options
        if seed is not None and self.sensors is not None:
            self.sensors.seed(seed)
        return super().reset(seed=seed, options=options)

    def _next_scenario_id(self) -> int:
        ids = self.config["scenario_ids"]
        if self.config["scenario_order"] == "cycle":
            scenario_id = ids[self._cycle % len(ids)]
            self._cycle += 1
            return int(scenario_id)
        return int(ids[self.np_random.integers(len(ids))])

    def _reset(self) -> None:
        options = self._options
        if self.memory is None:
            self.memory = EgoMemory(len(self.bank))
            everything = self.bank.batch(range(len(self.bank)))
            self.memory.push(everything.ids, *reference_trajectory(everything))
        scenario_id = options.get("scenario_id")
        scenario_id = (
            self._next_scenario_id()
            if scenario_id is None
            else self.bank.check_ids([scenario_id])[0]
        )
        adversarial = options.get("adversarial")
        if adversarial is None:
            adversarial = bool(self.np_random.random() < self.config["adversarial_probability"])
        self.scenario = self.bank[scenario_id]
        self.scenario_batch = self.bank.batch([scenario_id], dtype=torch.float64)
        self.adversarial = bool(adversarial)
        self.plan = self._opponent_plan(options) if self.adversarial else None
        self._build_scene()
        ego = self.scenario_batch.ego[0].numpy()
        self.start_x = float(ego[0])
        self.prev_x = self.start_x
        self.was_crashed = False
        self.episode_over = False
        self.executed = np.zeros((MAX_SAMPLES, 3))
        self.executed_valid = np.zeros(MAX_SAMPLES, dtype=bool)
        self._last_outcome = None
        self._sensors_reset = True

    def _opponent_plan(self, options: dict) -> np.ndarray:
        if "target_ego_poses" in options:
            poses = torch.as_tensor(np.asarray(options["target_ego_poses"]), dtype=torch.float64)
            valid = torch.as_tensor(np.asarray(options["target_ego_valid"]), dtype=torch.bool)
            if poses.ndim != 3 or poses.shape[-1] != 3 or valid.shape != poses.shape[:-1]:
                raise ValueError("target_ego_poses must be [M, K, 3] and target_ego_valid [M, K]")
            poses, valid = poses[None], valid[None]
        else:
            poses, valid = self.memory.get(self.scenario_batch.ids)
        plan = self.adversary.generate(self.scenario_batch, poses.double(), valid)
        self.adversary_choice = plan
        return plan.states[0].numpy()

    def _build_scene(self) -> None:
        scenario = self.scenario
        network = RoadNetwork.straight_road_network(
            scenario.lanes, length=ROAD_LENGTH, speed_limit=SPEED_LIMIT
        )
        self.road = Road(
            network=network,
            np_random=self.np_random,
            record_history=self.config["show_trajectories"],
        )
        x, y, heading, speed = self.scenario_batch.ego[0].tolist()
        ego = self.action_type.vehicle_class(self.road, [x, y], heading, speed)
        self.road.vehicles.append(ego)
        self.controlled_vehicles = [ego]
        for row, (vx, lane, vspeed, target) in enumerate(scenario.vehicles):
            position = [float(vx), float(lane) * LANE_WIDTH]
            if row == scenario.opponent and self.plan is not None:
                vehicle = ReplayVehicle(self.road, self.plan)
            else:
                vehicle = IDMVehicle(
                    self.road, position, 0.0, float(vspeed), target_speed=float(target)
                )
            self.road.vehicles.append(vehicle)

    def observation(self) -> np.ndarray:
        """The current 101-dim observation (float32, in [0, 1])."""
        ego = self.vehicle
        others = [v for v in self.road.vehicles if v is not ego]
        to_row = lambda v: (v.position[0], v.position[1], v.heading, v.speed)  # noqa: E731
        other_states = torch.tensor([to_row(v) for v in others], dtype=torch.float64).reshape(
            1, -1, 4
        )
        batch = self.scenario_batch
        world = {
            "ego": torch.tensor([to_row(ego)], dtype=torch.float64),
            "last_action": torch.as_tensor(
                np.clip(self.action_type.last_action, -1, 1), dtype=torch.float64
            ).reshape(1, 2),
            "others": other_states,
            "present": torch.ones(other_states.shape[:2], dtype=torch.bool),
            "lanes": batch.lanes,
            "start_x": batch.ego[:, 0],
            "route_length": batch.route_length,
            "time": torch.tensor([float(self.time)], dtype=torch.float64),
            "time_budget": batch.time_budget,
        }
        if self.sensors is None:
            obs = observe(**world)
        else:
            obs = self.sensors.observe(slice(None), reset=self._sensors_reset, **world)
            self._sensors_reset = False
        return obs[0].numpy().astype(np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One 0.5 s decision: 5 frames of highway-env with the action held."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (2,) or not np.isfinite(action).all():
            raise ValueError(
                f"action must be 2 finite numbers [acceleration, steering], got {action!r}"
            )
        if self.road is None:
            raise RuntimeError("call reset() before step()")
        self.time += 1 / POLICY_FREQUENCY
        self._simulate(action)
        ego = self.vehicle
        batch = self.scenario_batch
        as_t = lambda value: torch.tensor([value], dtype=torch.float64)  # noqa: E731
        outcome = step_outcome(
            x=as_t(ego.position[0]),
            prev_x=as_t(self.prev_x),
            y=as_t(ego.position[1]),
            start_x=batch.ego[:, 0],
            route_length=batch.route_length,
            lanes=batch.lanes,
            crashed=torch.tensor([bool(ego.crashed)]),
            was_crashed=torch.tensor([self.was_crashed]),
            time=as_t(self.time),
            time_budget=batch.time_budget,
            terminate_on_crash=bool(self.config["terminate_on_crash"]),
            reward=self.reward_config,
        )
        self.prev_x, self.was_crashed = float(ego.position[0]), bool(ego.crashed)
        self._last_outcome = outcome
        self.steps_taken = round(self.time * POLICY_FREQUENCY)
        terminated, truncated = bool(outcome.terminated), bool(outcome.truncated)
        self._record(terminated or truncated)
        obs = self.observation_type.observe()
        return obs, float(outcome.reward), terminated, truncated, self._info(obs, action)

    def _record(self, episode_ends: bool) -> None:
        if self.episode_over:
            return
        k = self.steps_taken - 1
        if 0 <= k < MAX_SAMPLES:
            ego = self.vehicle
            self.executed[k] = (ego.position[0], ego.position[1], ego.heading)
            self.executed_valid[k] = True
        if episode_ends:
            self.episode_over = True
            self.memory.push(
                self.scenario_batch.ids,
                torch.from_numpy(self.executed)[None],
                torch.from_numpy(self.executed_valid)[None],
            )

    def _info(self, obs: np.ndarray, action: np.ndarray | None = None) -> dict:
        ego = self.vehicle
        outcome = self._last_outcome
        completion = 0.0 if outcome is None else float(outcome.route_completion)
        return {
            "crashed": bool(ego.crashed),
            "out_of_road": False if outcome is None else bool(outcome.off_road),
            "arrived": False if outcome is None else bool(outcome.arrived),
            "route_completion": completion,
            "adversarial": self.adversarial,
            "scenario_id": self.scenario.scenario_id,
            "speed": float(ego.speed),
            "ego_pose": np.array([ego.position[0], ego.position[1], ego.heading]),
        }

    def _reward(self, action: np.ndarray) -> float:
        return 0.0 if self._last_outcome is None else float(self._last_outcome.reward)

    def _is_terminated(self) -> bool:
        return self._last_outcome is not None and bool(self._last_outcome.terminated)

    def _is_truncated(self) -> bool:
        return self._last_outcome is not None and bool(self._last_outcome.truncated)
