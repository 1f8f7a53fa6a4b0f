"""torchrl_frm.envs.faults: sensor faults on what the car perceives."""

import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_frm.envs.factory import make_driving_env
from torchrl_frm.envs.faults import (
    DECISION_FRAMES,
    FAULTS,
    FaultySensors,
    SensorFaults,
    fault,
)
from torchrl_frm.envs.observation import (
    LIDAR_RANGE,
    OBSERVATION_LAYOUT,
    SPEED_SCALE,
    observe,
)
from torchrl_frm.envs.scripted import IDMLaneKeeper

LIDAR = OBSERVATION_LAYOUT["lidar"]
NEAREST = OBSERVATION_LAYOUT["nearest_vehicles"]
EVERY_FAULT = SensorFaults(
    lidar_dropout=0.3,
    lidar_noise=1.0,
    miss_probability=0.3,
    miss_duration=3,
    position_noise=1.0,
    speed_noise=1.0,
    latency=0.7,
    speed_bias=2.0,
    heading_noise=0.05,
)


@pytest.fixture(scope="module")
def keeper():
    return IDMLaneKeeper().as_policy()


def world(batch: int = 256, vehicles: int = 6, seed: int = 0) -> dict:
    """``observe``'s arguments: an ego at 20 m/s in lane 1 of 3, ``vehicles`` others around it."""
    g = torch.Generator().manual_seed(seed)
    dtype = torch.float64
    ego = torch.tensor([100.0, 4.0, 0.0, 20.0], dtype=dtype).expand(batch, 4).clone()
    others = torch.stack(
        [
            100 + 60 * torch.rand(batch, vehicles, generator=g, dtype=dtype) - 30,
            4.0 * torch.randint(0, 3, (batch, vehicles), generator=g).to(dtype),
            torch.zeros(batch, vehicles, dtype=dtype),
            15 + 10 * torch.rand(batch, vehicles, generator=g, dtype=dtype),
        ],
        -1,
    )
    ones = torch.ones(batch, dtype=dtype)
    return {
        "ego": ego,
        "last_action": torch.zeros(batch, 2, dtype=dtype),
        "others": others,
        "present": torch.ones(batch, vehicles, dtype=torch.bool),
        "lanes": torch.full((batch,), 3),
        "start_x": 50 * ones,
        "route_length": 300 * ones,
        "time": 5 * ones,
        "time_budget": 30 * ones,
    }


def rollout(env, policy, steps: int = 30, seed: int = 0):
    env.set_seed(seed)
    return env.rollout(steps, policy, break_when_any_done=False)


@pytest.mark.parametrize("backend", ["batched", "highway"])
def test_severity_zero_is_the_unfaulted_env_bit_for_bit(keeper, backend):
    kwargs = {"adversarial_probability": 0.5, "terminate_on_crash": True}
    width, steps = (6, 40) if backend == "batched" else (1, 12)
    plain = rollout(make_driving_env(backend, width, **kwargs), keeper, steps)
    zero = make_driving_env(backend, width, faults=SensorFaults(), **kwargs)
    assert getattr(zero, "sensors", None) is None  # no fault: the env's own observe
    faulty = rollout(zero, keeper, steps)
    assert (plain == faulty).all()
    if backend == "batched":  # resets and both traffic modes were driven through
        assert plain["next", "done"].any() and plain["adversarial"].any()
        assert not plain["adversarial"].all()


def test_a_row_at_severity_zero_drives_as_the_unfaulted_env(keeper):
    per_env = SensorFaults(lidar_dropout=[0.0, 0.5], miss_probability=[0.0, 0.5], latency=[0, 0.5])
    plain = rollout(make_driving_env("batched", 2), keeper)
    faulty = rollout(make_driving_env("batched", 2, faults=per_env), keeper)
    assert (plain[0] == faulty[0]).all()
    assert not (plain[1]["observation"] == faulty[1]["observation"]).all()


def test_faults_are_seeded_and_the_env_specs_hold(keeper):
    env = make_driving_env("batched", 4, faults=EVERY_FAULT)
    check_env_specs(env)
    first, again = rollout(env, keeper, 12, seed=3), rollout(env, keeper, 12, seed=3)
    other = rollout(env, keeper, 12, seed=4)
    assert (first == again).all()
    assert not (first["observation"] == other["observation"]).all()
    check_env_specs(make_driving_env("highway", 1, faults=SensorFaults(latency=0.5, lidar_noise=1)))


def test_dense_steps_with_faults_equal_compacted_steps(keeper):
    runs = [
        rollout(make_driving_env("batched", 4, faults=EVERY_FAULT, dense=dense), keeper, 15)
        for dense in (False, True)
    ]
    assert (runs[0] == runs[1]).all()


