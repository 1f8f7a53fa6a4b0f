"""The MetaDrive backend: env checks, the ego on MetaDrive's physics, both traffic modes."""

import builtins

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import torchrl_frm.envs  # noqa: F401  (registers the gymnasium ids)
from torchrl_frm.envs import IDMLaneKeeper, make_driving_env, run_episodes
from torchrl_frm.envs.batched import FRAMES_PER_STEP
from torchrl_frm.envs.faults import SensorFaults
from torchrl_frm.envs.specs import ACCELERATION_RANGE, STEERING_RANGE
from torchrl_frm.envs.traffic import Traffic, simulate_frame

pytest.importorskip("metadrive")

from torchrl_frm.envs.metadrive import (  # noqa: E402
    MetaDriveCars,
    MetaDriveDrivingEnv,
    MetaDriveScene,
    record_background,
)
from torchrl_frm.envs.metadrive.engine import MAX_STEERING, _import_metadrive  # noqa: E402
from torchrl_frm.envs.metadrive.gym_env import CATMetaDriveEnv  # noqa: E402

INFO_KEYS = {"crashed", "out_of_road", "arrived", "route_completion", "adversarial", "scenario_id"}


def request(scenario_id: int, adversarial: bool) -> TensorDict:
    return TensorDict(
        reset_scenario_id=torch.tensor([scenario_id]),
        reset_adversarial=torch.tensor([int(adversarial)]),
    )


def actions(count: int) -> torch.Tensor:
    """A fixed, varied action sequence: throttle, brake, both steering directions."""
    k = torch.arange(count, dtype=torch.float32)
    return torch.stack([0.8 * torch.sin(k / 3), 0.05 * torch.sin(k)], -1)


def test_env_checks_torchrl_and_gymnasium():
    env = MetaDriveDrivingEnv({"scenario_ids": [400, 401]})
    try:
        check_env_specs(env)
        out = env.rollout(5)
        assert out["next", "observation"].shape == (5, 101)
        assert {"crashed", "route_completion", "scenario_id", "ego_pose"} <= set(out["next"].keys())
    finally:
        env.close()
    gym_env = gymnasium.make("torchrl_frm/CATMetaDrive-v0").unwrapped
    try:
        assert isinstance(gym_env, CATMetaDriveEnv)
        # gymnasium's close check makes a second env while this one is open: one engine only
        check_env(gym_env, skip_render_check=True, skip_close_check=True)
        obs, info = gym_env.reset(seed=1, options={"scenario_id": 420, "adversarial": True})
        assert obs.shape == (101,) and obs.dtype == np.float32 and INFO_KEYS <= set(info)
        assert info["scenario_id"] == 420 and info["adversarial"] is True
        with pytest.raises(ValueError, match="unknown reset options"):
            gym_env.reset(options={"scene": 1})
    finally:
        gym_env.close()
    gym_env.close()


def test_the_ego_drives_on_metadrive_physics():
    """The env's ego poses are those of MetaDrive's car fed the same commands, frame by frame."""
    env = MetaDriveDrivingEnv({"scenario_ids": [405]})
    commands = actions(8)
    try:
        out = env.reset(request(405, False))
        start = env.scene.traffic.state[0, 0].clone()
        poses = []
        for action in commands:
            out = env.step(out.set("action", action))["next"]
            poses.append(out["ego_pose"].double())
            assert not out["done"]  # a finished episode's car would be held
        kinematic = env.scene.traffic.state[0, 0, 3].item()
    finally:
        env.close()
    car = MetaDriveCars(1)
    try:
        car.place([0], [start.tolist()])
        expected = []
        for acceleration, steering in commands.tolist():
            command = (acceleration * ACCELERATION_RANGE, steering * STEERING_RANGE)
            for _ in range(FRAMES_PER_STEP):
                (state,) = car.step([0], [command])
            expected.append(torch.tensor(state[:3], dtype=torch.float64))
    finally:
        car.close()
    torch.testing.assert_close(torch.stack(poses), torch.stack(expected), atol=1e-4, rtol=0)
    assert kinematic == pytest.approx(state[3], abs=1e-9)
    assert torch.stack(poses)[:, 1].abs().max() > 0.05  # it steered


def test_steering_and_pedal_units():
    """A steering command is a wheel angle: the same fraction of MetaDrive's 40 degree lock."""
    cars = MetaDriveCars(4)
    try:
        cars.place([0, 1], [(100.0, 4.0, 0.0, 10.0)] * 2)
        cars.place([2, 3], [(100.0, 4.0, 0.0, 20.0)] * 2)
        commands = [(0.0, STEERING_RANGE), (0.0, -STEERING_RANGE), (-ACCELERATION_RANGE, 0), (0, 0)]
        for _ in range(10):
            left, right, braking, coasting = cars.step([0, 1, 2, 3], commands)
    finally:
        cars.close()
    (_, y_left, heading_left, _), (_, _, heading_right, _) = left, right
    braked, coasted = braking[3], coasting[3]
    assert heading_left > 0.1 and y_left > 4.0  # positive steering turns towards +y
    assert heading_right == pytest.approx(-heading_left, abs=0.02)
    assert braked < coasted < 20.0  # MetaDrive's car slows when coasting (rolling, drag)
    assert STEERING_RANGE / MAX_STEERING == pytest.approx(15 / 40)


