"""The highway-env backend: a gymnasium env that runs one bank scenario on highway-env.

Registered as ``"torchrl_frm/CATHighway-v0"``. Physics, background traffic (IDM + MOBIL) and
collisions are highway-env's own; the scene, observation, reward and adversary are this package's
shared ones. Decisions at 2 Hz, simulation at 10 Hz; actions ``[acceleration, steering]`` in
[-1, 1], mapped by highway-env's ``ContinuousAction`` to +-5 m/s^2 and +-pi/12 rad
(`torchrl_frm.envs.specs.STEERING_RANGE`, the same in both backends).

``reset(options=...)`` accepts ``scenario_id`` (int), ``adversarial`` (bool) and
``target_ego_poses`` / ``target_ego_valid`` (``[M, K, 3]`` / ``[M, K]``: the ego trajectories to
generate the opponent against; default: this env's per-scenario memory).
"""

from torchrl_frm.envs.highway.gym_env import CATHighwayEnv
from torchrl_frm.envs.highway.torchrl_env import HighwayDrivingEnv
from torchrl_frm.envs.highway.traffic_view import highway_traffic
from torchrl_frm.envs.highway.vehicles import ReplayVehicle

__all__ = ["CATHighwayEnv", "HighwayDrivingEnv", "ReplayVehicle", "highway_traffic"]
