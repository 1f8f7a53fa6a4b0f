"""The TorchRL side of the highway-env backend: one `CATHighwayEnv` as an ``EnvBase``."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from torchrl_frm.envs.highway.gym_env import CATHighwayEnv
from torchrl_frm.envs.specs import set_driving_specs


class HighwayDrivingEnv(EnvBase):
    """TorchRL env over one `CATHighwayEnv` (batch size ``[]``, CPU).

    Specs and reset requests: see `torchrl_frm.envs.specs`. Use
    [`torchrl_frm.envs.make_driving_env`][torchrl_frm.envs.factory.make_driving_env] for several in
    parallel processes.

    Args:
        config: [`CATHighwayEnv`][torchrl_frm.envs.highway.gym_env.CATHighwayEnv] config keys.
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
