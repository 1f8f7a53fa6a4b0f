"""The TorchRL specs and reset keys shared by both driving backends.

Step outputs (and reset outputs) carry, besides ``observation`` [101] in [0, 1]: ``crashed``,
``out_of_road``, ``arrived``, ``adversarial`` (bool [1]), ``route_completion`` (float [1] in
[0, 1]), ``scenario_id`` (int64 [1]) and ``ego_pose`` (float [3], x, y [m], heading [rad]).

A reset tensordict may carry requests (absent: the env chooses by its config):
``reset_scenario_id`` (int64 [1], -1 = choose), ``reset_adversarial`` (int64 [1]: 1 adversarial,
0 normal, -1 choose), ``reset_ego_poses`` / ``reset_ego_valid`` (``[M, K, 3]`` / ``[M, K]``: the
ego trajectories to generate the opponent against, used by CAT's evaluation protocol).
"""

from __future__ import annotations

import math

import torch
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded

from torchrl_frm.envs.observation import OBS_DIM

INFO_KEYS = (
    "crashed",
    "out_of_road",
    "arrived",
    "adversarial",
    "route_completion",
    "scenario_id",
    "ego_pose",
)
RESET_KEYS = ("reset_scenario_id", "reset_adversarial", "reset_ego_poses", "reset_ego_valid")
ACTION_DIM = 2
ACCELERATION_RANGE = 5.0
"""m/s^2 per unit of the acceleration action (highway-env's ``ContinuousAction`` default)."""
STEERING_RANGE = math.pi / 12
"""rad per unit of the steering action: a third of highway-env's default pi/4, because each
action is held for a 0.5 s decision (at 25 m/s, full pi/4 lock held that long turns the car by
~1 rad); with pi/4, TD3 from random exploration left the road in 82% of test episodes after 20k
frames and learned to stop, with pi/12 it learned to keep its lane (README, recipe section)."""


def set_driving_specs(env, batch_size: torch.Size, device: torch.device) -> None:
    """Give ``env`` the driving observation / action / reward / done specs for ``batch_size``."""
    shape = tuple(batch_size)

    def flag() -> Binary:
        return Binary(n=1, shape=(*shape, 1), dtype=torch.bool, device=device)

    env.observation_spec = Composite(
        observation=Bounded(0.0, 1.0, (*shape, OBS_DIM), dtype=torch.float32, device=device),
        crashed=flag(),
        out_of_road=flag(),
        arrived=flag(),
        adversarial=flag(),
        route_completion=Bounded(0.0, 1.0, (*shape, 1), dtype=torch.float32, device=device),
        scenario_id=Unbounded((*shape, 1), dtype=torch.int64, device=device),
        ego_pose=Unbounded((*shape, 3), dtype=torch.float32, device=device),
        shape=shape,
        device=device,
    )
    env.action_spec = Bounded(-1.0, 1.0, (*shape, ACTION_DIM), dtype=torch.float32, device=device)
    env.reward_spec = Unbounded((*shape, 1), dtype=torch.float32, device=device)
    env.done_spec = Composite(
        done=Categorical(2, (*shape, 1), dtype=torch.bool, device=device),
        terminated=Categorical(2, (*shape, 1), dtype=torch.bool, device=device),
        truncated=Categorical(2, (*shape, 1), dtype=torch.bool, device=device),
        shape=shape,
        device=device,
    )
