"""torchrl_frm.envs.dynamics: the batched backend's MetaDrive-calibrated ego."""

import json
from dataclasses import fields, replace
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_frm.envs import make_driving_env
from torchrl_frm.envs.adversary import SIM_DT
from torchrl_frm.envs.batched import BatchedDrivingEnv
from torchrl_frm.envs.dynamics import (
    METADRIVE_ACCELERATION,
    METADRIVE_YAW_LAG,
    METADRIVE_YAW_RATE,
    PEDALS,
    YAW_SPEEDS,
    YAW_STEERS,
    EgoDynamics,
)
from torchrl_frm.envs.specs import ACCELERATION_RANGE, STEERING_RANGE
from torchrl_frm.envs.traffic import Traffic, move

RECORD = Path(__file__).resolve().parents[2] / "results" / "benchmarks" / "dynamics_fit.json"


def test_the_tables_are_the_committed_measurement():
    rows = json.loads(RECORD.read_text())["grid"]
    for r in rows:
        if r["kind"] == "yaw":
            value = METADRIVE_YAW_RATE[YAW_SPEEDS.index(r["speed"])][YAW_STEERS.index(r["steer"])]
            assert value == pytest.approx(r["metadrive"], abs=1e-4)
        elif r["speed"] >= 10:  # at 5 m/s full braking stops the car within the 0.5 s
            assert METADRIVE_ACCELERATION[PEDALS.index(r["pedal"])] == pytest.approx(
                r["metadrive"], abs=2e-4
            )


def test_the_lookup_is_its_table_on_the_grid_linear_between_odd_in_steering_and_still_at_rest():
    ego = EgoDynamics.metadrive()
    speed = torch.tensor([20.0, 20.0, 17.5, 0.0, 40.0])
    steer = torch.tensor([0.5, -0.5, 0.5, 1.0, 0.25])
    rate = ego.yaw_rate(speed, steer)
    table = METADRIVE_YAW_RATE
    between = (table[4][2] + table[3][2]) / 2  # 17.5 m/s: halfway between 15 and 20
    expected = [table[4][2], -table[4][2], between, 0.0, table[6][1]]  # 40 m/s: clamped at 30
    torch.testing.assert_close(rate, torch.tensor(expected), rtol=0, atol=1e-6)
    pedal = torch.tensor([1.0, -0.75, 0.0, 2.0], dtype=torch.float64)
    accel = ego.acceleration(pedal)
    middle = (METADRIVE_ACCELERATION[0] + METADRIVE_ACCELERATION[1]) / 2
    expected = [METADRIVE_ACCELERATION[-1], middle, METADRIVE_ACCELERATION[3], 2.7977]
    torch.testing.assert_close(accel, torch.tensor(expected, dtype=torch.float64))


def _action_td(env, action):
    return TensorDict({"action": torch.tensor([action] * env.num_envs)}, env.batch_size)


def _copy(traffic: Traffic) -> Traffic:
    return replace(traffic, **{f.name: getattr(traffic, f.name).clone() for f in fields(traffic)})


def test_a_frame_moves_the_ego_by_the_lookup_and_every_other_vehicle_as_before():
    env = BatchedDrivingEnv(4, scenario_ids=[400, 401, 402, 403])
    env.set_seed(0)
    env.reset()
    ego = EgoDynamics.metadrive()
    env.traffic.action[:, 0] = torch.tensor([-0.5 * ACCELERATION_RANGE, 0.5 * STEERING_RANGE])
    bicycle, calibrated = _copy(env.traffic), _copy(env.traffic)
    move(bicycle, SIM_DT)
    move(calibrated, SIM_DT, ego)
    others = env.traffic.present[:, 1:]
    assert torch.equal(calibrated.state[:, 1:][others], bicycle.state[:, 1:][others])
    x, y, heading, speed = env.traffic.state[:, 0].unbind(-1)
    rate = ego.yaw_rate(speed, torch.full_like(speed, 0.5))
    expected = torch.stack(
        [
            x + speed * torch.cos(heading) * SIM_DT,
            y + speed * torch.sin(heading) * SIM_DT,
            heading + rate * SIM_DT,
            speed + ego.acceleration(torch.full_like(speed, -0.5)) * SIM_DT,
        ],
        -1,
    )
    torch.testing.assert_close(calibrated.state[:, 0], expected)
    assert not torch.allclose(bicycle.state[:, 0], expected)


def test_a_calibrated_env_steps_and_the_default_is_the_bicycle_bit_for_bit():
    runs = {}
    for dynamics in ("kinematic", "metadrive", None):
        kwargs = {} if dynamics is None else {"dynamics": dynamics}
        env = BatchedDrivingEnv(4, scenario_ids=[400, 401, 402, 403], **kwargs)
        env.set_seed(0)
        env.reset()
        for _ in range(5):
            out = env.step(_action_td(env, [0.3, 0.4]))
        runs[dynamics] = out["next", "observation"]
    assert torch.equal(runs[None], runs["kinematic"])
    assert not torch.equal(runs["metadrive"], runs["kinematic"])
    assert torch.isfinite(runs["metadrive"]).all()


def test_unknown_dynamics_and_other_backends_are_refused():
    with pytest.raises(ValueError, match="dynamics must be one of"):
        BatchedDrivingEnv(2, dynamics="bicycle")
    with pytest.raises(ValueError, match="dynamics='metadrive' is a batched-backend option"):
        make_driving_env("highway", 1, dynamics="metadrive")


