"""The highway-env backend: a gymnasium env that runs one bank scenario on highway-env.

Registered as ``"torchrl_frm/CATHighway-v0"``. Physics, background traffic (IDM + MOBIL) and
collisions are highway-env's own; the scene, observation, reward and adversary are this package's
shared ones. Decisions at 2 Hz, simulation at 10 Hz; actions ``[acceleration, steering]`` in
[-1, 1], mapped by highway-env's ``ContinuousAction`` to +-5 m/s^2 and +-pi/12 rad
(:data:`~torchrl_frm.envs.specs.STEERING_RANGE`, the same in both backends).

``reset(options=...)`` accepts ``scenario_id`` (int), ``adversarial`` (bool) and
``target_ego_poses`` / ``target_ego_valid`` (``[M, K, 3]`` / ``[M, K]``: the ego trajectories to
generate the opponent against; default: this env's per-scenario memory).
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
from highway_env.vehicle.kinematics import Vehicle
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from torchrl_frm.envs.adversary import (
    MAX_SAMPLES,
    SAMPLE_PERIOD,
    SIM_DT,
    CATAdversary,
    EgoMemory,
    reference_trajectory,
)
from torchrl_frm.envs.observation import OBS_DIM, observe
from torchrl_frm.envs.rules import RewardConfig, step_outcome
from torchrl_frm.envs.scenarios import (
    LANE_WIDTH,
    ROAD_LENGTH,
    SPEED_LIMIT,
    TRAIN_IDS,
    scenario_bank,
)
from torchrl_frm.envs.specs import ACCELERATION_RANGE, STEERING_RANGE, set_driving_specs
from torchrl_frm.envs.traffic import Traffic

SIMULATION_FREQUENCY = round(1 / SIM_DT)
POLICY_FREQUENCY = round(1 / SAMPLE_PERIOD)
ACTION_CONFIG = {
    "type": "ContinuousAction",
    "acceleration_range": (-ACCELERATION_RANGE, ACCELERATION_RANGE),
    "steering_range": (-STEERING_RANGE, STEERING_RANGE),
}
RESET_OPTIONS = {"scenario_id", "adversarial", "target_ego_poses", "target_ego_valid", "config"}


class ReplayVehicle(Vehicle):
    """The adversarial opponent: replays a plan frame by frame, ignoring everyone (non-reactive).

    It stays collidable, so highway-env checks its collisions; impacts do not move it.
    """

    def __init__(self, road: Road, plan: np.ndarray) -> None:
        super().__init__(road, plan[0, :2], float(plan[0, 2]), float(plan[0, 3]))
        self.plan = plan
        self.frame = 0

    def act(self, action: dict | str | None = None) -> None:
        """Ignore actions: the plan decides."""

    def step(self, dt: float) -> None:
        """Move to the plan's next frame (plans have one row per ``SIM_DT``)."""
        self.frame = min(self.frame + 1, len(self.plan) - 1)
        x, y, heading, speed = self.plan[self.frame]
        self.position = np.array([x, y], dtype=np.float64)
        self.heading, self.speed = float(heading), float(speed)
        if self.impact is not None:
            self.crashed, self.impact = True, None
        self.on_state_update()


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
        reward: :class:`~torchrl_frm.envs.rules.RewardConfig` fields.
        bank_seed: which scenario bank.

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
        obs = observe(
            torch.tensor([to_row(ego)], dtype=torch.float64),
            torch.as_tensor(
                np.clip(self.action_type.last_action, -1, 1), dtype=torch.float64
            ).reshape(1, 2),
            other_states,
            torch.ones(other_states.shape[:2], dtype=torch.bool),
            batch.lanes,
            batch.ego[:, 0],
            batch.route_length,
            torch.tensor([float(self.time)], dtype=torch.float64),
            batch.time_budget,
        )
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


