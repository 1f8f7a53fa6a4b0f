"""The TorchRL side of the MetaDrive backend: one `MetaDriveScene` as a batch-``[]`` ``EnvBase``."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from torchrl_frm.envs.faults import SensorFaults
from torchrl_frm.envs.metadrive.scene import MetaDriveScene
from torchrl_frm.envs.specs import set_driving_specs

CONFIG_KEYS = {
    "scenario_ids",
    "scenario_order",
    "adversarial_probability",
    "terminate_on_crash",
    "reward",
    "bank_seed",
    "faults",
    "traffic",
    "engine_seed",
}


class MetaDriveDrivingEnv(EnvBase):
    """TorchRL env over one `MetaDriveScene` (batch size ``[]``, CPU), as the highway backend's.

    Specs and reset requests: see `torchrl_frm.envs.specs`. Use
    [`make_driving_env("metadrive", n)`][torchrl_frm.envs.factory.make_driving_env] for worker
    processes (MetaDrive allows one engine per process).

    Args:
        config: `MetaDriveScene` keyword arguments (``scenario_ids``, ``scenario_order``,
            ``adversarial_probability``, ``terminate_on_crash``, ``reward``, ``bank_seed``,
            ``faults`` (a mapping of [`SensorFaults`][torchrl_frm.envs.faults.SensorFaults]
            fields), ``traffic``, ``engine_seed``).

    Raises:
        ValueError: an unknown config key or a bad value.
    """

    def __init__(self, config: dict | None = None) -> None:
        config = dict(config or {})
        unknown = set(config) - CONFIG_KEYS
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}; known: {sorted(CONFIG_KEYS)}")
        if isinstance(config.get("faults"), dict):
            config["faults"] = SensorFaults.from_dict(config["faults"])
        super().__init__(device="cpu", batch_size=torch.Size([]))
        self.scene = MetaDriveScene(1, **config)
        set_driving_specs(self, self.batch_size, self.device)

    def set_adversarial_probability(self, probability: float) -> None:
        """Chance that later automatic resets are adversarial."""
        self.scene.set_adversarial_probability(probability)

    def set_scenarios(self, scenario_ids: list[int], order: str = "random") -> None:
        """Draw later automatic resets from ``scenario_ids``."""
        self.scene.set_scenarios(scenario_ids, order)

    def _set_seed(self, seed: int | None) -> None:
        self.scene._set_seed(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        request = None if tensordict is None else tensordict.unsqueeze(0)
        return self.scene._reset(request).squeeze(0)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.scene._step(tensordict.unsqueeze(0)).squeeze(0)

    def close(self, **kwargs) -> None:
        """Close MetaDrive's engine (another MetaDrive env may open in this process after)."""
        self.scene.close()
        super().close(**kwargs)
