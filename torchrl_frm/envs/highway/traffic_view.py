"""A highway-env scene read into the batched simulator's `Traffic` (the parity tests)."""

from __future__ import annotations

import numpy as np
import torch
from highway_env.vehicle.behavior import IDMVehicle

from torchrl_frm.envs.highway.gym_env import CATHighwayEnv
from torchrl_frm.envs.highway.vehicles import ReplayVehicle
from torchrl_frm.envs.traffic import Traffic


def highway_traffic(env: CATHighwayEnv, dtype: torch.dtype = torch.float64) -> Traffic:
    """Read a highway-env scene into the batched simulator's `Traffic` (one env).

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