class HighwayDrivingEnv(EnvBase):
    """TorchRL env over one :class:`CATHighwayEnv` (batch size ``[]``, CPU).

    Specs and reset requests: see :mod:`torchrl_frm.envs.specs`. Use
    :func:`torchrl_frm.envs.make_driving_env` for several in parallel processes.

    Args:
        config: :class:`CATHighwayEnv` config keys.
    """

    def __init__(self, config: dict | None = None) -> None:
        super().__init__(device="cpu", batch_size=torch.Size([]))
        self.gym_env = CATHighwayEnv(config)
        self._seed: int | None = None
        set_driving_specs(self, self.batch_size, self.device)

    def set_adversarial_probability(self, probability: float) -> None:
        """Chance that later automatic resets are adversarial."""
        self.gym_env.set_adversarial_probability(probability)

    def set_scenarios(self, scenario_ids: list[int], order: str = "random") -> None:
        """Draw later automatic resets from ``scenario_ids``."""
        self.gym_env.set_scenarios(scenario_ids, order)

    def _set_seed(self, seed: int | None) -> None:
        self._seed = seed

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        options = {}
        if tensordict is not None:
            if (
                "reset_scenario_id" in tensordict.keys()
                and int(tensordict["reset_scenario_id"]) >= 0
            ):
                options["scenario_id"] = int(tensordict["reset_scenario_id"])
            if (
                "reset_adversarial" in tensordict.keys()
                and int(tensordict["reset_adversarial"]) >= 0
            ):
                options["adversarial"] = bool(int(tensordict["reset_adversarial"]))
            if "reset_ego_poses" in tensordict.keys():
                options["target_ego_poses"] = tensordict["reset_ego_poses"].cpu().numpy()
                options["target_ego_valid"] = tensordict["reset_ego_valid"].cpu().numpy()
        seed, self._seed = self._seed, None
        obs, info = self.gym_env.reset(seed=seed, options=options)
        out = self._output(obs, info)
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["action"].detach().cpu().numpy().astype(np.float64)
        obs, reward, terminated, truncated, info = self.gym_env.step(action)
        out = self._output(obs, info)
        out["reward"] = torch.tensor([reward], dtype=torch.float32)
        out["terminated"] = torch.tensor([terminated])
        out["truncated"] = torch.tensor([truncated])
        out["done"] = torch.tensor([terminated or truncated])
        return out

    @staticmethod
    def _output(obs: np.ndarray, info: dict) -> TensorDict:
        return TensorDict(
            observation=torch.from_numpy(obs),
            crashed=torch.tensor([info["crashed"]]),
            out_of_road=torch.tensor([info["out_of_road"]]),
            arrived=torch.tensor([info["arrived"]]),
            adversarial=torch.tensor([info["adversarial"]]),
            route_completion=torch.tensor([info["route_completion"]], dtype=torch.float32),
            scenario_id=torch.tensor([info["scenario_id"]], dtype=torch.int64),
            ego_pose=torch.as_tensor(info["ego_pose"], dtype=torch.float32),
        )


def highway_traffic(env: CATHighwayEnv, dtype: torch.dtype = torch.float64) -> Traffic:
    """Read a highway-env scene into the batched simulator's :class:`Traffic` (one env).

    Every vehicle's state, action, crash and impact flags, IDM target speed, lanes and MOBIL timer
    is copied, so both simulators can be stepped from the same scene (the parity tests do).
    """
    from torchrl_frm.envs.batched import NUM_SLOTS, PLAN_FRAMES

    vehicles = env.road.vehicles
    if vehicles[0] is not env.vehicle:
        raise ValueError("the ego must be the road's first vehicle")
    if len(vehicles) > NUM_SLOTS:
        raise ValueError(
            f"the batched simulator holds {NUM_SLOTS} vehicles, the scene has {len(vehicles)}"
        )
    state = np.zeros((NUM_SLOTS, 4))
    action = np.zeros((NUM_SLOTS, 2))
    impact = np.zeros((NUM_SLOTS, 2))
    flags = np.zeros((5, NUM_SLOTS), dtype=bool)  # present, idm, replay, crashed, impact
    target_speed, timer = np.zeros(NUM_SLOTS), np.zeros(NUM_SLOTS)
    lane, target_lane = np.zeros(NUM_SLOTS, dtype=np.int64), np.zeros(NUM_SLOTS, dtype=np.int64)
    plan = np.zeros((PLAN_FRAMES, 4))
    plan_frame = 0
    for slot, vehicle in enumerate(vehicles):
        state[slot] = (*vehicle.position, vehicle.heading, vehicle.speed)
        action[slot] = (vehicle.action["acceleration"], vehicle.action["steering"])
        is_idm = isinstance(vehicle, IDMVehicle)
        flags[:, slot] = (
            True,
            is_idm,
            isinstance(vehicle, ReplayVehicle),
            vehicle.crashed,
            vehicle.impact is not None,
        )
        if vehicle.impact is not None:
            impact[slot] = vehicle.impact
        lane[slot] = vehicle.lane_index[2]
        target_lane[slot] = vehicle.target_lane_index[2] if is_idm else vehicle.lane_index[2]
        if is_idm:
            target_speed[slot], timer[slot] = vehicle.target_speed, vehicle.timer
        if isinstance(vehicle, ReplayVehicle):
            plan[: len(vehicle.plan)] = vehicle.plan[:PLAN_FRAMES]
            plan_frame = vehicle.frame
    as_t = lambda values, t=dtype: torch.as_tensor(values, dtype=t).unsqueeze(0)  # noqa: E731
    return Traffic(
        state=as_t(state),
        action=as_t(action),
        present=as_t(flags[0], torch.bool),
        is_idm=as_t(flags[1], torch.bool),
        is_replay=as_t(flags[2], torch.bool),
        crashed=as_t(flags[3], torch.bool),
        has_impact=as_t(flags[4], torch.bool),
        impact=as_t(impact),
        target_speed=as_t(target_speed),
        lane=as_t(lane, torch.int64),
        target_lane=as_t(target_lane, torch.int64),
        timer=as_t(timer),
        lanes=torch.tensor([len(env.road.network.graph["0"]["1"])]),
        plan=as_t(plan),
        plan_frame=torch.tensor([plan_frame]),
    )
