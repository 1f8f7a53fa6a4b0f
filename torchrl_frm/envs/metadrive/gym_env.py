"""``CATMetaDriveEnv``: the MetaDrive backend as a gymnasium env, ``"torchrl_frm/CATMetaDrive-v0"``.

The same reset options, ``info`` keys and spaces as the highway backend's
[`CATHighwayEnv`][torchrl_frm.envs.highway.gym_env.CATHighwayEnv]; one env per process.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict

from torchrl_frm.envs.metadrive.torchrl_env import MetaDriveDrivingEnv
from torchrl_frm.envs.observation import OBS_DIM
from torchrl_frm.envs.specs import ACTION_DIM

RESET_OPTIONS = {"scenario_id", "adversarial", "target_ego_poses", "target_ego_valid"}


class CATMetaDriveEnv(gymnasium.Env):
    """A bank scenario with the ego on MetaDrive, in normal or adversarial mode.

    Args:
        config: [`MetaDriveDrivingEnv`][torchrl_frm.envs.metadrive.torchrl_env.MetaDriveDrivingEnv]
            config keys.
        render_mode: must be None (headless).

    ``reset(options=...)``: ``scenario_id`` (int), ``adversarial`` (bool), ``target_ego_poses`` /
    ``target_ego_valid`` (``[M, K, 3]`` / ``[M, K]``). ``info`` after every reset and step:
    ``crashed``, ``out_of_road``, ``arrived``, ``route_completion``, ``adversarial``,
    ``scenario_id``, ``speed`` [m/s] and ``ego_pose`` (x, y, heading).
    """

    metadata = {"render_modes": []}

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        if render_mode is not None:
            raise ValueError("the MetaDrive backend runs headless: render_mode must be None")
        self.env = MetaDriveDrivingEnv(config)
        self._closed = False
        self.observation_space = gymnasium.spaces.Box(0.0, 1.0, (OBS_DIM,), dtype=np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        """Start an episode (see the class docstring for ``options``)."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - RESET_OPTIONS
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}; known: {sorted(RESET_OPTIONS)}"
            )
        if seed is not None:
            self.env.set_seed(seed)
        request = TensorDict()
        if options.get("scenario_id") is not None:
            request["reset_scenario_id"] = torch.tensor([int(options["scenario_id"])])
        if options.get("adversarial") is not None:
            request["reset_adversarial"] = torch.tensor([int(bool(options["adversarial"]))])
        if "target_ego_poses" in options:
            poses = torch.as_tensor(np.asarray(options["target_ego_poses"]), dtype=torch.float64)
            valid = torch.as_tensor(np.asarray(options["target_ego_valid"]), dtype=torch.bool)
            if poses.ndim != 3 or poses.shape[-1] != 3 or valid.shape != poses.shape[:-1]:
                raise ValueError("target_ego_poses must be [M, K, 3] and target_ego_valid [M, K]")
            request["reset_ego_poses"], request["reset_ego_valid"] = poses, valid
        out = self.env.reset(request)
        return out["observation"].numpy(), self._info(out)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One 0.5 s decision."""
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (ACTION_DIM,) or not np.isfinite(action).all():
            raise ValueError(
                f"action must be 2 finite numbers [acceleration, steering], got {action!r}"
            )
        out = self.env.step(TensorDict(action=torch.from_numpy(action)))["next"]
        return (
            out["observation"].numpy(),
            float(out["reward"]),
            bool(out["terminated"]),
            bool(out["truncated"]),
            self._info(out),
        )

    def _info(self, out: TensorDict) -> dict:
        return {
            "crashed": bool(out["crashed"]),
            "out_of_road": bool(out["out_of_road"]),
            "arrived": bool(out["arrived"]),
            "route_completion": float(out["route_completion"]),
            "adversarial": bool(out["adversarial"]),
            "scenario_id": int(out["scenario_id"]),
            "speed": float(self.env.scene.traffic.state[0, 0, 3]),
            "ego_pose": out["ego_pose"].double().numpy(),
        }

    def close(self) -> None:
        """Close MetaDrive's engine (again: nothing)."""
        if not self._closed:
            self.env.close()
            self._closed = True
