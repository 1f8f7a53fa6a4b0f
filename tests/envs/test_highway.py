import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

import torchrl_frm.envs  # noqa: F401  (registers the gymnasium id)
from torchrl_frm.envs.highway import CATHighwayEnv, HighwayDrivingEnv
from torchrl_frm.envs.scripted import IDMLaneKeeper

INFO_KEYS = {"crashed", "out_of_road", "arrived", "route_completion", "adversarial", "scenario_id"}


def drive(env, policy, options, max_steps=60):
    obs, info = env.reset(seed=0, options=options)
    trace = [(obs, info)]
    for _ in range(max_steps):
        action = policy(torch.as_tensor(obs)).numpy()
        obs, reward, terminated, truncated, info = env.step(action)
        trace.append((obs, info, reward, terminated, truncated))
        if terminated or truncated:
            break
    return trace


def test_gymnasium_make_and_env_checker():
    env = gymnasium.make("torchrl_frm/CATHighway-v0")
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == (101,) and obs.dtype == np.float32
    assert INFO_KEYS <= set(info)
    assert env.action_space.shape == (2,)


@pytest.mark.slow
def test_same_scenario_same_episode():
    keeper = IDMLaneKeeper()
    a = drive(CATHighwayEnv(), keeper, {"scenario_id": 410, "adversarial": True})
    b = drive(CATHighwayEnv(), keeper, {"scenario_id": 410, "adversarial": True})
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x[0], y[0])
    c = drive(CATHighwayEnv(), keeper, {"scenario_id": 411, "adversarial": True})
    assert not np.array_equal(a[0][0], c[0][0])


def test_observations_in_bounds_and_route_completion_rules():
    env = CATHighwayEnv({"terminate_on_crash": True})
    rng = np.random.default_rng(0)
    keeper = IDMLaneKeeper()
    for scenario_id in (400, 401, 402, 403):
        for policy in (keeper, lambda obs: torch.as_tensor(rng.uniform(-1, 1, 2))):
            trace = drive(env, policy, {"scenario_id": scenario_id, "adversarial": False})
            for obs, info, *_ in trace:
                assert obs.shape == (101,) and (obs >= 0).all() and (obs <= 1).all()
                assert 0.0 <= info["route_completion"] <= 1.0
                assert info["scenario_id"] == scenario_id and info["adversarial"] is False
            *_, info, _, terminated, truncated = trace[-1]
            if info["arrived"]:
                assert info["route_completion"] == 1.0 and terminated
            else:
                assert info["route_completion"] < 1.0
    # The keeper arrives in normal traffic.
    trace = drive(env, keeper, {"scenario_id": 400, "adversarial": False})
    assert trace[-1][1]["arrived"] and trace[-1][2] > 10.0  # arrival bonus


def test_time_limit_truncates():
    env = CATHighwayEnv()
    crawler = IDMLaneKeeper(target_speed=6.0)  # too slow for the 15 m/s budget
    trace = drive(env, crawler, {"scenario_id": 400, "adversarial": False})
    *_, info, _, terminated, truncated = trace[-1]
    assert truncated and not terminated and not info["arrived"]
    assert env.time == pytest.approx(env.scenario.time_budget)


def test_crash_ends_the_episode_only_when_configured():
    keeper = IDMLaneKeeper()
    ends = {}
    for flag in (True, False):
        env = CATHighwayEnv({"terminate_on_crash": flag})
        trace = drive(env, keeper, {"scenario_id": 403, "adversarial": True})
        crash_step = next(i for i, step in enumerate(trace) if step[1]["crashed"])
        ends[flag] = (crash_step, len(trace) - 1, trace[crash_step][2])
    assert ends[True][0] == ends[True][1]  # terminated on the crash step
    assert ends[False][1] > ends[False][0]  # kept going
    assert ends[True][2] < 0  # crash penalty


@pytest.mark.parametrize(
    ("config", "match"),
    [
        ({"scenario_order": "shuffled"}, "scenario_order"),
        ({"adversarial_probability": 1.5}, "adversarial_probability"),
        ({"scenario_ids": [1, 500]}, "unknown scenario id 500"),
        ({"scenario_ids": []}, "empty"),
        ({"policy_frequency": 5}, "frequency"),
        ({"reward": {"speed": 1.0}}, "unknown reward terms"),
        ({"lanes_count": 3}, "unknown config keys"),
    ],
)
def test_bad_config_raises(config, match):
    with pytest.raises(ValueError, match=match):
        CATHighwayEnv(config)


def test_bad_reset_and_action_raise():
    env = CATHighwayEnv()
    with pytest.raises(ValueError, match="unknown scenario id 999"):
        env.reset(options={"scenario_id": 999})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"scenario": 3})
    env.reset()
    with pytest.raises(ValueError, match="action must be 2 finite"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="action must be 2 finite"):
        env.step(np.array([np.nan, 0.0]))


def test_memory_records_executed_trajectories():
    env = CATHighwayEnv()
    trace = drive(env, IDMLaneKeeper(), {"scenario_id": 405, "adversarial": False})
    poses, valid = env.memory.get(torch.tensor([405]))
    assert valid[0].any(-1).sum() == 2  # reference seed + this episode
    newest = poses[0, 1][valid[0, 1]]
    # the memory holds float32 poses: compare with the float32 rounding of highway-env's pose
    expected = np.asarray(trace[-1][1]["ego_pose"], dtype=np.float32)
    np.testing.assert_allclose(newest[-1].numpy(), expected, rtol=0, atol=1e-6)
    assert len(newest) == len(trace) - 1


def test_torchrl_env_specs_and_reset_requests():
    env = HighwayDrivingEnv({"scenario_ids": [7, 8]})
    check_env_specs(env)
    from tensordict import TensorDict

    td = env.reset(
        TensorDict(reset_scenario_id=torch.tensor([412]), reset_adversarial=torch.tensor([1]))
    )
    assert td["scenario_id"].item() == 412 and td["adversarial"].item()
    td = env.reset()
    assert td["scenario_id"].item() in (7, 8) and not td["adversarial"].item()
    env.set_adversarial_probability(1.0)
    assert env.reset()["adversarial"].item()
