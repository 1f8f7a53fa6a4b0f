"""Parity of the batched simulator with highway-env itself (float64, same scenes, same actions)."""

import numpy as np
import pytest
import torch
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from tensordict import TensorDict

from torchrl_frm.envs.batched import BatchedDrivingEnv
from torchrl_frm.envs.highway import CATHighwayEnv, highway_traffic
from torchrl_frm.envs.scripted import IDMLaneKeeper


def paired(scenario_id, adversarial, config=None):
    gym_env = CATHighwayEnv(config)
    obs, _ = gym_env.reset(options={"scenario_id": scenario_id, "adversarial": adversarial})
    batched = BatchedDrivingEnv(1, dtype=torch.float64, **(config or {}))
    request = TensorDict(
        reset_scenario_id=torch.tensor([[scenario_id]]),
        reset_adversarial=torch.tensor([[int(adversarial)]]),
        batch_size=[1],
    )
    batched.reset(request)
    return gym_env, batched, obs


def step_both(gym_env, batched, action):
    obs, reward, terminated, truncated, info = gym_env.step(action)
    out = batched.step(
        TensorDict(action=torch.as_tensor(action[None], dtype=torch.float32), batch_size=[1])
    )["next"]
    return (obs, reward, terminated, truncated, info), out


def test_imported_scene_equals_the_batched_scene():
    gym_env, batched, _ = paired(412, True)
    imported = highway_traffic(gym_env)
    for name in (
        "state",
        "present",
        "is_idm",
        "is_replay",
        "target_speed",
        "lane",
        "target_lane",
        "timer",
        "lanes",
    ):
        assert torch.equal(getattr(imported, name), getattr(batched.traffic, name)), name
    torch.testing.assert_close(imported.plan, batched.traffic.plan, rtol=0, atol=1e-9)


def test_ego_kinematics_match_under_the_same_actions():
    gym_env, batched, _ = paired(410, False)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(40):
        action = np.array([rng.uniform(-1, 1), rng.uniform(-0.15, 0.15)], dtype=np.float32)
        (_, _, terminated, truncated, info), out = step_both(gym_env, batched, action)
        worst = max(worst, np.abs(info["ego_pose"] - batched.traffic.state[0, 0, :3].numpy()).max())
        assert bool(out["done"]) == (terminated or truncated)
        if terminated or truncated:
            break
    assert worst < 1e-4  # measured: ~1e-12 m


def test_single_lane_idm_following_matches_over_10_s():
    gym_env = CATHighwayEnv()
    gym_env.reset(options={"scenario_id": 0, "adversarial": False})
    road = Road(
        network=RoadNetwork.straight_road_network(1, length=3000.0), np_random=gym_env.np_random
    )
    ego = gym_env.action_type.vehicle_class(road, [150.0, 0.0], 0.0, 25.0)
    road.vehicles.append(ego)
    for x, speed, target in (
        (200.0, 20.0, 22.0),
        (120.0, 27.0, 30.0),
        (90.0, 25.0, 30.0),
        (60.0, 28.0, 30.0),
    ):
        road.vehicles.append(IDMVehicle(road, [x, 0.0], 0.0, speed, target_speed=target))
    gym_env.road, gym_env.controlled_vehicles = road, [ego]
    batched = BatchedDrivingEnv(1, dtype=torch.float64)
    batched.reset()
    batched.traffic = highway_traffic(gym_env)
    worst = 0.0
    for k in range(20):  # 10 s: the ego brakes, then speeds up; the platoon reacts
        action = np.array([-0.4 if k < 8 else 0.3, 0.0], dtype=np.float32)
        step_both(gym_env, batched, action)
        states = highway_traffic(gym_env).state
        worst = max(
            worst, (states[0, :5, :2] - batched.traffic.state[0, :5, :2]).abs().max().item()
        )
    assert worst < 1e-6  # measured: ~1e-13 m
    assert batched.traffic.state[0, 2, 3] < 25.0  # the follower did react


@pytest.mark.slow
def test_scenes_with_lane_changes_and_adversary_track_highway_env():
    """Every vehicle, every step, scripted ego, 10 test scenes x 2 modes.

    Measured (ids 400-439): 77 of 80 episodes agree to < 1e-6 m throughout; three drift apart
    only after three-vehicle pile-ups (float64 round-off amplified by the crash dynamics). The
    suite checks the first 10 scenes (half the time of 20): at most those three drift there.
    """
    keeper = IDMLaneKeeper()
    exact, worst_all = 0, 0.0
    for scenario_id in range(400, 410):
        for adversarial in (False, True):
            gym_env, batched, obs = paired(scenario_id, adversarial)
            worst = 0.0
            for _ in range(45):
                action = keeper(torch.as_tensor(obs)).numpy()
                (obs, _, terminated, truncated, info), out = step_both(gym_env, batched, action)
                states = highway_traffic(gym_env).state
                worst = max(
                    worst, (states[0, :, :2] - batched.traffic.state[0, :, :2]).abs().max().item()
                )
                assert bool(info["crashed"]) == bool(out["crashed"])
                if terminated or truncated:
                    break
            exact += worst < 1e-6
            worst_all = max(worst_all, worst)
    assert exact >= 17 and worst_all < 0.05


