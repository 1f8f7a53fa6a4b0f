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