def test_the_dropout_fraction_matches_its_setting():
    w = world()
    clean = observe(**w)[:, LIDAR]
    sensors = FaultySensors(SensorFaults(lidar_dropout=0.3), len(clean))
    hit = clean < 1
    dropped, kept_equal = [], []
    for step in range(20):
        lidar = sensors.observe(slice(None), reset=step == 0, **w)[:, LIDAR]
        dropped.append((lidar[hit] == 1).double().mean())
        kept_equal.append(((lidar == clean) | (lidar == 1)).all())
    fraction = torch.stack(dropped).mean().item()
    samples = 20 * int(hit.sum())
    assert abs(fraction - 0.3) < 4 * math.sqrt(0.3 * 0.7 / samples)
    assert all(kept_equal)  # a beam is dropped or returned as it was


def test_the_miss_rate_and_duration_match_their_settings():
    w = world(batch=128, vehicles=8)
    sensors = FaultySensors(SensorFaults(miss_probability=0.4, miss_duration=3.0), 128)
    states = []
    for step in range(300):
        sensors.observe(slice(None), reset=step == 0, **w)
        states.append(sensors.missed.clone())
    missed = torch.stack(states)  # [T, B, V]
    assert missed.double().mean().item() == pytest.approx(0.4, abs=0.02)
    starts = (missed[1:] & ~missed[:-1]).sum().item()  # runs that begin after the first step
    ends = (~missed[1:] & missed[:-1]).sum().item()
    mean_run = missed[1:].sum().item() / ((starts + ends) / 2)
    assert mean_run == pytest.approx(3.0, rel=0.05)


def test_a_missed_vehicle_is_absent_from_every_block():
    w = world(batch=64)
    sensors = FaultySensors(SensorFaults(miss_probability=0.5, miss_duration=2.0), 64)
    obs = sensors.observe(slice(None), reset=True, **w)
    absent = observe(**{**w, "present": w["present"] & ~sensors.missed})
    assert torch.equal(obs, absent)
    clean = observe(**w)
    for block in (LIDAR, NEAREST):  # the misses changed both blocks, not one
        assert (obs[:, block] != clean[:, block]).any(-1).float().mean() > 0.3


def test_noise_in_metres_maps_to_each_block_through_its_scale():
    w = world(batch=4096, vehicles=1)
    w["others"][:, 0, :2] = torch.tensor([120.0, 4.0], dtype=torch.float64)  # 20 m ahead
    clean = observe(**w)
    lidar_sensors = FaultySensors(SensorFaults(lidar_noise=1.0), 4096)
    lidar = lidar_sensors.observe(slice(None), reset=True, **w)[:, LIDAR]
    hit = clean[:, LIDAR] < 1
    assert (lidar - clean[:, LIDAR])[hit].std().item() == pytest.approx(1 / LIDAR_RANGE, rel=0.05)
    assert torch.equal(lidar[~hit], clean[:, LIDAR][~hit])
    detector = FaultySensors(SensorFaults(position_noise=2.0, speed_noise=3.0), 4096)
    nearest = detector.observe(slice(None), reset=True, **w)[:, NEAREST]
    change = nearest[:, :4] - clean[:, NEAREST][:, :4]  # (dx, dy) / 100 m, (dvx, dvy) / 40 m/s
    assert change[:, 0].std().item() == pytest.approx(2.0 / 100, rel=0.05)
    assert change[:, 1].std().item() == pytest.approx(2.0 / 100, rel=0.05)
    assert change[:, 2].std().item() == pytest.approx(3.0 / SPEED_SCALE, rel=0.05)
    ego = FaultySensors(SensorFaults(speed_bias=-4.0, heading_noise=0.05), 4096)
    ego_block = ego.observe(slice(None), reset=True, **w)[:, :2]
    speed_change = ego_block[:, 0] - clean[:, 0]
    assert torch.allclose(speed_change, torch.full_like(speed_change, -4.0 / SPEED_SCALE))
    assert (ego_block[:, 1] - clean[:, 1]).std().item() == pytest.approx(0.05 / math.pi, rel=0.05)