def test_reactive_traffic_is_the_package_model():
    """Background vehicles move as the batched simulator moves them from the same state."""
    env = MetaDriveDrivingEnv({"scenario_ids": [410]})
    try:
        out = env.reset(request(410, False))
        out = env.step(out.set("action", torch.tensor([0.3, 0.0])))["next"]
        scene = env.scene
        before = {k: v.clone() if torch.is_tensor(v) else v for k, v in vars(scene.traffic).items()}
        scene._simulate_frame(scene.traffic)
        after = scene.traffic.state.clone()
    finally:
        env.close()
    model = Traffic(**before)
    simulate_frame(model, 0.1)
    background = model.present[0].clone()
    background[0] = False
    torch.testing.assert_close(after[0, background], model.state[0, background], rtol=0, atol=0)
    assert not torch.equal(after[0, 0], model.state[0, 0])  # the ego is MetaDrive's


def test_replayed_traffic_follows_its_log_and_the_opponent_its_plan():
    ids = [412]
    log = record_background(ids)[0]
    env = MetaDriveDrivingEnv({"scenario_ids": ids, "traffic": "replay"})
    try:
        out = env.reset(request(412, True))
        scene = env.scene
        opponent = scene.traffic.is_replay[0].clone()
        logged = scene.traffic.present[0] & ~opponent
        logged[0] = False
        plan = scene.traffic.plan[0].clone()
        for step in range(3):
            out = env.step(out.set("action", torch.tensor([0.0, 0.0])))["next"]
            frame = FRAMES_PER_STEP * (step + 1)
            state = scene.traffic.state[0]
            torch.testing.assert_close(state[logged], log[frame - 1, logged], rtol=0, atol=0)
            torch.testing.assert_close(state[opponent], plan[frame : frame + 1], rtol=0, atol=0)
        assert not scene.traffic.is_idm.any()
    finally:
        env.close()
    assert opponent.sum() == 1


def test_episodes_do_not_depend_on_the_batch_or_the_process():
    """One env at a time in this process, four at once in a worker: the same episodes."""
    keeper = IDMLaneKeeper().as_policy()
    ids = [400, 401, 402, 403]
    local = make_driving_env("metadrive", 1, scenario_ids=ids, parallel=False)
    worker = make_driving_env("metadrive", 4, scenario_ids=ids)  # beside the one in this process
    try:
        alone = run_episodes(local, keeper, ids, adversarial=True)
        batched = run_episodes(worker, keeper, ids, adversarial=True)
    finally:
        local.close()
        worker.close()
    assert batched.scenario_ids.tolist() == ids
    assert torch.equal(batched.crashed, alone.crashed)
    assert torch.equal(batched.ego_valid, alone.ego_valid)
    assert torch.equal(batched.ego_poses, alone.ego_poses)


def test_bad_input_and_a_second_engine():
    with pytest.raises(ValueError, match="traffic must be one of"):
        MetaDriveScene(traffic="logs")
    with pytest.raises(ValueError, match="MetaDrive-backend option"):
        make_driving_env("batched", 1, traffic="replay")
    with pytest.raises(ValueError, match="runs on the CPU"):
        make_driving_env("metadrive", 1, device="cuda")
    with pytest.raises(ValueError, match="unknown scenario id 900"):
        make_driving_env("metadrive", 2, scenario_ids=[900])  # raised in the worker, re-raised
    with pytest.raises(ValueError, match="unknown config keys"):
        MetaDriveDrivingEnv({"lanes": 3})
    with pytest.raises(ValueError, match="render_mode"):
        CATMetaDriveEnv(render_mode="human")
    car = MetaDriveCars(1)
    try:
        with pytest.raises(RuntimeError, match="already open"):
            MetaDriveCars(1)
    finally:
        car.close()
    MetaDriveCars(1).close()  # closed engines free the process's one slot


def test_missing_extra_names_it(monkeypatch):
    real_import = builtins.__import__

    def no_metadrive(name, *args, **kwargs):
        if name.startswith("metadrive"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_metadrive)
    with pytest.raises(ImportError, match=r"metadrive extra: pip install .*\[metadrive\]"):
        _import_metadrive()
    with pytest.raises(ImportError, match="metadrive extra"):
        make_driving_env("metadrive", 1)


def test_rollouts_with_resets_and_faults_are_reproducible():
    """Auto-resets in both traffic modes, an engine closed and opened again: the same rollout."""
    keeper = IDMLaneKeeper().as_policy()
    kwargs = {"adversarial_probability": 0.5, "terminate_on_crash": True, "parallel": False}

    def rollout(**extra):
        env = make_driving_env("metadrive", 4, scenario_ids=range(400, 420), **kwargs, **extra)
        try:
            env.set_seed(0)
            return env.rollout(30, keeper, break_when_any_done=False)
        finally:
            env.close()

    plain = rollout()
    assert plain["next", "done"].any() and plain["adversarial"].any()
    assert not plain["adversarial"].all()
    assert (plain == rollout(faults=SensorFaults())).all()  # severity 0: no faults, bit for bit
    dropped = rollout(faults=SensorFaults(lidar_dropout=0.5))
    assert not (plain["observation"] == dropped["observation"]).all()