def test_random_vehicles_stay_in_their_ranges_repeat_per_seed_and_change_per_episode():
    from torchrl_frm.envs.dynamics import VEHICLE_RANGES

    def factors(seed, resets=1, rows=None):
        env = BatchedDrivingEnv(6, dynamics="metadrive_random")
        env.set_seed(seed)
        env.reset()
        first = env.ego_dynamics.factors.clone()
        for _ in range(resets - 1):
            mask = torch.zeros(6, dtype=torch.bool)
            mask[rows] = True
            env.reset(TensorDict({"_reset": mask.unsqueeze(-1)}, [6]))
        return first, env.ego_dynamics.factors, env

    first, _, env = factors(0)
    low, high = (
        torch.tensor(b, dtype=first.dtype) for b in zip(*VEHICLE_RANGES.values(), strict=True)
    )
    assert ((first >= low) & (first <= high)).all() and first.std(0).min() > 0
    assert torch.equal(factors(0)[0], first) and not torch.equal(factors(1)[0], first)
    _, after, env = factors(0, resets=2, rows=[1, 4])
    changed = (after != first).any(-1)
    assert changed.tolist() == [False, True, False, False, True, False]  # the reset rows only
    state = env.draw_state()
    other = BatchedDrivingEnv(6, dynamics="metadrive_random")
    other.set_seed(5)
    other.reset()
    other.set_draw_state(state)
    env.reset()
    other.reset()
    assert torch.equal(env.ego_dynamics.factors, other.ego_dynamics.factors)  # a resume's draws
    scenes = {d: BatchedDrivingEnv(6, dynamics=d) for d in ("metadrive", "metadrive_random")}
    for each in scenes.values():
        each.set_seed(0)
    ids = [each.reset()["scenario_id"] for each in scenes.values()]
    assert torch.equal(*ids)  # the factors draw from a stream of their own


def test_a_random_vehicles_factors_scale_its_turn_and_its_pedals():
    ego = EgoDynamics.metadrive()
    plain, scaled = ego, ego.with_factors(torch.tensor([[1.25, 0.8, 0.5, 2.0]]))
    speed, steer = torch.tensor([10.0]), torch.tensor([0.4])
    assert scaled.yaw_rate(speed, steer) == pytest.approx(
        0.8 * plain.yaw_rate(speed, 0.5 * torch.ones(1)).item()
    )
    coast = plain.acceleration(torch.tensor([0.0]))
    throttle, brake = (plain.acceleration(torch.tensor([p])) for p in (0.5, -0.5))
    assert scaled.acceleration(torch.tensor([0.5])) == pytest.approx(
        (coast + 0.5 * (throttle - coast)).item()
    )
    assert scaled.acceleration(torch.tensor([-0.5])) == pytest.approx(
        (coast + 2.0 * (brake - coast)).item()
    )
    assert scaled.acceleration(torch.tensor([0.0])) == pytest.approx(coast.item())


def test_the_lagged_ego_closes_its_share_of_the_gap_each_frame_one_frame_late():
    lag = METADRIVE_YAW_LAG
    ego = EgoDynamics.metadrive(lag)
    speed = torch.full((3,), 20.0, dtype=torch.float64)
    steer = torch.tensor([0.5, -0.25, 1.0], dtype=torch.float64)
    target = ego.yaw_rate(speed, steer)
    memory = torch.zeros(3, 2, dtype=torch.float64)
    for frame in range(1, 8):  # held steering from straight: r_k = L (1 - (1 - lag)^(k - 1))
        rate, memory = ego.lagged_yaw_rate(speed, steer, memory)
        torch.testing.assert_close(rate, target * (1 - (1 - lag) ** (frame - 1)))
    rate, _ = EgoDynamics.metadrive().lagged_yaw_rate(speed, steer, torch.zeros(3, 2))
    assert torch.equal(rate, target)  # without the transient: the lookup at once
    with pytest.raises(ValueError, match="yaw_lag must be in"):
        EgoDynamics.metadrive(0.0)


def test_a_lagged_env_turns_one_frame_late_and_starts_every_episode_straight():
    env = BatchedDrivingEnv(
        2, scenario_ids=[400, 401], dynamics="metadrive_lag", dtype=torch.float64
    )
    env.set_seed(0)
    env.reset()
    heading, speed = env.traffic.state[:, 0, 2:].clone().unbind(-1)
    env.traffic.action[:, 0] = torch.tensor([0.0, 0.5 * STEERING_RANGE])
    move(env.traffic, SIM_DT, env.ego_dynamics)
    assert torch.equal(env.traffic.state[:, 0, 2], heading)  # the lookup read one frame late
    move(env.traffic, SIM_DT, env.ego_dynamics)
    late = env.ego_dynamics.yaw_rate(speed, torch.full_like(speed, 0.5))  # the first frame's
    turned = env.traffic.state[:, 0, 2] - heading
    torch.testing.assert_close(turned, METADRIVE_YAW_LAG * late * SIM_DT)
    for _ in range(3):
        env.step(_action_td(env, [0.0, 0.5]))
    kept = env.traffic.ego_yaw[1].clone()
    assert env.traffic.ego_yaw.abs().min() > 0
    env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, env.batch_size))
    assert not env.traffic.ego_yaw[0].any() and torch.equal(env.traffic.ego_yaw[1], kept)