def test_latency_hands_over_the_observation_of_k_steps_before():
    late_env = make_driving_env("batched", 4, faults=SensorFaults(latency=1.5))
    plain_env = make_driving_env("batched", 4)
    actions = torch.rand(12, 4, 2) * 2 - 1
    runs = []
    for env in (late_env, plain_env):
        td = env.reset()
        seen = [td["observation"]]
        for action in actions:
            td["action"] = action
            td = env.step(td)["next"]
            seen.append(td["observation"])
        runs.append((td, torch.stack(seen)))
    (td_late, seen), (td_plain, truth) = runs
    assert torch.equal(seen[3:], truth[:-3])
    assert torch.equal(seen[:3], truth[:1].expand(3, -1, -1))  # before 3 steps: the first
    # a reset clears the history: the reset env sees its fresh observation, the others go on
    mask = torch.tensor([True, False, False, False]).unsqueeze(-1)
    td_late = late_env.reset(td_late.set("_reset", mask))
    td_plain = plain_env.reset(td_plain.set("_reset", mask))
    assert torch.equal(td_late["observation"][0], td_plain["observation"][0])
    assert torch.equal(td_late["observation"][1:], seen[-1][1:])
    td_late["action"] = td_plain["action"] = torch.zeros(4, 2)
    late = late_env.step(td_late)["next", "observation"]
    plain = plain_env.step(td_plain)["next", "observation"]
    assert torch.equal(late[0], td_plain["observation"][0])  # 1 step in: still the first
    assert torch.equal(late[1:], truth[-3][1:])  # the others: 3 steps before, as they were
    assert not torch.equal(plain[0], td_plain["observation"][0])


def test_a_latency_of_frames_renders_the_world_of_those_frames_before():
    w = world(batch=3, vehicles=2)
    frames = []
    for k in range(DECISION_FRAMES - 1):  # the world earlier in the decision, 0.1 s a frame
        shift = (DECISION_FRAMES - 1 - k) * 2.0
        frames.append(
            (
                w["ego"] - torch.tensor([shift, 0, 0, 0.0], dtype=torch.float64),
                w["others"],
                w["present"],
            )
        )
    sensors = FaultySensors(SensorFaults(latency=[0.0, 0.1, 0.3]), 3)
    sensors.observe(slice(None), reset=True, **w)
    obs = sensors.observe(slice(None), reset=False, frames=frames, **w)
    assert torch.equal(obs[0], observe(**w)[0])
    for row, lag in ((1, 1), (2, 3)):
        ego, others, present = frames[DECISION_FRAMES - 1 - lag]
        earlier = {
            **w,
            "ego": ego,
            "others": others,
            "present": present,
            "time": w["time"] - 0.1 * lag,
        }
        assert torch.equal(obs[row], observe(**earlier)[row])
    with pytest.raises(ValueError, match="frames"):
        sensors.observe(slice(None), reset=False, **w)
    with pytest.raises(ValueError, match="batched backend"):
        make_driving_env("highway", 1, faults=SensorFaults(latency=0.2))


def test_one_fault_per_env_splits_the_active_faults():
    faults = SensorFaults(lidar_dropout=0.5, latency=1.0, miss_duration=3.0)
    split = faults.one_per_env(6)
    assert torch.equal(split.per_env(6)["lidar_dropout"], torch.tensor([0.5, 0, 0, 0.5, 0, 0]))
    assert torch.equal(split.per_env(6)["latency"], torch.tensor([0, 1.0, 0, 0, 1.0, 0]))
    assert set(FAULTS) == {
        "lidar_dropout",
        "lidar_noise",
        "missed_detection",
        "detector_noise",
        "latency",
        "speed_bias",
        "heading_noise",
    }
    assert fault("missed_detection", 0.5).miss_probability == 0.5
    assert fault("detector_noise", 2.0).speed_noise == 2.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"lidar_dropout": 1.5}, "lidar_dropout"),
        ({"lidar_noise": -1.0}, "lidar_noise"),
        ({"miss_probability": 0.6, "miss_duration": 1.0}, "d / \\(d \\+ 1\\)"),
        ({"miss_probability": 1.0, "miss_duration": 5.0}, "miss_probability"),
        ({"miss_duration": 0.5}, "miss_duration"),
        ({"latency": 0.25}, "latency"),
        ({"heading_noise": float("nan")}, "finite"),
        ({"lidar_noise": [1.0, 2.0], "latency": [0, 0.5, 1.0]}, "one length"),
    ],
)
def test_bad_severities_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SensorFaults(**kwargs)


def test_unknown_faults_and_wrong_widths_raise():
    with pytest.raises(ValueError, match="unknown sensor faults"):
        SensorFaults.from_dict({"rain": 1.0})
    with pytest.raises(ValueError, match="unknown fault"):
        fault("rain", 1.0)
    with pytest.raises(ValueError, match="per-env values"):
        make_driving_env("batched", 3, faults=SensorFaults(lidar_noise=[1.0, 2.0]))
    with pytest.raises(ValueError, match="per env"):
        make_driving_env("highway", 1, faults=SensorFaults(lidar_noise=[1.0]))