def test_collision_precheck_pairs_equal_the_dense_all_pairs_check():
    """The sorted-window search finds exactly highway-env's pre-check pairs.

    Those are i < j with centre distance <= diagonal + speed_i dt; the scene has clusters of
    touching vehicles, reversing ones and empty slots.
    """
    from torchrl_frm.envs.geometry import VEHICLE_DIAGONAL
    from torchrl_frm.envs.traffic import precheck_pairs

    env = BatchedDrivingEnv(64, dtype=torch.float64)
    env.reset()
    traffic = env.traffic
    generator = torch.Generator().manual_seed(0)
    shape = traffic.present.shape
    x = torch.rand(shape, generator=generator, dtype=torch.float64) * 60  # dense: many pairs
    x[:8, :9] = 30 + torch.rand(8, 9, generator=generator, dtype=torch.float64)  # 9-car clusters
    y = torch.randint(0, 4, shape, generator=generator).double() * 4.0
    speed = torch.rand(shape, generator=generator, dtype=torch.float64) * 50 - 10
    speed[:4] = -80.0  # reach < 0: no pair passes
    traffic.state = torch.stack([x, y, torch.zeros_like(x), speed], -1)
    traffic.present = torch.rand(shape, generator=generator) < 0.8
    dt = 0.1
    pairs = precheck_pairs(traffic, dt)
    b, i, j = pairs.env, pairs.first, pairs.second
    found = {(int(p), int(q), int(r)) for p, q, r in zip(b, i, j, strict=True)}
    assert len(found) == len(b)  # no pair twice
    distance = (traffic.state[:, None, :, :2] - traffic.state[:, :, None, :2]).norm(dim=-1)
    reach = VEHICLE_DIAGONAL + speed.unsqueeze(-1) * dt
    dense = (
        (distance <= reach)
        & traffic.present.unsqueeze(2)
        & traffic.present.unsqueeze(1)
        & torch.ones(shape[1], shape[1], dtype=torch.bool).triu(diagonal=1)
    )
    expected = {tuple(map(int, pair)) for pair in dense.nonzero()}
    assert found == expected and len(expected) > 300
    assert not any(pair[0] < 4 for pair in found)
    every = precheck_pairs(traffic, dt, dense=True)  # the GPU path: every pair, masked
    rows, column = every.passed.nonzero(as_tuple=True)
    masked = {
        (int(p), int(every.first[0, c]), int(every.second[0, c]))
        for p, c in zip(rows, column, strict=True)
    }
    assert masked == expected


def _clone(traffic):
    from dataclasses import fields

    from torchrl_frm.envs.traffic import Traffic

    return Traffic(**{f.name: getattr(traffic, f.name).clone() for f in fields(traffic)})


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dense_frames_equal_compacted_frames_bit_for_bit(dtype):
    """The GPU path (no data-dependent shapes) simulates the same bits as the compacted one.

    64 envs, half adversarial, 40 s of traffic with lane changes, replayed opponents, crashes and
    impacts; the ego brakes hard and steers so that it is hit and rammed.
    """
    from dataclasses import fields

    from torchrl_frm.envs.adversary import SIM_DT
    from torchrl_frm.envs.traffic import simulate_frame

    env = BatchedDrivingEnv(64, dtype=dtype)
    request = TensorDict(
        reset_scenario_id=torch.arange(64).unsqueeze(-1),
        reset_adversarial=(torch.arange(64) % 2).unsqueeze(-1),
        batch_size=[64],
    )
    env.reset(request)
    compacted, dense = _clone(env.traffic), _clone(env.traffic)
    generator = torch.Generator().manual_seed(1)
    impacts = crashes = changes = 0
    for frame in range(400):
        if frame % 5 == 0:  # a new ego action every decision step, as the env applies them
            ego = torch.rand(64, 2, generator=generator, dtype=dtype) * torch.tensor(
                [10.0, 0.6], dtype=dtype
            ) - torch.tensor([7.0, 0.3], dtype=dtype)
            for traffic in (compacted, dense):
                traffic.action = torch.cat([ego.unsqueeze(1), traffic.action[:, 1:]], 1)
        simulate_frame(compacted, SIM_DT)
        simulate_frame(dense, SIM_DT, dense=True)
        for field in fields(compacted):
            got, want = getattr(dense, field.name), getattr(compacted, field.name)
            assert torch.equal(got, want), (frame, field.name)
        impacts += int(compacted.has_impact.sum())
        changes += int((compacted.lane != compacted.target_lane).sum())
    crashes = int(compacted.crashed.sum())
    assert impacts > 0 and crashes > 5 and changes > 50
